"""Joining the tracks of a bead that the locator missed for a few frames (gap closing).

A bead missed in one frame ends its track there and starts a new one after.  The misses are
not random (a front layer between plates: more downstream, where beads sit deeper in the
gap), so the cut paths lose the long-lag pairs of some bins and D reads high
(``docs/ptv.md``, "Gaps in the tracks").  After linking, each track's end is joined to a
track that starts ``1 <= g <= max_gap`` frames later where both extrapolate onto each other:
the end moved on by its last velocity and the start moved back by its first velocity, each
within ``radius`` diameters (widened by a quarter for every missed frame).  Candidates are
taken cheapest first, each end and each start once (the greedy solution of the assignment).

:class:`TrackEnds` collects what that needs (the first and last rows of each track) from the
released rows block by block, so memory grows with the tracks, not with the rows;
:func:`join_map` returns the new track id of every old one, and :func:`relabel` applies it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["TrackEnds", "join_map", "relabel", "RADIUS_D", "WIDEN_PER_FRAME"]

#: the radius for one missed frame, diameters
RADIUS_D = 0.5
#: the search radius grows by this fraction of itself for each missed frame
WIDEN_PER_FRAME = 0.25
#: steps averaged for the velocity at a track's ends
END_STEPS = 3


class TrackEnds:
    """First and last ``END_STEPS + 1`` rows (frame, x, y) of every track, block by block.

    Feed every block of released rows (``frame, particle, x, y, ...``, any order) once with
    :meth:`add`."""

    def __init__(self):
        k = END_STEPS + 1
        self.count = np.zeros(0, np.int64)
        self.head = np.full((0, k, 3), np.nan)     # the first k rows, in order
        self.ring = np.full((0, k, 3), np.nan)     # the last k rows, at slot (rank mod k)

    def _grow(self, n: int) -> None:
        if n <= len(self.count):
            return
        m = max(n, 2 * len(self.count), 1024)
        k = END_STEPS + 1
        self.count = np.r_[self.count, np.zeros(m - len(self.count), np.int64)]
        self.head = np.concatenate([self.head, np.full((m - len(self.head), k, 3), np.nan)])
        self.ring = np.concatenate([self.ring, np.full((m - len(self.ring), k, 3), np.nan)])

    def add(self, raw: np.ndarray) -> None:
        """Take in one block of rows."""
        if len(raw) == 0:
            return
        ids = raw[:, 1].astype(np.int64)
        order = np.lexsort((raw[:, 0], ids))
        ids, rows = ids[order], raw[order][:, [0, 2, 3]]
        self._grow(int(ids.max()) + 1)
        new = np.r_[True, ids[1:] != ids[:-1]]
        start = np.maximum.accumulate(np.where(new, np.arange(len(ids)), 0))
        rank = self.count[ids] + (np.arange(len(ids)) - start)
        k = END_STEPS + 1
        h = rank < k
        self.head[ids[h], rank[h]] = rows[h]
        n_in = np.bincount(ids, minlength=len(self.count))[ids]          # rows of the track in this block
        tail = (np.arange(len(ids)) - start) >= n_in - k                    # its last k here: distinct slots
        self.ring[ids[tail], rank[tail] % k] = rows[tail]
        self.count += np.bincount(ids, minlength=len(self.count))

    def ends(self):
        """``(ids, first, v_first, last, v_last)``: per track seen, the first and last row
        (frame, x, y) and the velocities (px per frame) over up to ``END_STEPS`` steps there."""
        ids = np.nonzero(self.count > 0)[0]
        c = self.count[ids]
        k = END_STEPS + 1
        s = np.minimum(c - 1, END_STEPS)                                    # steps available
        first = self.head[ids, 0]
        after = self.head[ids, s]
        last = self.ring[ids, (c - 1) % k]
        before = self.ring[ids, (c - 1 - s) % k]
        with np.errstate(invalid="ignore", divide="ignore"):
            v_first = (after[:, 1:] - first[:, 1:]) / (after[:, :1] - first[:, :1])
            v_last = (last[:, 1:] - before[:, 1:]) / (last[:, :1] - before[:, :1])
        v_first[~np.isfinite(v_first)] = 0.0
        v_last[~np.isfinite(v_last)] = 0.0
        return ids, first, v_first, last, v_last


def join_map(ends: TrackEnds, max_gap: int, radius_px: float, frame_step: int = 1) -> tuple[np.ndarray, int]:
    """New id of every old track id (array indexed by the old id) and the number of joins.

    Parameters
    ----------
    ends : TrackEnds
        Filled with every released row.
    max_gap : int
        Most frames (of the selected frames) a bead may be missed between two of its tracks.
    radius_px : float
        How far, pixels, the end moved on and the start moved back may each miss the other
        (for one missed frame; widened by :data:`WIDEN_PER_FRAME` per further frame).
    frame_step : int
        Video frames between two selected frames.
    """
    n_ids = len(ends.count)
    mapping = np.arange(n_ids, dtype=np.int64)
    if max_gap < 1 or n_ids == 0:
        return mapping, 0
    ids, first, v_first, last, v_last = ends.ends()
    f_first, f_last = first[:, 0], last[:, 0]
    by_start: dict = {}
    for j, f in enumerate(f_first):
        by_start.setdefault(float(f), []).append(j)
    cands = []
    for g in range(1, int(max_gap) + 1):
        steps = g + 1
        r = radius_px * (1.0 + WIDEN_PER_FRAME * (g - 1))
        for f in np.unique(f_last):
            starts = by_start.get(float(f + steps * frame_step))
            if not starts:
                continue
            starts = np.asarray(starts)
            a = np.nonzero(f_last == f)[0]
            ahead = last[a, 1:] + v_last[a] * steps
            for i, hits in zip(a, cKDTree(first[starts, 1:]).query_ball_point(ahead, r)):
                if not hits:
                    continue
                b = starts[np.asarray(hits)]
                fwd = np.hypot(*(last[i, 1:] + v_last[i] * steps - first[b, 1:]).T)
                back = np.hypot(*(first[b, 1:] - v_first[b] * steps - last[i, 1:]).T)
                ok = back <= r
                for bj, c in zip(b[ok], 0.5 * (fwd[ok] + back[ok]) / r):
                    cands.append((float(c), int(i), int(bj)))
    cands.sort()
    succ = np.full(len(ids), -1)
    pred = np.full(len(ids), -1)
    for _, i, j in cands:
        if succ[i] < 0 and pred[j] < 0 and i != j:
            succ[i], pred[j] = j, i
    # each chain takes the id of its first track
    for i in np.nonzero(pred < 0)[0]:
        j = succ[i]
        while j >= 0:
            mapping[ids[j]] = ids[i]
            j = succ[j]
    return mapping, int((succ >= 0).sum())


def relabel(raw: np.ndarray, mapping: np.ndarray | None) -> np.ndarray:
    """``raw`` (``frame, particle, ...``) with the particle ids of ``mapping`` (a copy; as is
    when ``mapping`` is None)."""
    if mapping is None or len(raw) == 0:
        return raw
    out = raw.copy()
    out[:, 1] = mapping[raw[:, 1].astype(np.int64)]
    return out
