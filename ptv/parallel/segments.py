"""Tracking a video's segments in worker processes (or as tasks of a Dask cluster).

:func:`run_segment` tracks one segment into the staging area; :func:`run_segments` runs
the segments still missing there, then stitches them (:func:`heapseg.ptv.parallel.stitch`);
:func:`find_offset` places a later segment's band at the surface height its first frames
show.  The layout and the resuming rules are in :mod:`heapseg.ptv.parallel.plan`.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import warnings
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from heapseg.errors import HeapsegWarning, InputError
from heapseg.frames import open_video
from heapseg.progress import plain_bar
from heapseg.ptv.locate import LocateParams, locate_array
from heapseg.ptv.parallel.plan import Segment
from heapseg.ptv.parallel.staging import _claim, _done, _staging, _write_atomic
from heapseg.ptv.parallel.stitch import stitch
from heapseg.ptv.parallel.stream import _daemonic, choose_start_method
from heapseg.ptv.surface import surface_offset
from heapseg.ptv.tracker import Setup, Tracker, _strips_for

__all__ = ["run_segment", "find_offset", "run_segments"]


@dataclass(frozen=True)
class _Job:
    video: str
    frames: str | None
    seg: Segment
    params: object
    setup: Setup
    background: object
    classifier: object
    c0: float | None
    label_every: int
    folder: str



def run_segment(job: _Job) -> dict:
    """Track one segment and write its rows and summary into the staging folder.

    The segment is decoded from its first warm-up frame (one seek); its rows
    (``frame, particle, x, y, species, conf``; ids local, no stub filter) go to
    ``seg-KKKKK.npy``, its summary (the handled frames and surface heights of its
    own frames) to ``seg-KKKKK.json``, both renamed into place.

    Parameters
    ----------
    job : _Job
        The video, frame selection, segment, tracking parameters, set-up
        (:class:`heapseg.ptv.Setup`), background, classifier, ``c0``, labelling
        cadence and staging folder.

    Returns
    -------
    meta : dict
        The summary written: ``k``, ``frames``, ``offsets``, ``first_frame``,
        ``warm_frame``, ``expected``, ``truncated_at``, ``warnings``, ``pid``.
    """

    seg, folder = job.seg, Path(job.folder)
    with warnings.catch_warnings(record=True) as caught:  # (reported by the caller, once)
        warnings.simplefilter("always", HeapsegWarning)
        video = open_video(job.video, job.frames)
        idx = list(video.indices)[seg.warm:seg.hi]
        p = replace(job.params, min_length=1, workers=0)  # every row: the stub filter is the stitch's
        part = folder / f"seg-{seg.k:05d}.npy.{os.getpid()}.part"
        frames = video.frames(idx)
        head = []  # the first frames, decoded before the Tracker exists (the band's start)
        for item in frames:
            head.append(item)
            if len(head) >= 3:
                break
        setup = job.setup
        if seg.k > 0:
            setup = replace(setup, follow=True,
                            offset0=find_offset([img for _, img in head], setup.surface, p, video.shape, job.background))
        try:
            with open(part, "wb") as fh:
                tr = Tracker(p, video.shape, setup.surface, background=job.background,
                             sink=lambda rows: np.save(fh, rows), classifier=job.classifier, c0=job.c0,
                             label_every=job.label_every, preset=setup)
                for i, img in head:
                    tr.feed(i, img)
                head.clear()
                for i, img in frames:
                    tr.feed(i, img)
                tr.close()
            os.replace(part, folder / f"seg-{seg.k:05d}.npy")
        finally:
            part.unlink(missing_ok=True)
    first = video.indices[seg.lo]
    own = [j for j, i in enumerate(tr.frames) if i >= first]
    meta = {"k": seg.k, "pid": os.getpid(),
            "frames": [int(tr.frames[j]) for j in own], "offsets": [float(tr.offsets[j]) for j in own],
            "first_frame": int(first), "warm_frame": int(video.indices[seg.warm]),
            "expected": seg.hi - seg.lo, "truncated_at": video.truncated_at,
            "warnings": [str(w.message) for w in caught if issubclass(w.category, HeapsegWarning)]}
    _write_atomic(folder / f"seg-{seg.k:05d}.json", json.dumps(meta))
    return meta



def find_offset(images, surface, params, shape, background=None, tol: float = 0.25, max_iter: int = 60) -> float:
    """Height of the surface above the reference in the first frames of a segment.

    Measured as a sequential Tracker measures it: the top envelope
    (:func:`heapseg.ptv.surface_offset`) of the beads located in the band's strips and
    kept in the band, ``m(off)`` for the band placed ``off`` above the reference.
    The band climbs from the reference towards ``m(off)``, at most half a diameter a
    step (a sequential run also approaches from below: the heap rises), until
    ``|m(off) - off| < tol``.  Detections above the surface that the band reaches
    (e.g. a textured backdrop) make ``m(off) - off`` grow again as the band climbs
    past the beads' top: then the position where it was smallest is taken.

    Parameters
    ----------
    images : sequence of ndarray
        The segment's first frames.
    surface : heapseg.geometry.Surface
        The reference free surface.
    params : TrackParams
        Tracking parameters (diameter, band, locator settings).
    shape : (int, int)
        Frame shape ``(rows, cols)``.
    background : ndarray, optional
        Static background subtracted before locating.
    tol : float
        Convergence tolerance, pixels.
    max_iter : int
        Most band positions tried.

    Returns
    -------
    offset : float
        Median of ``m`` over ``images`` at the chosen band, pixels along the normal.
    """

    d, lp = params.diameter_px, LocateParams(params.diameter_px, polarity=params.polarity)
    cos = math.cos(surface.alpha)

    def measure(img, off):
        cur = surface.shifted(-off / cos)
        try:
            st = _strips_for(cur, shape, d, params.depth, params.above + 1)
        except InputError:
            return float("nan")
        f = locate_array(img, lp, background=background, strips=st)
        xs, zs = cur.to_surface(f[:, 0], f[:, 1])
        keep = ((zs > -params.depth * d) & (zs < params.above * d) & (xs > -params.above * d)
                & (xs < surface.length + params.above * d))
        return surface_offset(f[keep, 0], f[keep, 1], surface, d)

    if not images:
        return 0.0
    off, best = 0.0, None  # best: (|increment|, off)
    prev = None
    for _ in range(max_iter):
        m = measure(images[0], off)
        if not math.isfinite(m):
            break
        inc = m - off
        if best is None or abs(inc) < best[0]:
            best = (abs(inc), off)
        if abs(inc) < tol:
            break
        if prev is not None and inc > 0 and prev > 0 and inc > prev + 2 * tol:  # climbing past the top
            break
        prev = inc
        off += max(-0.5 * d, min(0.5 * d, inc))
    if best is not None:
        off = best[1]
    vals = [measure(img, off) for img in images]
    vals = [v for v in vals if math.isfinite(v)]
    return float(np.median(vals)) if vals else off



def _watch_parent(ppid: int) -> None:
    """(pool initializer) exit when the calling process is gone (killed: nobody to report to)."""

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's

    def watch():
        while True:
            time.sleep(0.5)
            if os.getppid() != ppid:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="heapseg-watch-parent").start()



def run_segments(video, video_path, frames, tracker, params, segments: list[Segment], out, tmp_dir, *,
                 key: str, background=None, classifier=None, c0=None, label_every: int = 3,
                 workers: int = 2, progress: bool = True) -> None:
    """Track the segments of a video in worker processes, stitch them and emit the rows.

    Segments already in the staging area (same key) are reused; the stitched rows go
    to ``tracker``'s sink in frame order, and ``tracker`` then holds the set-up, the
    frames and their surface heights (:meth:`heapseg.ptv.Tracker.adopt`).

    Parameters
    ----------
    video : heapseg.frames.Video
        The opened video.
    video_path : str or Path
        Its path (the workers open it again).
    frames : str or None
        The frame selection (``start:stop:step``), as given on the command line.
    tracker : Tracker
        The calling process's tracker: its set-up is given to every segment.
    params : TrackParams
        Tracking parameters.
    segments : list of Segment
        From :func:`plan`.
    out : str or Path
        Output folder (the staging area is under it).
    tmp_dir : str or Path
        Folder for the workers' temporary files.
    key : str
        :func:`staging_key` of this run.
    background : ndarray, optional
        Static background subtracted before locating.
    classifier : heapseg.species.SpeciesClassifier, optional
        Species labels of the beads.
    c0 : float, optional
        Light fraction of the feed.
    label_every : int
        Frames between species labellings.
    workers : int
        Worker processes (inside a Dask task, the segments become tasks of its cluster).
    progress : bool
        Show a progress bar on stderr.
    """

    folder = _staging(out, key)
    _claim(folder, tmp_dir)
    # the set-up on the video's first frames, as a sequential run makes it
    n0 = tracker.n_setup
    first = Tracker(params, video.shape, tracker._surface_arg, background=background, sink=lambda rows: None,
                    n_setup=n0, classifier=classifier, c0=c0, label_every=label_every)
    it = video.frames(list(video.indices)[:n0])
    try:
        for i, img in it:
            first.feed(i, img)
            if first.ready:
                break
    finally:
        it.close()
    if not first.ready:
        first.close()
    setup = first.setup
    todo = [s for s in segments if _done(folder, s.k) is None]
    if len(todo) < len(segments):  # a run after a crash or kill -9 says so
        print(f"resuming: {len(segments) - len(todo)} of {len(segments)} segments done", file=sys.stderr, flush=True)
    bar = plain_bar(total=len(video), desc="tracking", unit="frame", file=sys.stderr, disable=None if progress else True)
    bar.update(sum(s.hi - s.lo for s in segments) - sum(s.hi - s.lo for s in todo))
    jobs = [_Job(str(video_path), frames, s, params, setup, background, classifier, c0, label_every, str(folder))
            for s in todo]
    try:
        if len(jobs) > 1 and _dask_worker():
            _on_dask(jobs, bar)   # inside a Dask task (heapseg batch): the segments are tasks too
        elif workers <= 1 or len(jobs) <= 1 or _daemonic():
            for j in jobs:
                run_segment(j)
                bar.update(j.seg.hi - j.seg.lo)
        else:
            _pool(jobs, workers, bar)
    finally:
        bar.close()
    metas = [_done(folder, s.k) for s in segments]
    if any(m is None for m in metas):
        raise RuntimeError("a segment's results are missing from the staging area")
    frames_, offsets, n_rows = stitch(folder, segments, metas, tracker._sink, params.min_length,
                                      params.diameter_px)
    tracker.adopt(setup, frames_, offsets, n_rows)



def _dask_worker() -> bool:
    """Whether this runs inside a Dask distributed worker's task."""
    if "distributed" not in sys.modules:  # (a task can only run where distributed is imported)
        return False
    from distributed import get_worker  # lazy: Dask (~0.4 s) only inside a Dask task

    try:
        get_worker()
    except ValueError:
        return False
    return True



def _on_dask(jobs, bar) -> None:
    """The segments as tasks of the cluster this task runs on (``worker_client``: the calling
    task leaves its slot while it waits); the staging folder must be on storage every worker
    sees, as heapseg batch's outputs are.  An error cancels the segments still pending."""
    from distributed import as_completed, worker_client  # lazy: Dask only inside a Dask task

    with worker_client() as client:
        futs = client.map(run_segment, jobs, pure=False)
        seg_of = {f.key: j for f, j in zip(futs, jobs)}
        try:
            for f in as_completed(futs):
                f.result()
                j = seg_of[f.key]
                bar.update(j.seg.hi - j.seg.lo)
        except BaseException:
            client.cancel(futs)
            raise



def _pool(jobs, workers: int, bar) -> None:

    ctx = mp.get_context(choose_start_method())
    ex = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx,
                             initializer=_watch_parent, initargs=(os.getpid(),))
    try:
        futs = {ex.submit(run_segment, j): j for j in jobs}
        pending = set(futs)
        while pending:
            done, pending = wait(pending, return_when=FIRST_EXCEPTION)
            for f in done:
                f.result()  # (raises the worker's error: InputError pickles)
                bar.update(futs[f].seg.hi - futs[f].seg.lo)
    except BaseException:
        # an error or Ctrl-C: do not wait for the segments in flight (the finished ones are kept)
        procs = list(getattr(ex, "_processes", {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for pr in procs:
            if pr.is_alive():
                pr.terminate()
        raise
    ex.shutdown(wait=True)
