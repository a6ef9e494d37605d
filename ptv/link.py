"""Streaming, flow-aware linking with trackpy's :class:`trackpy.linking.Linker`.

Surface particles in a heap flow move half a diameter per frame, further than
the distance at which plain nearest-neighbour linking in a dense layer becomes
ambiguous.  The linker therefore predicts where each particle will be:

1. **Seed** (:func:`seed_velocity`): from the first few frames, all candidate
   displacements between features of consecutive frames within one diameter are
   histogrammed per cell of the surface frame; true matches pile up at the local
   flow displacement, false ones spread out, so the histogram peak is an initial
   velocity-profile guess that needs no linking.  Rows of beads moving at u with
   spacing s alias to u - s: displacements with an upstream component are
   excluded (heap flow runs downstream) and a mild prior favours small ones.
2. **Predict** (:class:`FlowPredictor`): a binned velocity field in (xs, zs)
   cells, initialised by the seed and updated as an exponential running mean of
   the linked displacements (a 2D :class:`trackpy.predict.ChannelPredict`).
   The prediction of a particle is its position plus the local mean
   displacement times the frame gap, so the search range only has to cover the
   velocity *fluctuation* and the location noise (default 0.35 diameter), and
   subnets stay small (no ``SubnetOversizeException``: ``adaptive_stop`` as a
   last resort).
3. **Stream** (:class:`StreamLinker`): frames go in one at a time; rows come out
   in frame order after a delay of ``min_length`` frames, by when it is known
   whether the row's track is a stub (shorter than ``min_length``), which is
   dropped.  Memory is flat in the number of frames.  :meth:`StreamLinker.feed_array`
   takes and returns plain float arrays (no pandas per frame); with the default
   ``"fast"`` engine the assignment, the predictor update and the row assembly are
   compiled loops (numba, cached on disk after the first use), a fraction of a
   millisecond per frame of a few thousand features (``benchmarks/bench_link.py``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numba import njit

from heapseg.errors import InputError
from heapseg.geometry import Surface
from heapseg.ptv.predict import FlowPredictor, _Grid, seed_velocity

__all__ = ["LinkParams", "PredictiveLinker", "StreamLinker", "link_frames"]


@dataclass(frozen=True)
class LinkParams:
    """Linking settings, lengths in pixels (``None``: from the diameter).

    Parameters
    ----------
    diameter_px : float
        Particle diameter, pixels.
    search_range : float, optional
        Search radius around the *predicted* position (default 0.35 d).
    memory : int
        Frames a particle may vanish for and keep its id.
    min_length : int
        Stub filter: tracks with fewer detections are dropped.
    cell_x, cell_z : float
        Predictor cell size along and normal to the surface, in diameters.
    ema : float
        Weight of the newest frame in the predictor's running mean.
    predict : bool
        False: plain trackpy linking (no prediction), for comparison.
    engine : {"fast", "trackpy"}
        ``"trackpy"``: :class:`trackpy.linking.Linker` with the predictor (subnets solved
        exactly, adaptive search).  ``"fast"``: :class:`PredictiveLinker`, the same
        prediction with a compiled assignment -- mutual nearest neighbours of the
        predicted and the new positions, and the few remaining candidates within the
        search range assigned by increasing distance; tens of times faster.
    """

    diameter_px: float
    search_range: float | None = None
    memory: int = 0
    min_length: int = 3
    cell_x: float = 8.0
    cell_z: float = 1.0
    ema: float = 0.2
    predict: bool = True
    engine: str = "fast"

    def __post_init__(self):
        if self.engine not in ("fast", "trackpy"):
            raise InputError(f"link engine must be 'fast' or 'trackpy', got {self.engine!r}")

    @property
    def radius(self) -> float:
        return 0.35 * self.diameter_px if self.search_range is None else float(self.search_range)


class _Pt:
    """Minimal stand-in for trackpy's Point, for calling a trackpy-style predictor."""

    __slots__ = ("pos", "t")

    def __init__(self, pos, t):
        self.pos, self.t = pos, t


def _as_xy(coords) -> np.ndarray:
    """``coords`` as a C-contiguous (n, 2) float array (the same object when it is one)."""
    a = np.asarray(coords, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        a = a.reshape(-1, 2)
    return np.ascontiguousarray(a)


class PredictiveLinker:
    """Vectorised frame-to-frame linker around predicted positions (``memory = 0``).

    Has the part of :class:`trackpy.linking.Linker`'s interface that
    :class:`StreamLinker` uses: ``init_level``, ``next_level``, ``particle_ids``;
    after ``next_level``, ``source`` holds, for each new feature, the row of the
    previous level it continues (-1: a new track).

    Parameters
    ----------
    search_range : float
        Search radius around each predicted position, pixels.
    predictor : FlowPredictor or callable, optional
        Predicted positions of the previous level at the new time; a
        :class:`FlowPredictor` is used through its array method, another callable as
        trackpy calls a predictor, ``predictor(t1, points)``.  None: no motion.

    Examples
    --------
    >>> import numpy as np
    >>> lk = PredictiveLinker(search_range=2.0)
    >>> lk.init_level(np.array([[0.0, 0.0], [10.0, 0.0]]), t=0)
    >>> lk.next_level(np.array([[10.5, 0.0], [0.5, 0.0], [30.0, 0.0]]), t=1)
    >>> lk.source.tolist(), lk.particle_ids.tolist()
    ([1, 0, -1], [1, 0, 2])
    """

    def __init__(self, search_range, predictor=None):
        self.search_range = float(search_range)
        self.predictor = predictor
        self.hash = None
        self.ndim = None
        self._ids = np.zeros(0, np.int64)
        self._pos = np.zeros((0, 2))
        self._t = None
        self._next = 0
        self.source = np.zeros(0, np.int64)

    def init_level(self, coords, t, extra_data=None):
        coords = _as_xy(coords)
        self.ndim = 2
        self.hash = True
        self._pos, self._t = coords, t
        self._ids = np.arange(len(coords), dtype=np.int64)
        self._next = len(coords)
        self.source = np.full(len(coords), -1, np.int64)

    @property
    def particle_ids(self):
        return self._ids

    def _predict(self, t1):
        if self.predictor is None or len(self._pos) == 0:
            return self._pos
        if isinstance(self.predictor, FlowPredictor):
            return self.predictor.predict_array(self._pos, t1 - self._t)
        return np.array(list(self.predictor(t1, [_Pt(p, self._t) for p in self._pos])), float)

    def next_level(self, coords, t, extra_data=None):
        """Link ``coords`` (m, 2) at time ``t`` to the previous level.

        Mutual nearest neighbours of the predicted and the new positions within the
        search range are linked; the remaining candidates within the range are then
        linked by increasing distance, each used once (compiled: :func:`_assign`)."""
        new = _as_xy(coords)
        if len(new) and len(self._pos):
            pred = np.ascontiguousarray(self._predict(t), dtype=float)
            src = _assign(pred, new, self.search_range)
        else:
            src = np.full(len(new), -1, np.int64)
        ids = np.where(src >= 0, self._ids[np.maximum(src, 0)] if len(self._ids) else -1, -1)
        born = src < 0
        nb = int(born.sum())
        ids[born] = np.arange(self._next, self._next + nb)
        self._next += nb
        self._ids, self._pos, self._t, self.source = ids, new, t, src


class StreamLinker:
    """Link frames one at a time; emit stub-filtered rows in frame order.

    Two equivalent interfaces: :meth:`feed` / :meth:`close` take and return
    DataFrames; :meth:`feed_array` / :meth:`close_array` take positions and a float
    data array and return float arrays ``(frame, particle, x, y, *data)`` (much
    cheaper per frame).  One linker uses one of them.

    Parameters
    ----------
    params : LinkParams
    surface : Surface
        The flowing-layer surface (the predictor's cells live in its frame).
    zmin, zmax : float
        Range of zs (pixels) the predictor covers.
    n_seed : int
        Frames buffered to seed the predictor before linking starts.
    """

    def __init__(self, params: LinkParams, surface: Surface, zmin: float, zmax: float, n_seed: int = 4):
        self.p = params
        d = params.diameter_px
        self.grid = _Grid(surface, d, params.cell_x, params.cell_z, zmin, zmax)
        self.predictor = None
        self.linker = None
        self.n_seed = n_seed if params.predict else 0
        self._seed_buf: list = []   # (frame, xy, payload) before the predictor is seeded
        self._pending: deque = deque()  # (frame, ids, xy, payload) awaiting the stub decision
        self._count = np.zeros(4096, np.int32)  # detections per track id (ids are 0, 1, 2, ...)
        self._prev = None  # (ids, xy, frame) of the previous frame
        self._mode = None  # "frame" (DataFrames) or "array"
        self._k = None  # data columns of feed_array
        self.n_links = 0

    def _start(self):
        if self.p.predict:
            v0, n0 = seed_velocity([xy for _, xy, _ in self._seed_buf], self.grid, self.p.diameter_px)
            # the histogram peak is the displacement between *selected* frames; the
            # predictor works per frame of the file (a frame step S moves beads S times as far)
            fr = [fr_ for fr_, _, _ in self._seed_buf]
            gap = float(np.median(np.diff(fr))) if len(fr) > 1 else 1.0
            v0 = v0 / max(gap, 1.0)
            self.predictor = FlowPredictor(self.grid, v0, n0, self.p.ema)
        if self.p.engine == "fast" and self.p.memory == 0:
            self.linker = PredictiveLinker(self.p.radius, self.predictor)
        else:  # (trackpy imported only for this engine: the default path never loads it)
            from trackpy.linking import Linker  # lazy: heap-ptv track must not load trackpy

            self.linker = Linker(self.p.radius, memory=self.p.memory, predictor=self.predictor,
                                 adaptive_stop=0.1 * self.p.diameter_px, adaptive_step=0.9)

    def _set_mode(self, mode):
        if self._mode is None:
            self._mode = mode
        elif self._mode != mode:
            raise InputError("StreamLinker: feed() and feed_array() cannot be mixed on one linker")

    def feed(self, frame: int, feats: pd.DataFrame) -> list[pd.DataFrame]:
        """Add one frame's features (``x, y`` plus any columns); return finished rows."""
        self._set_mode("frame")
        return self._feed(frame, feats[["x", "y"]].to_numpy(float), feats)

    def feed_array(self, frame: int, xy: np.ndarray, data: np.ndarray | None = None) -> list[np.ndarray]:
        """Add one frame's features as arrays; return finished rows as arrays.

        Parameters
        ----------
        frame : int
            Frame index (increasing from call to call).
        xy : (n, 2) float array
            Image positions, pixels.
        data : (n, k) float array, optional
            Per-feature values carried along (e.g. mass, species code).

        Returns
        -------
        list of (r, 4 + k) float64 arrays, columns ``frame, particle, x, y, *data``:
        the rows of the frames whose stub decision is now known (frame order,
        rows of tracks shorter than ``min_length`` dropped).
        """
        self._set_mode("array")
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise InputError(f"feed_array: xy must have shape (n, 2), got {xy.shape}")
        if data is None:
            data = np.zeros((len(xy), 0))
        data = np.asarray(data, dtype=np.float64)
        if data.ndim == 1:
            data = data[:, None]
        if data.ndim != 2 or len(data) != len(xy):
            raise InputError(f"feed_array: data must have shape ({len(xy)}, k), got {data.shape}")
        if self._k is None:
            self._k = data.shape[1]
        elif data.shape[1] != self._k:
            raise InputError(f"feed_array: data has {data.shape[1]} columns, earlier frames had {self._k}")
        if not np.isfinite(xy).all():
            raise InputError("feed_array: xy must be finite")
        # own copies: the rows wait min_length frames, the caller may reuse its buffers
        xy, data = np.array(xy, order="C"), np.array(data, order="C")
        return self._feed(frame, xy, data)

    def _feed(self, frame, xy, payload):
        out = []
        if self.linker is None:
            self._seed_buf.append((frame, xy, payload))
            if len(self._seed_buf) <= self.n_seed:
                return out
            self._start()
            buf, self._seed_buf = self._seed_buf, []
            for fr, xy_, pl in buf:
                out.extend(self._link(fr, xy_, pl))
            return out
        return self._link(frame, xy, payload)

    def _link(self, frame, xy, payload):
        if self.linker.hash is None or self.linker.ndim is None:
            if len(xy) == 0:
                return []
            self.linker.init_level(xy, frame)
        else:
            if len(xy) == 0:
                xy = np.zeros((0, 2))
            self.linker.next_level(xy, frame)
        ids = np.asarray(self.linker.particle_ids, dtype=np.int64)
        # update the predictor with this frame's linked displacements
        if self._prev is not None and len(ids):
            pid, pxy, pframe = self._prev
            gap = max(1, frame - pframe)
            if isinstance(self.linker, PredictiveLinker):
                # the linker knows the previous row each feature continues
                src = self.linker.source
                if self.predictor is not None:
                    self.n_links += self.predictor.update_source(src, xy, pxy, gap)
                else:
                    self.n_links += int(np.count_nonzero(src >= 0))
            else:
                _, ia, ib = np.intersect1d(pid, ids, assume_unique=True, return_indices=True)
                if ib.size:
                    self.n_links += ib.size
                    if self.predictor is not None:
                        self.predictor.update(pxy[ia], (xy[ib] - pxy[ia]) / gap)
        self._prev = (ids, xy, frame)
        if len(ids):
            top = int(ids.max()) + 1
            if top > len(self._count):
                self._count = np.concatenate([self._count, np.zeros(max(top, len(self._count)), np.int32)])
            self._count[ids] += 1  # ids are unique within a frame
        self._pending.append((frame, ids, xy, payload))
        return self._release(final=False)

    def _release(self, final: bool) -> list:
        out = []
        window = self.p.min_length + self.p.memory
        while self._pending and (final or len(self._pending) >= window):
            frame, ids, xy, payload = self._pending.popleft()
            keep = self._count[ids] >= self.p.min_length  # the stub filter
            if isinstance(payload, pd.DataFrame):
                rows = payload.reset_index(drop=True)[keep]
                rows.insert(0, "particle", ids[keep])
                rows.insert(0, "frame", frame)
                out.append(rows)
            else:
                out.append(_rows(float(frame), ids, xy, payload, keep))
        return out

    def close(self) -> list:
        """Flush everything still buffered (DataFrames; arrays after :meth:`feed_array`)."""
        out = []
        if self.linker is None and self._seed_buf:
            self.n_seed = len(self._seed_buf) - 1
            buf, self._seed_buf = self._seed_buf, []
            if not (len(buf) >= 2 or not self.p.predict):
                self.p = LinkParams(**{**self.p.__dict__, "predict": False})
            self._start()
            for fr, xy, pl in buf:
                out.extend(self._link(fr, xy, pl))
        out.extend(self._release(final=True))
        return out

    def close_array(self) -> list[np.ndarray]:
        """Flush everything still buffered, as arrays (see :meth:`feed_array`)."""
        self._set_mode("array")
        return self.close()

def link_frames(features: pd.DataFrame, params: LinkParams, surface: Surface,
                zmin: float | None = None, zmax: float | None = None) -> pd.DataFrame:
    """Link an in-memory feature table with :class:`StreamLinker`.

    Parameters
    ----------
    features : pandas.DataFrame
        Located beads, columns ``frame, x, y`` and any others (carried along).
    params : LinkParams
        Linking settings.
    surface : heapseg.geometry.Surface
        The free surface; the flow predictor's cells live in its frame.
    zmin, zmax : float, optional
        Range of zs (pixels, normal to the surface) the predictor covers; default
        the range of the features.

    Returns
    -------
    tracks : pandas.DataFrame
        Columns ``frame, particle`` and the other columns of ``features``; tracks
        shorter than ``params.min_length`` are dropped.

    Raises
    ------
    heapseg.errors.InputError
        If ``features`` is empty.
    """
    if len(features) == 0:
        raise InputError("no particles to link")
    if zmin is None or zmax is None:
        _, zs = surface.to_surface(features["x"].to_numpy(), features["y"].to_numpy())
        zmin = float(zs.min()) if zmin is None else zmin
        zmax = float(zs.max()) + 1 if zmax is None else zmax
    sl = StreamLinker(params, surface, zmin, zmax)
    parts = []
    for fr, f in features.groupby("frame", sort=True):
        parts.extend(sl.feed(int(fr), f.drop(columns=["frame"])))
    parts.extend(sl.close())
    parts = [p for p in parts if len(p)]
    if not parts:
        return pd.DataFrame(columns=["frame", "particle"] + [c for c in features.columns if c != "frame"])
    return pd.concat(parts, ignore_index=True)


# --- compiled assignment (numba; cached on disk after first use) -----------------------

@njit(cache=True)
def _bins(pts, x0, y0, h, nx, ny):
    """Points sorted into square cells of side ``h`` (CSR: ``start`` per cell, ``order``)."""
    n = pts.shape[0]
    cell = np.empty(n, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for i in range(n):
        cx = min(max(int((pts[i, 0] - x0) / h), 0), nx - 1)
        cy = min(max(int((pts[i, 1] - y0) / h), 0), ny - 1)
        cell[i] = cx * ny + cy
        start[cell[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return start, order


@njit(cache=True)
def _assign(pred, new, r):
    """Source (row of ``pred``) of each row of ``new``, -1 for none.

    The rule of :meth:`PredictiveLinker.next_level`: mutual nearest neighbours within
    ``r`` (strictly) are linked; the remaining predictions and features are then
    linked pairwise by increasing distance among all pairs within ``r`` (inclusive,
    as :meth:`scipy.spatial.cKDTree.sparse_distance_matrix`), each used once."""
    n, m = pred.shape[0], new.shape[0]
    src = np.full(m, -1, np.int64)
    if n == 0 or m == 0:
        return src
    x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
    for pts in (pred, new):
        for i in range(pts.shape[0]):
            x0 = min(x0, pts[i, 0])
            x1 = max(x1, pts[i, 0])
            y0 = min(y0, pts[i, 1])
            y1 = max(y1, pts[i, 1])
    h = max(r, 1e-9)
    # cells of side >= r: all neighbours within r are in the 3 x 3 block around a point;
    # coarser cells when the points are sparse over a large area (bounded memory)
    while (int((x1 - x0) / h) + 1) * (int((y1 - y0) / h) + 1) > 8 * (n + m) + 4096:
        h *= 2.0
    nx = int((x1 - x0) / h) + 1
    ny = int((y1 - y0) / h) + 1
    r2 = r * r
    sn, on = _bins(new, x0, y0, h, nx, ny)
    # nearest feature of each prediction and nearest prediction of each feature, both
    # strictly within r (cKDTree.query's distance_upper_bound), from one scan of the pairs
    j1 = np.full(n, -1, np.int64)
    i1 = np.full(m, -1, np.int64)
    bj = np.full(m, r2)
    for s in range(n):
        px, py = pred[s, 0], pred[s, 1]
        cx = min(max(int((px - x0) / h), 0), nx - 1)
        cy = min(max(int((py - y0) / h), 0), ny - 1)
        best = r2
        ylo, yhi = max(cy - 1, 0), min(cy + 1, ny - 1)
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            # cells (ax, ylo..yhi) are consecutive in the CSR order
            for k in range(sn[ax * ny + ylo], sn[ax * ny + yhi + 1]):
                j = on[k]
                dx = new[j, 0] - px
                dy = new[j, 1] - py
                d2 = dx * dx + dy * dy
                if d2 < best:
                    best = d2
                    j1[s] = j
                if d2 < bj[j]:
                    bj[j] = d2
                    i1[j] = s
    used = np.zeros(n, np.bool_)
    for s in range(n):
        j = j1[s]
        if j >= 0 and i1[j] == s:
            src[j] = s
            used[s] = True
    # candidate pairs among the rest (two passes: count, then fill)
    npair = 0
    for rep in range(2):
        if rep == 1:
            ps = np.empty(npair, np.int64)
            pj = np.empty(npair, np.int64)
            pd2 = np.empty(npair, np.float64)
            npair = 0
        for s in range(n):
            if used[s]:
                continue
            cx = min(max(int((pred[s, 0] - x0) / h), 0), nx - 1)
            cy = min(max(int((pred[s, 1] - y0) / h), 0), ny - 1)
            for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
                for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                    c = ax * ny + ay
                    for k in range(sn[c], sn[c + 1]):
                        j = on[k]
                        if src[j] >= 0:
                            continue
                        dx = new[j, 0] - pred[s, 0]
                        dy = new[j, 1] - pred[s, 1]
                        d2 = dx * dx + dy * dy
                        if d2 <= r2:
                            if rep == 1:
                                ps[npair] = s
                                pj[npair] = j
                                pd2[npair] = d2
                            npair += 1
    if npair == 0:
        return src
    order = np.argsort(pd2, kind="mergesort")
    for k in order:
        s, j = ps[k], pj[k]
        if used[s] or src[j] >= 0:
            continue
        used[s] = True
        src[j] = s
    return src


@njit(cache=True)
def _rows(frame, ids, xy, data, keep):
    """Released rows ``frame, particle, x, y, *data`` of the features with ``keep``."""
    m = 0
    for i in range(keep.shape[0]):
        m += keep[i]
    k = data.shape[1]
    out = np.empty((m, 4 + k))
    r = 0
    for i in range(keep.shape[0]):
        if not keep[i]:
            continue
        out[r, 0] = frame
        out[r, 1] = ids[i]
        out[r, 2] = xy[i, 0]
        out[r, 3] = xy[i, 1]
        for q in range(k):
            out[r, 4 + q] = data[i, q]
        r += 1
    return out


