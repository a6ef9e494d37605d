"""Locate a streamed video on all cores: one decoder, a shared ring of frames, locating workers.

A video is decoded once, sequentially (no seeks: a seek in an inter-coded or FFV1 file
costs tens of frame decodes), by a thread of the calling process; OpenCV releases the
GIL while it decodes.  Each decoded frame is copied into a slot of a fixed ring of
frames in shared memory (:class:`multiprocessing.shared_memory.SharedMemory`, which the
workers attach by name), and its slot number is queued for the locating workers, which
take frames as they become free and send back small feature arrays.

The workers are started with ``spawn`` (the default on macOS and Windows, and the safe
one inside a threaded process such as a Jupyter kernel) unless ``fork`` is available and
safe: the calling process runs no other thread.  Forked workers start at once; spawned
ones import heapseg first (about a second, once per stream).  The caller receives ``(index, features)`` in frame
order while the next frames are being decoded and located.

Memory is the ring (``slots`` frames) plus the results waiting to be put in order
(at most ``slots`` frames' features): flat in the length of the video.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import signal
import threading
from multiprocessing import shared_memory
from typing import Callable, Iterable, Iterator

import numpy as np

from heapseg.errors import InputError
from heapseg.ptv.locate import locate_array

__all__ = ["choose_start_method", "locate_stream"]


def _locate_one(img, lp, background, strips):
    return locate_array(img, lp, background=background, strips=strips)


def choose_start_method(requested: str | None = None) -> str:
    """How the locating workers are started.

    Parameters
    ----------
    requested : {"fork", "spawn", "forkserver"}, optional
        Used as given when available on this platform.

    Returns
    -------
    method : str
        ``requested``, else ``"fork"`` where it exists and is safe (this process runs
        no other thread: forking a threaded process may copy a held lock), else
        ``"spawn"``.

    Raises
    ------
    heapseg.errors.InputError
        If ``requested`` is not available here.
    """

    if requested is not None:
        if requested not in mp.get_all_start_methods():
            raise InputError(f"start_method must be one of {', '.join(mp.get_all_start_methods())}, "
                             f"got {requested!r}")
        return requested
    if "fork" in mp.get_all_start_methods() and threading.active_count() == 1:
        return "fork"
    return "spawn"


def _worker(tasks, results, ring_name, shape, dtype, lp, background):
    """Locating process: (slot, index, strips) in, (index, slot, features) out."""

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's: it stops the workers
    # (a worker shares the caller's resource tracker, fork or spawn: attaching registers the
    # name once more in the same set, and the caller's unlink clears it)
    shm = shared_memory.SharedMemory(name=ring_name)
    ring = np.ndarray(shape, dtype=dtype, buffer=shm.buf)
    try:
        _serve(tasks, results, ring, lp, background)
    finally:
        del ring
        shm.close()


def _serve(tasks, results, ring, lp, background):
    while True:
        try:
            job = tasks.get()
        except (EOFError, OSError):  # the caller is gone
            return
        if job is None:
            return
        slot, i, strips = job
        try:
            res = _locate_one(ring[slot], lp, background, strips)
        except InputError as exc:
            results.put(("input-error", i, slot, str(exc)))
            continue
        except Exception as exc:  # noqa: BLE001 -- reported to the caller, which raises
            results.put(("error", i, slot, f"{type(exc).__name__}: {exc}"))
            continue
        results.put(("ok", i, slot, res))


class _Feed:
    """State shared by the decoding thread and the caller's thread of :func:`locate_stream`."""

    def __init__(self, n_slots: int):
        self.free: queue.Queue = queue.Queue()  # ring slots free for the next decoded frame
        for s in range(n_slots):
            self.free.put(s)
        self.order: queue.Queue = queue.Queue()  # indices in dispatch order; None at the end
        self.stop = threading.Event()
        self.finished = 0  # frames the caller is done with
        self.progress = threading.Condition()


def _decode(frames, ring, shape, feed: _Feed, tasks, lag: int, strips_for) -> None:
    """Decoding thread: copy each frame into a free ring slot and queue it for the workers.

    Ends the ``feed.order`` queue with None, or with the exception that stopped it."""
    try:
        for k, (i, img) in enumerate(frames):
            while True:
                if feed.stop.is_set():
                    return
                try:
                    s = feed.free.get(timeout=0.1)
                    break
                except queue.Empty:
                    continue
            if img.shape != ring.shape[1:]:
                raise InputError(f"frame {i} is {img.shape[1]}x{img.shape[0]}, the video's first "
                                 f"frames are {shape[1]}x{shape[0]}")
            ring[s] = img
            with feed.progress:
                while lag and feed.finished <= k - lag:
                    if feed.stop.is_set():
                        return
                    feed.progress.wait(0.1)
            strips = strips_for(i) if strips_for else None
            feed.order.put(i)
            tasks.put((s, i, strips))
    except BaseException as exc:  # noqa: BLE001 -- re-raised in the caller's thread
        feed.order.put(exc)
        return
    feed.order.put(None)


def _collect_one(results, procs, free, done: dict) -> None:
    """Take one worker result into ``done`` (index -> features) and free its ring slot.

    Raises InputError or RuntimeError for a frame that failed, RuntimeError if a worker died."""
    while True:
        try:
            status, j, s, res = results.get(timeout=2.0)
            break
        except queue.Empty:
            dead = [pr.exitcode for pr in procs if not pr.is_alive()]
            if dead:  # killed (out of memory?) or crashed: never wait for it
                raise RuntimeError(f"a locating worker died (exit code {dead[0]})") from None
    free.put(s)
    if status == "input-error":
        raise InputError(res)
    if status != "ok":
        raise RuntimeError(f"locating frame {j} failed: {res}")
    done[j] = res


def _stop_workers(procs, tasks, results) -> None:
    """Ask each worker to stop, wait up to 5 s for each, terminate those still running."""
    for _ in procs:
        tasks.put(None)
    for pr in procs:
        pr.join(timeout=5)
        if pr.is_alive():
            pr.terminate()
    results.close()


def locate_stream(frames: Iterable, shape, dtype, lp, background=None, workers: int = 2,
                  strips_for: Callable[[int], list] | None = None, lag: int = 0,
                  slots: int | None = None, start_method: str | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Locate every frame of ``frames``; yield ``(index, features)`` in order.

    Parameters
    ----------
    frames : iterable of (index, image)
        The decoded frames (e.g. :meth:`heapseg.frames.Video.frames`), all of ``shape``
        and ``dtype``; consumed by a background thread.
    shape, dtype
        Frame shape (rows, cols) and dtype.
    lp : ptv.locate.LocateParams
    background : ndarray, optional
        Static background subtracted before locating.
    workers : int
        Locating processes (0: locate in this process, in the caller's thread).
    strips_for : callable, optional
        ``strips_for(index)`` gives the band's strips for that frame
        (:func:`ptv.locate.band_strips`); None: the whole frame.  Called in frame order,
        and for the k-th frame only once the caller has finished with frame ``k - lag``
        (asked for the one after it), so it may follow an estimate the caller updates
        as it goes: taken as of frame ``k - lag``, the strips do not depend on timing.
    lag : int
        See ``strips_for`` (0: call it without waiting, as soon as a frame is decoded).
    slots : int, optional
        Frames in the shared ring (default ``4 * workers + 4``).
    start_method : {"fork", "spawn", "forkserver"}, optional
        How the workers are started (default :func:`choose_start_method`: fork only where safe).

    Yields
    ------
    (index, features) with features an ``(n, 4)`` array of :data:`ptv.locate.FEATURE_COLUMNS`.
    """
    if workers <= 0:  # (every earlier frame is finished when the next is located)
        for i, img in frames:
            yield i, _locate_one(img, lp, background, strips_for(i) if strips_for else None)
        return

    ctx = mp.get_context(choose_start_method(start_method))
    dtype = np.dtype(dtype)
    n_slots = int(slots or 4 * workers + 4)
    rshape = (n_slots, *shape)
    shm = shared_memory.SharedMemory(create=True, size=max(1, int(np.prod(rshape)) * dtype.itemsize))
    ring = np.ndarray(rshape, dtype=dtype, buffer=shm.buf)
    tasks, results = ctx.SimpleQueue(), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(tasks, results, shm.name, rshape, dtype, lp, background), daemon=True)
             for _ in range(workers)]
    try:
        for pr in procs:
            pr.start()
    except BaseException:
        for pr in procs:
            if pr.is_alive():
                pr.terminate()
        del ring
        shm.close()
        shm.unlink()
        raise
    feed = _Feed(n_slots)
    th = threading.Thread(target=_decode, args=(frames, ring, shape, feed, tasks, lag, strips_for),
                          name="heapseg-decode", daemon=True)
    th.start()
    done: dict = {}
    try:
        while True:
            i = feed.order.get()
            if i is None:
                break
            if isinstance(i, BaseException):
                raise i
            while i not in done:
                _collect_one(results, procs, feed.free, done)
            yield i, done.pop(i)
            with feed.progress:
                feed.finished += 1
                feed.progress.notify()
    finally:
        feed.stop.set()
        th.join(timeout=5)
        _stop_workers(procs, tasks, results)
        del ring
        try:
            shm.close()
        except BufferError:  # a view still held by the (stopped) decoding thread
            pass
        shm.unlink()


def _daemonic() -> bool:
    return bool(mp.current_process().daemon)
