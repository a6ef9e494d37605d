"""Benchmark: per-frame linking cost of ``ptv.link.StreamLinker`` (array path), same features, same process.

Compared, on the same feature lists (the synthetic video's true positions with
0.1 px location noise, 1 % of the detections dropped, rows shuffled; the rising
surface of the truth set before each frame, as ``ptv.track`` does):

* ``feed_array``: the array path :func:`ptv.track` uses;
* ``feed``: the DataFrame path of the same linker;
* ``reference``: the previous implementation (commit 5760bc2, kept verbatim below:
  cKDTree queries and a Python loop for the assignment, pandas rows per frame,
  ``np.intersect1d`` for the predictor update);
* ``trackpy``: :class:`trackpy.linking.Linker` (what ``trackpy.link`` runs) with the
  same flow predictor, search range and stub filter (``LinkParams(engine="trackpy")``),
  on the first ``--tp-frames`` frames (it is slow).

CPU time of this process (``time.process_time``; the machine is shared).  Agreement:
the track partition against the reference (identical ids expected), the fraction of
correctly linked displacements against the truth, and the links shared with trackpy.

    python benchmarks/bench_link.py [--frames 200] [--tp-frames 40] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np
import pandas as pd

from heapseg.geometry import Surface
from ptv.link import LinkParams, StreamLinker


def load_features(work: Path, n_frames: int, seed: int = 0):
    """Per-frame (frame, xy, data, surface); data columns: true id, row index in the frame."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_ptv import make_video

    truth = make_video(work / "short", n_frames)
    traj = pd.read_csv(work / "short" / "trajectories.csv.gz", usecols=["frame", "id", "x", "y"])
    s0 = Surface.from_points(truth["surface"])
    rise = truth["vertical_rise_px_per_frame"]
    rng = np.random.default_rng(seed)
    feeds = []
    for fr, g in traj.groupby("frame", sort=True):
        if fr >= n_frames:
            break
        g = g.iloc[rng.permutation(len(g))]
        g = g[rng.random(len(g)) > 0.01]
        xy = g[["x", "y"]].to_numpy(float) + rng.normal(0, 0.1, (len(g), 2))
        data = np.c_[g["id"].to_numpy(float), np.arange(len(g), dtype=float)]
        feeds.append((int(fr), xy, data, s0.shifted(-fr * rise)))
    return truth, s0, feeds


def _linker(cls, params, s0, d):
    return cls(params, s0, -14 * d, 2 * d)  # the band ptv.track links (TrackParams depth, above)


def run_array(feeds, s0, d, params=None):
    sl = _linker(StreamLinker, params or LinkParams(d), s0, d)
    out = []
    for fr, xy, data, s in feeds:
        sl.grid.surface = s
        out += sl.feed_array(fr, xy, data)
    out += sl.close_array()
    return np.concatenate(out)


def _frames(feeds):
    return [pd.DataFrame({"x": xy[:, 0], "y": xy[:, 1], "tid": data[:, 0], "idx": data[:, 1]})
            for _, xy, data, _ in feeds]


def run_frame(cls, feeds, dfs, s0, d, params=None):
    sl = _linker(cls, params or LinkParams(d), s0, d)
    out = []
    for (fr, _, _, s), f in zip(feeds, dfs):
        sl.grid.surface = s
        out += sl.feed(fr, f)
    out += sl.close()
    a = pd.concat(out, ignore_index=True)
    return a[["frame", "particle", "x", "y", "tid", "idx"]].to_numpy(float)


def links(a: np.ndarray) -> set:
    """Linked displacements as ((frame, idx), (frame', idx')) of consecutive detections of a track."""
    o = np.lexsort((a[:, 0], a[:, 1]))
    a = a[o]
    same = a[1:, 1] == a[:-1, 1]
    k0 = a[:-1][same][:, [0, 5]].astype(np.int64)
    k1 = a[1:][same][:, [0, 5]].astype(np.int64)
    return set(zip(map(tuple, k0), map(tuple, k1)))


def truth_score(a: np.ndarray) -> tuple[float, int]:
    """Fraction of linked displacements joining two detections of the same true particle."""
    o = np.lexsort((a[:, 0], a[:, 1]))
    a = a[o]
    same = a[1:, 1] == a[:-1, 1]
    return float((a[1:, 4] == a[:-1, 4])[same].mean()), int(same.sum())


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when both link the same detections (keyed by frame, row) into the same tracks."""
    ka = {(int(f), int(i)): int(p) for f, p, i in a[:, [0, 1, 5]]}
    kb = {(int(f), int(i)): int(p) for f, p, i in b[:, [0, 1, 5]]}
    if ka.keys() != kb.keys():
        return False
    fwd, bwd = {}, {}
    for k, p in ka.items():
        q = kb[k]
        if fwd.setdefault(p, q) != q or bwd.setdefault(q, p) != p:
            return False
    return True


def cpu(fn, *args, repeat=3):
    """Best CPU time of ``repeat`` runs (the first, with imports and compilation, excluded)."""
    res = fn(*args)
    best = np.inf
    for _ in range(repeat):
        t = time.process_time()
        res = fn(*args)
        best = min(best, time.process_time() - t)
    return best, res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200, help="frames linked (the synthetic video's length)")
    ap.add_argument("--tp-frames", type=int, default=40, help="frames linked with trackpy's Linker")
    ap.add_argument("--workdir", default=None, help="folder of the synthetic video (bench_ptv layout: DIR/short)")
    args = ap.parse_args(argv)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_link_"))
    truth, s0, feeds = load_features(work, args.frames)
    d = float(truth["diameter_px"])
    n = len(feeds)
    print(f"{n} frames, {np.mean([len(f[1]) for f in feeds]):.0f} features/frame, d = {d:g} px, "
          f"surface speed {truth['us_inlet_px_per_frame'] / d:.2f} d/frame")
    dfs = _frames(feeds)
    t_arr, a_arr = cpu(run_array, feeds, s0, d)
    t_df, a_df = cpu(run_frame, StreamLinker, feeds, dfs, s0, d)
    t_ref, a_ref = cpu(run_frame, _RefStreamLinker, feeds, dfs, s0, d)
    m = min(args.tp_frames, n)
    t_tp, a_tp = cpu(run_frame, StreamLinker, feeds[:m], dfs[:m], s0, d, LinkParams(d, engine="trackpy"), repeat=1)
    t_arr_m, a_arr_m = cpu(run_array, feeds[:m], s0, d)
    rows = [("feed_array", t_arr / n, a_arr), ("feed (DataFrame)", t_df / n, a_df),
            ("reference (previous)", t_ref / n, a_ref)]
    print(f"\n{'linker':<28}{'CPU ms/frame':>14}{'links':>10}{'correct vs truth':>18}{'wrong':>8}")
    rows.append((f"trackpy Linker ({m} frames)", t_tp / m, a_tp))
    for name, ms, a in rows:
        sc, nl = truth_score(a)
        print(f"{name:<28}{ms * 1e3:>14.3f}{nl:>10d}{sc:>18.5f}{round((1 - sc) * nl):>8d}")
    print(f"\nspeed-up of feed_array: {t_ref / t_arr:.2f}x the reference, {t_df / t_arr:.2f}x feed, "
          f"{(t_tp / m) / (t_arr_m / m):.1f}x trackpy's Linker (on {m} frames: {t_arr_m / m * 1e3:.3f} ms/frame)")
    print(f"same track partition as the reference: feed_array {same_partition(a_arr, a_ref)}, "
          f"feed {same_partition(a_df, a_ref)}; identical rows: "
          f"{a_arr.shape == a_ref.shape and bool(np.array_equal(a_arr, a_ref))}")
    la, lt = links(a_arr_m), links(a_tp)
    print(f"links shared with trackpy ({m} frames): {len(la & lt) / max(1, len(la)):.5f} of feed_array's, "
          f"{len(la & lt) / max(1, len(lt)):.5f} of trackpy's")
    return 0


# --- the previous implementation (ptv/link.py at commit 5760bc2), verbatim, for timing --------


class _RefGrid:
    """Cells of the surface frame: xs in steps of cell_x d, zs in steps of cell_z d."""

    def __init__(self, surface: Surface, d: float, cell_x: float, cell_z: float, zmin: float, zmax: float):
        self.surface = surface
        self.hx, self.hz = cell_x * d, cell_z * d
        self.x0, self.z0 = -2 * d, zmin
        self.nx = max(1, int(np.ceil((surface.length + 4 * d) / self.hx)))
        self.nz = max(1, int(np.ceil((zmax - zmin) / self.hz)))

    def index(self, x, y):
        xs, zs = self.surface.to_surface(x, y)
        i = np.clip(((xs - self.x0) / self.hx).astype(int), 0, self.nx - 1)
        j = np.clip(((zs - self.z0) / self.hz).astype(int), 0, self.nz - 1)
        return i * self.nz + j


def _ref_seed_velocity(frames_xy: list[np.ndarray], grid: _RefGrid, d: float, max_disp: float | None = None,
                  bin_frac: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Initial velocity guess per grid cell from displacement histograms (no linking).

    Parameters
    ----------
    frames_xy : list of (n, 2) arrays
        Feature positions in consecutive frames (at least two).
    grid : _RefGrid
    d : float
        Diameter, pixels.
    max_disp : float, optional
        Largest displacement considered (default 0.9 d).

    Returns
    -------
    v : (ncells, 2) displacement per frame, pixels; n : (ncells,) support counts.
    """
    from scipy.spatial import cKDTree

    max_disp = 0.9 * d if max_disp is None else max_disp
    ncell = grid.nx * grid.nz
    nb = int(np.ceil(max_disp / (bin_frac * d)))
    edges = np.linspace(-max_disp, max_disp, 2 * nb + 1)
    hist = np.zeros((grid.nx, 2 * nb, 2 * nb))
    hist_z = np.zeros((ncell, 2 * nb, 2 * nb))
    for a, b in zip(frames_xy[:-1], frames_xy[1:]):
        if len(a) == 0 or len(b) == 0:
            continue
        pairs = cKDTree(a).query_ball_tree(cKDTree(b), max_disp)
        ia = np.repeat(np.arange(len(a)), [len(p) for p in pairs])
        ib = np.fromiter((j for p in pairs for j in p), int, count=len(ia))
        if ia.size == 0:
            continue
        disp = b[ib] - a[ia]
        # heap flow goes downstream: displacements with an upstream component are the
        # neighbour-behind aliases of a row moving at u (u - s); drop them
        t = grid.surface.tangent
        down = disp @ t >= -0.15 * d
        ia, ib, disp = ia[down], ib[down], disp[down]
        cell = grid.index(a[ia, 0], a[ia, 1])
        for c in np.unique(cell):
            sel = cell == c
            h, _, _ = np.histogram2d(disp[sel, 0], disp[sel, 1], bins=(edges, edges))
            hist_z[c] += h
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
    del hist
    return v, n


class _RefFlowPredictor:
    """Binned running-mean velocity field used as a trackpy predictor.

    Called by :class:`trackpy.linking.Linker` as ``predictor(t1, points)``: returns
    each point's position moved by the local mean displacement per frame times
    ``t1 - point.t``.
    """

    def __init__(self, grid: _RefGrid, v0: np.ndarray | None = None, n0: np.ndarray | None = None, ema: float = 0.2):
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
        okg = ok.reshape(g.nx, g.nz)
        for i in range(g.nx):
            js = np.flatnonzero(okg[i])
            if js.size:
                for k in range(2):
                    v[i, :, k] = np.interp(np.arange(g.nz), js, v[i, js, k])
        colok = okg.any(axis=1)
        ii = np.flatnonzero(colok)
        for j in range(g.nz):
            for k in range(2):
                v[:, j, k] = np.interp(np.arange(g.nx), ii, v[ii, j, k])
        self._vfilled = v.reshape(-1, 2)

    def __call__(self, t1, points):
        if not points:
            return np.zeros((0, 2))
        pos = np.array([p.pos for p in points], dtype=float)
        dt = np.array([t1 - p.t for p in points], dtype=float)
        return self.predict_array(pos, dt)

    def predict_array(self, pos: np.ndarray, dt) -> np.ndarray:
        """Predicted positions of ``pos`` (n, 2) after ``dt`` frames (scalar or (n,))."""
        c = self.grid.index(pos[:, 0], pos[:, 1])
        dt = np.broadcast_to(np.asarray(dt, float), (len(pos),))
        return pos + self._vfilled[c] * dt[:, None]

    def update(self, xy0: np.ndarray, disp: np.ndarray):
        """Blend the mean linked displacement per cell (per frame) into the field."""
        if len(disp) == 0:
            return
        c = self.grid.index(xy0[:, 0], xy0[:, 1])
        ncell = len(self.n)
        cnt = np.bincount(c, minlength=ncell)
        has = cnt > 0
        mean = np.zeros((ncell, 2))
        for k in range(2):
            mean[has, k] = np.bincount(c, weights=disp[:, k], minlength=ncell)[has] / cnt[has]
        new = has & (self.n == 0)
        old = has & (self.n > 0)
        self.v[new] = mean[new]
        self.v[old] = (1 - self.ema) * self.v[old] + self.ema * mean[old]
        self.n += cnt
        self._updates = getattr(self, "_updates", 0) + 1
        # the gap filling (interpolation into empty cells) is refreshed when cells gain
        # their first data and every few frames otherwise
        if new.any() or self._updates % 5 == 0:
            self._fill()
        else:
            self._vfilled[has] = self.v[has]


class _RefPt:
    """Minimal stand-in for trackpy's Point, for calling a trackpy-style predictor."""

    __slots__ = ("pos", "t")

    def __init__(self, pos, t):
        self.pos, self.t = pos, t


class _RefPredictiveLinker:
    """Vectorised frame-to-frame linker around predicted positions (``memory = 0``).

    Has the part of :class:`trackpy.linking.Linker`'s interface that
    :class:`StreamLinker` uses: ``init_level``, ``next_level``, ``particle_ids``.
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

    def init_level(self, coords, t, extra_data=None):
        coords = np.asarray(coords, float).reshape(-1, 2)
        self.ndim = 2
        self.hash = True
        self._pos, self._t = coords, t
        self._ids = np.arange(len(coords), dtype=np.int64)
        self._next = len(coords)

    @property
    def particle_ids(self):
        return self._ids

    def _predict(self, t1):
        if self.predictor is None or len(self._pos) == 0:
            return self._pos
        if isinstance(self.predictor, _RefFlowPredictor):
            return self.predictor.predict_array(self._pos, t1 - self._t)
        return np.array(list(self.predictor(t1, [_RefPt(p, self._t) for p in self._pos])), float)

    def next_level(self, coords, t, extra_data=None):
        from scipy.spatial import cKDTree

        new = np.asarray(coords, float).reshape(-1, 2)
        m = len(new)
        ids = np.full(m, -1, np.int64)
        R = self.search_range
        if m and len(self._pos):
            pred = self._predict(t)
            tn, tp_ = cKDTree(new), cKDTree(pred)
            d1, j1 = tn.query(pred, k=1, distance_upper_bound=R)
            e1, i1 = tp_.query(new, k=1, distance_upper_bound=R)
            n = len(pred)
            ok = np.isfinite(d1)
            src = np.flatnonzero(ok)
            mutual = src[i1[j1[src]] == src]
            ids[j1[mutual]] = self._ids[mutual]
            used_src = np.zeros(n, bool)
            used_src[mutual] = True
            # the rest: candidate pairs within R among unmatched, by increasing distance
            rest_s = np.flatnonzero(~used_src)
            rest_d = np.flatnonzero(ids < 0)
            if len(rest_s) and len(rest_d):
                sdm = cKDTree(pred[rest_s]).sparse_distance_matrix(cKDTree(new[rest_d]), R,
                                                                   output_type="ndarray")
                order = np.argsort(sdm["v"], kind="stable")
                taken_s = np.zeros(len(rest_s), bool)
                taken_d = np.zeros(len(rest_d), bool)
                for a, b in zip(sdm["i"][order].tolist(), sdm["j"][order].tolist()):
                    if taken_s[a] or taken_d[b]:
                        continue
                    taken_s[a] = taken_d[b] = True
                    ids[rest_d[b]] = self._ids[rest_s[a]]
        born = ids < 0
        ids[born] = np.arange(self._next, self._next + born.sum())
        self._next += int(born.sum())
        self._ids, self._pos, self._t = ids, new, t


class _RefStreamLinker:
    """Link frames one at a time; emit stub-filtered rows in frame order.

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
        from trackpy.linking import Linker

        self.p = params
        d = params.diameter_px
        self.grid = _RefGrid(surface, d, params.cell_x, params.cell_z, zmin, zmax)
        self.predictor = None
        self._Linker = Linker
        self.linker = None
        self.n_seed = n_seed if params.predict else 0
        self._seed_buf: list[tuple[int, pd.DataFrame]] = []
        self._pending: deque = deque()
        self._count = np.zeros(4096, np.int32)  # detections per track id (ids are 0, 1, 2, ...)
        self._prev = None  # (ids, xy) of the previous frame
        self.n_links = 0

    def _start(self):
        if self.p.predict:
            v0, n0 = _ref_seed_velocity([f[["x", "y"]].to_numpy(float) for _, f in self._seed_buf],
                                   self.grid, self.p.diameter_px)
            # the histogram peak is the displacement between *selected* frames; the
            # predictor works per frame of the file (a frame step S moves beads S times as far)
            fr = [fr_ for fr_, _ in self._seed_buf]
            gap = float(np.median(np.diff(fr))) if len(fr) > 1 else 1.0
            v0 = v0 / max(gap, 1.0)
            self.predictor = _RefFlowPredictor(self.grid, v0, n0, self.p.ema)
        if self.p.engine == "fast" and self.p.memory == 0:
            self.linker = _RefPredictiveLinker(self.p.radius, self.predictor)
        else:
            self.linker = self._Linker(self.p.radius, memory=self.p.memory,
                                       predictor=self.predictor,
                                       adaptive_stop=0.1 * self.p.diameter_px, adaptive_step=0.9)

    def feed(self, frame: int, feats: pd.DataFrame) -> list[pd.DataFrame]:
        """Add one frame's features (``x, y`` plus any columns); return finished rows."""
        out = []
        if self.linker is None:
            self._seed_buf.append((frame, feats))
            if len(self._seed_buf) <= self.n_seed:
                return out
            self._start()
            buf, self._seed_buf = self._seed_buf, []
            for fr, ft in buf:
                out.extend(self._link(fr, ft))
            return out
        return self._link(frame, feats)

    def _link(self, frame, feats):
        xy = feats[["x", "y"]].to_numpy(float)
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
            common, ia, ib = np.intersect1d(pid, ids, assume_unique=True, return_indices=True)
            if common.size:
                disp = (xy[ib] - pxy[ia]) / max(1, frame - pframe)
                self.n_links += common.size
                if self.predictor is not None:
                    self.predictor.update(pxy[ia], disp)
        self._prev = (ids, xy, frame)
        if len(ids):
            top = int(ids.max()) + 1
            if top > len(self._count):
                self._count = np.concatenate([self._count, np.zeros(max(top, len(self._count)), np.int32)])
            np.add.at(self._count, ids, 1)
        rows = feats.reset_index(drop=True).copy()
        rows.insert(0, "particle", ids)
        rows.insert(0, "frame", frame)
        self._pending.append(rows)
        return self._release(final=False)

    def _release(self, final: bool) -> list[pd.DataFrame]:
        out = []
        window = self.p.min_length + self.p.memory
        while self._pending and (final or len(self._pending) >= window):
            rows = self._pending.popleft()
            cnt = self._count[rows["particle"].to_numpy(np.int64)]
            out.append(rows[cnt >= self.p.min_length])
        return out

    def close(self) -> list[pd.DataFrame]:
        """Flush everything still buffered."""
        out = []
        if self.linker is None and self._seed_buf:
            self.n_seed = len(self._seed_buf) - 1
            buf, self._seed_buf = self._seed_buf, []
            if len(buf) >= 2 or not self.p.predict:
                self._start()
                for fr, ft in buf:
                    out.extend(self._link(fr, ft))
            else:
                self.p = LinkParams(**{**self.p.__dict__, "predict": False})
                self._start()
                for fr, ft in buf:
                    out.extend(self._link(fr, ft))
        out.extend(self._release(final=True))
        return out




if __name__ == "__main__":
    sys.exit(main())
