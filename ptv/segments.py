"""Long videos in parallel segments, stitched, and resumable (``heap-ptv track --workers N``).

A video of many frames is cut into contiguous segments (:func:`plan`); each is decoded
(one seek), located and linked by its own worker process (:func:`run_segment`), which
starts ``OVERLAP`` frames before its segment (the *warm-up*: the end of the previous
segment) so that its surface estimate, band and flow predictor have settled when its own
frames begin.  The set-up (surface, species model) is that of the video's first frames,
made once in the calling process and given to every segment (:class:`Setup`).

Stitching (:func:`stitch`): segment ``k`` and ``k - 1`` both hold the frame just before
segment ``k`` begins; there each track of segment ``k`` is matched to the track of
segment ``k - 1`` at the same position and takes its id, so a track is segment ``k - 1``'s
up to that frame and segment ``k``'s after it (segment ``k``'s warm-up rows are dropped).
The links are therefore those of a sequential run except where segment ``k``'s settled
state differs from the sequential one's (the surface estimate fitted on fewer frames moves
the band's edges by a fraction of a pixel; the predictor's running mean forgot its seed):
``tests/test_ptv_segments.py`` measures it.  The stub filter (``min_length``) is applied
after stitching, to whole tracks.

Resuming: every finished segment is written under the output folder's staging area,
``OUT/.heapseg-staging/track-KEY/`` (``seg-00003.npy`` rows, then ``seg-00003.json`` last:
the mark that it is complete; both renamed into place), KEY a hash of the video (path,
size, modification time), the frame range, every tracking parameter and the segment
layout, so a changed command never reuses another's segments.  The same command after a
crash (``kill -9`` included) tracks only the segments without their mark, and writes
the same outputs as an uninterrupted run.  The staging folder is removed once the outputs
are in place.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import sys
import threading
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from heapseg.errors import HeapsegWarning, InputError

__all__ = ["Setup", "Segment", "plan", "staging_key", "run_segments", "run_segment", "stitch",
           "SEGMENT_FRAMES", "MIN_SEGMENT", "OVERLAP"]

#: default frames per segment (a finished segment is what a crash can no longer lose)
SEGMENT_FRAMES = 1000
#: shortest segment made to give every worker one (shorter videos are tracked in one stream)
MIN_SEGMENT = 200
#: warm-up frames before each segment (a multiple of the Tracker's 10-frame surface update)
OVERLAP = 20
#: segment boundaries fall on multiples of this many frames (the surface update's cadence)
ALIGN = 10
STAGING = ".heapseg-staging"


@dataclass(frozen=True)
class Setup:
    """What a :class:`ptv.pipeline.Tracker` learns on the first frames: the reference
    surface, the species model and its checks; ``follow``: the segment starts later in
    the video, with the surface ``offset0`` pixels above the reference (:func:`find_offset`)."""

    surface: object
    species_model: object
    checks: dict | None = None
    follow: bool = False
    offset0: float = 0.0


@dataclass(frozen=True)
class Segment:
    """Segment ``k``: positions ``lo:hi`` of the video's selected frames, tracked from
    ``warm`` (``<= lo``: the warm-up frames ``warm:lo`` are tracked, not kept)."""

    k: int
    warm: int
    lo: int
    hi: int


def plan(n: int, workers: int, segment_frames: int | None = None, overlap: int = OVERLAP) -> list[Segment]:
    """Cut ``n`` frames into segments for ``workers`` processes.

    ``ceil(n / segment_frames)`` segments, or more (at most ``workers``, each at least
    :data:`MIN_SEGMENT` frames) so that every worker has one; boundaries on multiples of
    :data:`ALIGN`.  A single segment (a short video, ``workers < 1`` or ``segment_frames
    = 0``) is returned as ``[]``: track in one stream."""
    seg = SEGMENT_FRAMES if segment_frames is None else int(segment_frames)
    if seg < 0:
        raise InputError(f"segment_frames must be >= 0, got {segment_frames}")
    if seg == 0 or workers < 1:
        return []
    seg = max(seg, 2 * ALIGN)
    m = max(math.ceil(n / seg), min(int(workers), n // max(MIN_SEGMENT, 1)))
    cuts = sorted({0, n, *(int(round(n * j / m / ALIGN)) * ALIGN for j in range(1, m))})
    cuts = [c for c in cuts if 0 <= c <= n]
    if len(cuts) <= 2:
        return []
    return [Segment(k, max(0, a - overlap) if k else 0, a, b) for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:]))]


# --- the staging area -------------------------------------------------------------

def _stat_of(path) -> list:
    """What identifies a file's or folder's content cheaply: names, sizes, modification times."""
    if path is None:
        return []
    p = Path(path)
    try:
        if p.is_dir():
            return [[q.name, q.stat().st_size, q.stat().st_mtime_ns] for q in sorted(p.iterdir()) if q.is_file()]
        st = p.stat()
        return [str(p.resolve()), st.st_size, st.st_mtime_ns]
    except OSError:
        return [str(p)]


def staging_key(video_path, frames, params, segments, surface, *, heavy_ref=None, light_ref=None,
                c0=None, label_every=None) -> str:
    """A hash of everything the segments' rows depend on (16 hex digits)."""
    from heapseg import __version__

    doc = {"version": __version__, "video": str(Path(video_path).resolve()), "video_stat": _stat_of(video_path),
           "frames": frames, "params": asdict(replace(params, workers=0)), "background": _stat_of(params.background),
           "segments": [asdict(s) for s in segments], "surface": surface if isinstance(surface, str) else
           [float(v) for v in np.asarray(getattr(surface, "points", surface), float).ravel()],
           "heavy_ref": _stat_of(heavy_ref) if isinstance(heavy_ref, (str, Path)) else repr(heavy_ref),
           "light_ref": _stat_of(light_ref) if isinstance(light_ref, (str, Path)) else repr(light_ref),
           "c0": c0, "label_every": label_every}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _staging(out, key: str) -> Path:
    """``OUT/.heapseg-staging/track-KEY`` (other keys' folders there are stale: removed)."""
    root = Path(out) / STAGING
    root.mkdir(parents=True, exist_ok=True)
    for old in root.glob("track-*"):
        if old.name != f"track-{key}":
            shutil.rmtree(old, ignore_errors=True)
    d = root / f"track-{key}"
    d.mkdir(exist_ok=True)
    return d


def _done(folder: Path, k: int) -> dict | None:
    try:
        meta = json.loads((folder / f"seg-{k:05d}.json").read_text())
    except (OSError, ValueError):
        return None
    return meta if (folder / f"seg-{k:05d}.npy").is_file() else None


def clean_staging(out) -> None:
    """Remove the staging area (after the outputs are in place)."""
    shutil.rmtree(Path(out) / STAGING, ignore_errors=True)


def _claim(folder: Path, tmp_dir) -> None:
    """Record this run (pid, its output_dir temporary); remove a dead earlier run's temporary."""
    run = folder / "run.json"
    try:
        prev = json.loads(run.read_text())
        pid, old = int(prev["pid"]), Path(prev["tmp"])
        if pid != os.getpid() and not _alive(pid) and old.name.startswith(".heapseg-tmp-") and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for part in folder.glob("*.part"):  # a killed worker's unfinished file
        part.unlink(missing_ok=True)
    _write_atomic(run, json.dumps({"pid": os.getpid(), "tmp": str(tmp_dir)}))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _write_atomic(path: Path, text: str) -> None:
    part = path.with_name(path.name + f".{os.getpid()}.part")
    part.write_text(text)
    os.replace(part, path)


# --- one segment (a worker) ----------------------------------------------------------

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
    """Track one segment (decoded from its first warm-up frame: one seek) and write its rows
    (``frame, particle, x, y, species, conf``; ids local, no stub filter) and its summary
    (the handled frames and surface heights of its own frames) into the staging folder."""
    from .frames import open_video
    from .pipeline import Tracker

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
    """Height of the surface above the reference ``surface`` (pixels along its normal) in the
    first frames of a segment, measured as a sequential Tracker measures it: the top envelope
    (:func:`ptv.surface.surface_offset`) of the beads located in the band's strips and kept
    in the band, ``m(off)`` for the band placed ``off`` above the reference.

    The band climbs from the reference towards ``m(off)``, at most half a diameter a step (a
    sequential run also approaches from below: the heap rises), until ``|m(off) - off| <
    tol``.  Detections above the surface that the band reaches (e.g. a textured backdrop)
    make ``m(off) - off`` grow again as the band climbs past the beads' top: then the
    position where it was smallest is taken.  Returns the median of ``m`` over ``images``
    at the chosen band."""
    from .locate import LocateParams, locate_array
    from .pipeline import _strips_for
    from .surface import surface_offset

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
    import signal
    import time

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
    """Track ``segments`` of ``video`` in ``workers`` processes (those already in the staging
    area are reused), stitch them and send the rows to ``tracker``'s sink in frame order;
    ``tracker`` then holds the set-up, the frames and their surface heights
    (:meth:`ptv.pipeline.Tracker.adopt`)."""
    from tqdm import tqdm

    from .pipeline import Tracker, _daemonic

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
    if len(todo) < len(segments):  # a run after a crash or kill -9 says so (issue 26)
        print(f"resuming: {len(segments) - len(todo)} of {len(segments)} segments done", file=sys.stderr, flush=True)
    mi, tqdm.monitor_interval = tqdm.monitor_interval, 0
    try:
        bar = tqdm(total=len(video), desc="tracking", unit="frame", file=sys.stderr, disable=None if progress else True)
    finally:
        tqdm.monitor_interval = mi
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
    from distributed import get_worker

    try:
        get_worker()
    except ValueError:
        return False
    return True


def _on_dask(jobs, bar) -> None:
    """The segments as tasks of the cluster this task runs on (``worker_client``: the calling
    task leaves its slot while it waits); the staging folder must be on storage every worker
    sees, as heapseg batch's outputs are.  An error cancels the segments still pending."""
    from distributed import as_completed, worker_client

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
    import multiprocessing as mp
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    from .stream import choose_start_method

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


# --- stitching ----------------------------------------------------------------------

def _blocks(path: Path):
    with open(path, "rb") as fh:
        while True:
            try:
                yield np.load(fh)
            except (EOFError, ValueError):
                return


def _rows_at(path: Path, frame: int) -> np.ndarray:
    for a in _blocks(path):
        if len(a) and a[0, 0] == frame:
            return a
        if len(a) and a[0, 0] > frame:
            break
    return np.zeros((0, 6))


def stitch(folder, segments: list[Segment], metas: list[dict], sink, min_length: int, diameter_px: float):
    """Join the segments' rows into one table with global track ids and send it to ``sink``
    in frame order, block by block (stub filter on the joined tracks).

    On the last warm-up frame of segment ``k`` (segment ``k - 1``'s last frame) each row of
    segment ``k`` takes the id of segment ``k - 1``'s row at the same position (within 0.25 d:
    the same bead; nearest first, each used once); ids of tracks not met there are new.

    Returns ``(frames, offsets, n_rows)``: the handled frames with their surface heights and
    the rows sent.
    """
    from scipy.spatial import cKDTree

    folder = Path(folder)
    tol = 0.25 * float(diameter_px)
    maps, counts, next_id = [], np.zeros(0, np.int64), 0
    prev_last = None  # (global ids, xy) of the previous segment's last frame
    frames_, offsets = [], []
    stop = None  # a segment stopped early (truncated video): later ones are not used
    used = []
    for seg, meta in zip(segments, metas):
        path = folder / f"seg-{seg.k:05d}.npy"
        first = int(meta["first_frame"])
        ids, last = [], None  # (the ids only: memory ~ a tenth of the segment's rows)
        for a in _blocks(path):
            if len(a) and a[0, 0] >= first:
                ids.append(a[:, 1].astype(np.int64))
                last = a
        ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        n_local = int(ids.max()) + 1 if ids.size else 0
        gmap = np.full(n_local, -1, np.int64)
        if seg.k > 0 and prev_last is not None and n_local:
            at = _rows_at(path, int(prev_last[2]))
            if len(at) and len(prev_last[1]):
                dist, j = cKDTree(prev_last[1]).query(at[:, 2:4], distance_upper_bound=tol)
                loc = at[:, 1].astype(np.int64)
                taken = set()
                for r in np.argsort(dist, kind="stable"):
                    if not np.isfinite(dist[r]) or j[r] in taken or loc[r] >= n_local:
                        continue
                    taken.add(j[r])
                    gmap[loc[r]] = prev_last[0][j[r]]
        present = np.zeros(n_local, bool)
        present[ids] = True
        new = np.flatnonzero(present & (gmap < 0))
        gmap[new] = np.arange(next_id, next_id + new.size)
        next_id += new.size
        g = gmap[ids]
        if g.size:
            top = int(g.max()) + 1
            if top > len(counts):
                counts = np.r_[counts, np.zeros(top - len(counts), np.int64)]
            counts += np.bincount(g, minlength=len(counts))
        maps.append(gmap)
        used.append(seg)
        frames_ += meta["frames"]
        offsets += meta["offsets"]
        lf = meta["frames"][-1] if meta["frames"] else None
        if last is not None and last[0, 0] == lf:
            prev_last = (gmap[last[:, 1].astype(np.int64)], np.ascontiguousarray(last[:, 2:4]), lf)
        else:
            prev_last = (np.zeros(0, np.int64), np.zeros((0, 2)), lf if lf is not None else -1)
        if meta.get("truncated_at") is not None or len(meta["frames"]) < int(meta["expected"]):
            stop = meta
            break
    if stop is not None:
        for w in stop.get("warnings", []):
            warnings.warn(w, HeapsegWarning, stacklevel=2)
    else:
        seen = set()
        for meta in metas:
            for w in meta.get("warnings", []):
                if w not in seen:
                    seen.add(w)
                    warnings.warn(w, HeapsegWarning, stacklevel=2)
    n_rows = 0
    for seg, meta, gmap in zip(used, metas, maps):
        first = int(meta["first_frame"])
        for a in _blocks(folder / f"seg-{seg.k:05d}.npy"):
            if not len(a) or a[0, 0] < first:
                continue
            g = gmap[a[:, 1].astype(np.int64)]
            keep = counts[g] >= min_length
            if keep.any():
                a = a[keep]
                a[:, 1] = g[keep]
                n_rows += len(a)
                sink(a)
    return frames_, offsets, n_rows
