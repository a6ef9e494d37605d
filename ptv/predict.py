"""Flow prediction for linking: where a bead will be in the next frame.

:func:`seed_velocity` guesses the velocity of each cell of the surface frame from
displacement histograms of the first frames (no linking needed); :class:`FlowPredictor`
keeps a running mean of the linked displacements per cell and moves each bead by its
cell's mean before the linker searches around it.
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit

from heapseg.geometry import Surface

__all__ = ["seed_velocity", "FlowPredictor"]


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

    Parameters
    ----------
    grid : _Grid
        Cells of the surface frame (xs along the surface, zs normal to it).
    v0 : ndarray, shape (n_cells, 2), optional
        Initial displacement per frame of each cell, pixels (e.g. from
        :func:`seed_velocity`); default zero.
    n0 : ndarray, shape (n_cells,), optional
        Initial data count per cell (cells with 0 take their neighbours' value).
    ema : float
        Weight of the newest frame in each cell's running mean.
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
