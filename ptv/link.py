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

__all__ = ["LinkParams", "FlowPredictor", "PredictiveLinker", "StreamLinker", "seed_velocity", "link_frames"]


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


class _Grid:
    """Cells of the surface frame: xs in steps of cell_x d, zs in steps of cell_z d."""

    def __init__(self, surface: Surface, d: float, cell_x: float, cell_z: float, zmin: float, zmax: float):
        self.surface = surface
        self.hx, self.hz = cell_x * d, cell_z * d
        self.x0, self.z0 = -2 * d, zmin
        self.nx = max(1, int(np.ceil((surface.length + 4 * d) / self.hx)))
        self.nz = max(1, int(np.ceil((zmax - zmin) / self.hz)))

    def index(self, x, y):
        """Cell (``i * nz + j``) of image points ``x, y``; points outside go to the edge cells."""
        s = self.surface
        t, n = s.tangent, s.normal
        x = np.ascontiguousarray(np.atleast_1d(x), dtype=np.float64)
        y = np.ascontiguousarray(np.atleast_1d(y), dtype=np.float64)
        return _cell_index(x, y, float(s.x0), float(s.y0), float(t[0]), float(t[1]), float(n[0]), float(n[1]),
                           float(self.x0), float(self.hx), self.nx, float(self.z0), float(self.hz), self.nz)


def seed_velocity(frames_xy: list[np.ndarray], grid: _Grid, d: float, max_disp: float | None = None,
                  bin_frac: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Initial velocity guess per grid cell from displacement histograms (no linking).

    Parameters
    ----------
    frames_xy : list of (n, 2) arrays
        Feature positions in consecutive frames (at least two).
    grid : _Grid
    d : float
        Diameter, pixels.
    max_disp : float, optional
        Largest displacement considered (default 0.9 d).

    Returns
    -------
    v : (ncells, 2) displacement per frame, pixels; n : (ncells,) support counts.
    """
    max_disp = 0.9 * d if max_disp is None else max_disp
    ncell = grid.nx * grid.nz
    nb = int(np.ceil(max_disp / (bin_frac * d)))
    edges = np.linspace(-max_disp, max_disp, 2 * nb + 1)
    nbin = 2 * nb
    hist_z = np.zeros(ncell * nbin * nbin)
    for a, b in zip(frames_xy[:-1], frames_xy[1:]):
        if len(a) == 0 or len(b) == 0:
            continue
        # every pair within max_disp (the pairs of cKDTree.sparse_distance_matrix; compiled:
        # no scipy.spatial import, ~0.1-0.2 s of a short run)
        ia, ib = _pairs_within(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                               float(max_disp))
        if ia.size == 0:
            continue
        disp = b[ib] - a[ia]
        # heap flow goes downstream: displacements with an upstream component are the
        # neighbour-behind aliases of a row moving at u (u - s); drop them
        t = grid.surface.tangent
        down = disp @ t >= -0.15 * d
        ia, ib, disp = ia[down], ib[down], disp[down]
        cell = grid.index(a[ia, 0], a[ia, 1])
        bx, by = _hist_bin(disp[:, 0], edges), _hist_bin(disp[:, 1], edges)
        ok = (bx >= 0) & (by >= 0)
        hist_z += np.bincount(((cell * nbin + bx) * nbin + by)[ok], minlength=hist_z.size)
    hist_z = hist_z.reshape(ncell, nbin, nbin)
    # smooth each histogram a little and take its peak
    import cv2

    centres = 0.5 * (edges[1:] + edges[:-1])
    v = np.zeros((ncell, 2))
    n = np.zeros(ncell)
    # a mild prior for small displacements breaks ties between a match and an alias
    cx, cy = np.meshgrid(centres, centres, indexing="ij")
    prior = np.exp(-(cx ** 2 + cy ** 2) / (2 * (0.6 * d) ** 2)).astype(np.float32)
    for c in range(ncell):
        h = cv2.GaussianBlur(hist_z[c].astype(np.float32), (0, 0), 1.0) * prior
        if h.max() <= 0:
            continue
        i, j = np.unravel_index(int(np.argmax(h)), h.shape)
        v[c] = centres[i], centres[j]
        n[c] = hist_z[c].sum()
    return v, n


@njit(cache=True)
def _pairs_within(a, b, r):
    """Index pairs ``(i, j)`` with ``|a_i - b_j| <= r`` (points ``(n, 2)``), through square
    cells of side ``r`` (the 3 x 3 cells around each point of ``a``)."""
    nb = b.shape[0]
    x0, y0 = b[:, 0].min(), b[:, 1].min()
    nx = int((b[:, 0].max() - x0) / r) + 1
    ny = int((b[:, 1].max() - y0) / r) + 1
    cell = np.empty(nb, np.int64)
    for j in range(nb):
        cell[j] = int((b[j, 0] - x0) / r) * ny + int((b[j, 1] - y0) / r)
    order = np.argsort(cell, kind="mergesort")
    start = np.zeros(nx * ny + 1, np.int64)
    for j in range(nb):
        start[cell[j] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    r2 = r * r
    cap = 16 * a.shape[0] + 16
    ia = np.empty(cap, np.int64)
    ib = np.empty(cap, np.int64)
    m = 0
    for i in range(a.shape[0]):
        fx, fy = (a[i, 0] - x0) / r, (a[i, 1] - y0) / r
        cx, cy = int(np.floor(fx)), int(np.floor(fy))
        for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
            for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
                c = gx * ny + gy
                for q in range(start[c], start[c + 1]):
                    j = order[q]
                    dx, dy = a[i, 0] - b[j, 0], a[i, 1] - b[j, 1]
                    if dx * dx + dy * dy <= r2:
                        if m == cap:
                            cap *= 2
                            ia2 = np.empty(cap, np.int64)
                            ib2 = np.empty(cap, np.int64)
                            ia2[:m] = ia[:m]
                            ib2[:m] = ib[:m]
                            ia, ib = ia2, ib2
                        ia[m] = i
                        ib[m] = j
                        m += 1
    return ia[:m], ib[:m]


def _hist_bin(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin of each ``x`` as :func:`numpy.histogram2d` assigns it (``[e_k, e_k+1)``, the last
    bin closed), -1 outside the edges."""
    k = np.searchsorted(edges, x, side="right") - 1
    k[x == edges[-1]] -= 1
    k[(k < 0) | (k >= len(edges) - 1)] = -1
    return k


class FlowPredictor:
    """Binned running-mean velocity field used as a trackpy predictor.

    Called by :class:`trackpy.linking.Linker` as ``predictor(t1, points)``: returns
    each point's position moved by the local mean displacement per frame times
    ``t1 - point.t``.
    """

    def __init__(self, grid: _Grid, v0: np.ndarray | None = None, n0: np.ndarray | None = None, ema: float = 0.2):
        ncell = grid.nx * grid.nz
        self.grid = grid
        self.ema = ema
        self.v = np.zeros((ncell, 2)) if v0 is None else np.array(v0, float)
        self.n = np.zeros(ncell) if n0 is None else np.array(n0, float)
        self._fill()

    def _fill(self):
        """Cells without data take the value of the nearest cell with data along zs, else along xs."""
        ok = self.n > 0
        if ok.all() or not ok.any():
            self._vfilled = self.v.copy()
            return
        g = self.grid
        v = self.v.reshape(g.nx, g.nz, 2).copy()
        _fill_gaps(v, ok.reshape(g.nx, g.nz))
        self._vfilled = v.reshape(-1, 2)

    def __call__(self, t1, points):
        if not points:
            return np.zeros((0, 2))
        pos = np.array([p.pos for p in points], dtype=float)
        dt = np.array([t1 - p.t for p in points], dtype=float)
        return self.predict_array(pos, dt)

    def cells_of(self, pos: np.ndarray) -> np.ndarray:
        """Grid cells of ``pos`` (n, 2); the last answer is reused for the same array and surface."""
        m = getattr(self, "_memo", None)
        if m is not None and m[0] is pos and m[1] is self.grid.surface:
            return m[2]
        c = self.grid.index(pos[:, 0], pos[:, 1])
        self._memo = (pos, self.grid.surface, c)
        return c

    def predict_array(self, pos: np.ndarray, dt) -> np.ndarray:
        """Predicted positions of ``pos`` (n, 2) after ``dt`` frames (scalar or (n,))."""
        c = self.cells_of(pos)
        if np.ndim(dt) == 0:
            return _shift(np.ascontiguousarray(pos, dtype=np.float64), self._vfilled, c, float(dt))
        dt = np.broadcast_to(np.asarray(dt, float), (len(pos),))
        return pos + self._vfilled[c] * dt[:, None]

    def update(self, xy0: np.ndarray, disp: np.ndarray, cells: np.ndarray | None = None):
        """Blend the mean linked displacement per cell (per frame) into the field.

        ``cells``: the grid cells of ``xy0`` if already known (:meth:`cells_of`)."""
        if len(disp) == 0:
            return
        c = self.grid.index(xy0[:, 0], xy0[:, 1]) if cells is None else cells
        # per cell: v <- mean (first data) or (1 - ema) v + ema mean (compiled, in place)
        first = _blend(np.ascontiguousarray(c, dtype=np.int64), np.ascontiguousarray(disp, dtype=np.float64),
                       self.v, self.n, self._vfilled, float(self.ema))
        self._refresh(first)

    def update_source(self, src: np.ndarray, xy: np.ndarray, pxy: np.ndarray, gap: int) -> int:
        """:meth:`update` from a linked frame pair: feature ``j`` of ``xy`` continues row
        ``src[j]`` of ``pxy`` (-1: none), ``gap`` frames earlier.  Returns the number of links."""
        cells = self.cells_of(pxy)
        nl, first = _blend_source(np.ascontiguousarray(src, dtype=np.int64), xy, pxy, cells, float(gap),
                                  self.v, self.n, self._vfilled, float(self.ema))
        if nl:
            self._refresh(first)
        return int(nl)

    def _refresh(self, first: bool):
        self._updates = getattr(self, "_updates", 0) + 1
        # the gap filling (interpolation into empty cells) is refreshed when cells gain
        # their first data and every few frames otherwise (between refreshes the cells
        # with data were copied into the filled field by _blend_sums)
        if first or self._updates % 5 == 0:
            self._fill()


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
            from trackpy.linking import Linker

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
    """Link an in-memory feature table (``frame, x, y, ...``) with :class:`StreamLinker`."""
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
def _cell_index(x, y, sx0, sy0, t0, t1, n0, n1, gx0, hx, nx, gz0, hz, nz):
    """:meth:`_Grid.index`: surface-frame coordinates (:meth:`Surface.to_surface`), then cells."""
    out = np.empty(x.shape[0], np.int64)
    for k in range(x.shape[0]):
        dx = x[k] - sx0
        dy = y[k] - sy0
        xs = dx * t0 + dy * t1
        zs = dx * n0 + dy * n1
        i = min(max(int((xs - gx0) / hx), 0), nx - 1)
        j = min(max(int((zs - gz0) / hz), 0), nz - 1)
        out[k] = i * nz + j
    return out


@njit(cache=True)
def _blend_sums(cnt, s, v, n, vfilled, ema):
    """Per cell with data: v <- mean (first data) or (1 - ema) v + ema mean; n += count;
    the filled field takes the new v.  In place; True if a cell got its first data."""
    first = False
    for q in range(n.shape[0]):
        if cnt[q] == 0:
            continue
        for a in range(2):
            m = s[q, a] / cnt[q]
            if n[q] == 0:
                v[q, a] = m
            else:
                v[q, a] = (1 - ema) * v[q, a] + ema * m
            vfilled[q, a] = v[q, a]
        if n[q] == 0:
            first = True
        n[q] += cnt[q]
    return first


@njit(cache=True)
def _blend(c, disp, v, n, vfilled, ema):
    """:meth:`FlowPredictor.update`: displacements ``disp`` starting in cells ``c``."""
    cnt = np.zeros(n.shape[0], np.int64)
    s = np.zeros((n.shape[0], 2))
    for k in range(c.shape[0]):
        cnt[c[k]] += 1
        s[c[k], 0] += disp[k, 0]
        s[c[k], 1] += disp[k, 1]
    return _blend_sums(cnt, s, v, n, vfilled, ema)


@njit(cache=True)
def _blend_source(src, xy, pxy, cprev, gap, v, n, vfilled, ema):
    """:meth:`FlowPredictor.update_source`: the links ``src`` of ``xy`` to ``pxy`` (cells ``cprev``)."""
    cnt = np.zeros(n.shape[0], np.int64)
    s = np.zeros((n.shape[0], 2))
    nl = 0
    for j in range(src.shape[0]):
        i = src[j]
        if i < 0:
            continue
        q = cprev[i]
        cnt[q] += 1
        s[q, 0] += (xy[j, 0] - pxy[i, 0]) / gap
        s[q, 1] += (xy[j, 1] - pxy[i, 1]) / gap
        nl += 1
    if nl == 0:
        return 0, False
    return nl, _blend_sums(cnt, s, v, n, vfilled, ema)


@njit(cache=True)
def _shift(pos, vfilled, c, dt):
    """``pos + vfilled[c] * dt`` (:meth:`FlowPredictor.predict_array`, scalar ``dt``)."""
    out = np.empty_like(pos)
    for i in range(pos.shape[0]):
        out[i, 0] = pos[i, 0] + vfilled[c[i], 0] * dt
        out[i, 1] = pos[i, 1] + vfilled[c[i], 1] * dt
    return out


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


@njit(cache=True)
def _fill_gaps(v, okg):
    """:meth:`FlowPredictor._fill` in place on ``v`` (nx, nz, 2): linear interpolation
    (:func:`numpy.interp`, constant beyond the ends) along zs within each column with
    data, then along xs between those columns."""
    nx, nz = okg.shape
    xz = np.arange(nz).astype(np.float64)
    for i in range(nx):
        js = np.flatnonzero(okg[i])
        if js.size:
            xp = js.astype(np.float64)
            fp = np.empty(js.size)
            for k in range(2):
                for q in range(js.size):
                    fp[q] = v[i, js[q], k]
                v[i, :, k] = np.interp(xz, xp, fp)
    ii = np.flatnonzero(okg.sum(axis=1) > 0)
    xx = np.arange(nx).astype(np.float64)
    xp = ii.astype(np.float64)
    fp = np.empty(ii.size)
    for j in range(nz):
        for k in range(2):
            for q in range(ii.size):
                fp[q] = v[ii[q], j, k]
            v[:, j, k] = np.interp(xx, xp, fp)
