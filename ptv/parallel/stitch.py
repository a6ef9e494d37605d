"""Joining the segments' rows into one table with global track ids (:func:`stitch`)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from heapseg.errors import HeapsegWarning
from heapseg.ptv.parallel.plan import Segment

__all__ = ["stitch"]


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
    """Join the segments' rows into one table with global track ids and emit it in frame order.

    On the last warm-up frame of segment ``k`` (segment ``k - 1``'s last frame) each row of
    segment ``k`` takes the id of segment ``k - 1``'s row at the same position (within 0.25 d:
    the same bead; nearest first, each used once); ids of tracks not met there are new.
    The stub filter applies to the joined tracks; rows go to ``sink`` block by block.

    Parameters
    ----------
    folder : str or Path
        The staging folder holding ``seg-KKKKK.npy`` files.
    segments : list of Segment
        The segment layout.
    metas : list of dict
        Each segment's summary (:func:`run_segment`).
    sink : callable
        Receives arrays of rows ``frame, particle, x, y, species, conf``.
    min_length : int
        Stub filter: joined tracks with fewer detections are dropped.
    diameter_px : float
        Bead diameter, pixels.

    Returns
    -------
    frames : list of int
        The handled frames.
    offsets : list of float
        Their surface heights, pixels along the normal.
    n_rows : int
        The rows sent.
    """
    from scipy.spatial import cKDTree  # lazy: scipy.spatial (~0.5 s) only when segments are stitched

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
