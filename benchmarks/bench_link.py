"""Benchmark: per-frame linking cost of ``ptv.link.StreamLinker`` (array path), same features, same process.

Compared, on the same feature lists (the synthetic video's true positions with
0.1 px location noise, 1 % of the detections dropped, rows shuffled; the rising
surface of the truth set before each frame, as ``ptv.track`` does):

* ``feed_array``: the array path :func:`ptv.track` uses;
* ``feed``: the DataFrame path of the same linker;
* ``trackpy``: :class:`trackpy.linking.Linker` (what ``trackpy.link`` runs) with the
  same flow predictor, search range and stub filter (``LinkParams(engine="trackpy")``),
  on the first ``--tp-frames`` frames (it is slow).

CPU time of this process (``time.process_time``; the machine is shared).  Agreement:
the track partitions of the two paths (identical ids expected), the fraction of
correctly linked displacements against the truth, and the links shared with trackpy.
(The previous implementation, cKDTree queries and a Python assignment loop with pandas
rows per frame, took 4.5 ms/frame here at commit 5760bc2; ``git show 5760bc2:ptv/link.py``.)

    python benchmarks/bench_link.py [--frames 200] [--tp-frames 40] [--workdir DIR]
    python benchmarks/bench_link.py --kernels
    (either with ``--markdown PATH``: the result table as markdown too)

``--kernels``: each compiled helper of ``ptv.link`` against the NumPy it replaces
(``np.bincount(weights=)``, ``np.interp``, fancy indexing, ``np.column_stack``) on
inputs of a frame's size (1500 features, the 13 x 16 predictor grid of the default
heap), best of 7, with a check that the results are equal.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from _markdown import Report, add_option
from heapseg.geometry import Surface
from heapseg.ptv.link import LinkParams, StreamLinker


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


def kernels(markdown=None) -> int:
    """The compiled helpers of ptv.link against their NumPy one-liners, same inputs."""
    import functools

    from heapseg.ptv import link as L

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_locate import _best_us

    _best_us = functools.partial(_best_us, rep=200)  # noqa: F811 -- calls of a few microseconds
    rng = np.random.default_rng(0)
    n, nx, nz = 1500, 13, 16
    nc = nx * nz
    c = rng.integers(0, nc, n).astype(np.int64)
    disp, pos, vf = rng.normal(size=(n, 2)), rng.random((n, 2)) * 1000, rng.normal(size=(nc, 2))

    def blend_np(c, disp, v, cnt_n, vfilled, ema):
        cnt = np.bincount(c, minlength=len(cnt_n))
        sx = np.bincount(c, weights=disp[:, 0], minlength=len(cnt_n))
        sy = np.bincount(c, weights=disp[:, 1], minlength=len(cnt_n))
        has = cnt > 0
        m = np.c_[sx[has], sy[has]] / cnt[has, None]
        new = cnt_n[has] == 0
        v[has] = np.where(new[:, None], m, (1 - ema) * v[has] + ema * m)
        vfilled[has] = v[has]
        cnt_n[has] += cnt[has]
        return bool(new.any())

    def fill_np(v, okg):
        xz = np.arange(okg.shape[1], dtype=float)
        for i in range(okg.shape[0]):
            js = np.flatnonzero(okg[i])
            if js.size:
                for k in range(2):
                    v[i, :, k] = np.interp(xz, js.astype(float), v[i, js, k])
        ii = np.flatnonzero(okg.any(axis=1))
        xx = np.arange(okg.shape[0], dtype=float)
        for j in range(okg.shape[1]):
            for k in range(2):
                v[:, j, k] = np.interp(xx, ii.astype(float), v[ii, j, k])

    def rows_np(frame, ids, xy, data, keep):
        return np.column_stack([np.full(int(keep.sum()), frame), ids[keep], xy[keep], data[keep]])

    s = Surface(10.0, 75.0, 990.0, 400.0)
    g = L._Grid(s, 10.0, 8.0, 1.0, -140.0, 20.0)

    def index_np(x, y):
        t, nn = s.tangent, s.normal
        dx, dy = x - s.x0, y - s.y0
        i = np.clip(((dx * t[0] + dy * t[1] - g.x0) / g.hx).astype(np.int64), 0, g.nx - 1)
        j = np.clip(((dx * nn[0] + dy * nn[1] - g.z0) / g.hz).astype(np.int64), 0, g.nz - 1)
        return i * g.nz + j

    v1, n1, f1 = np.zeros((nc, 2)), np.zeros(nc), np.zeros((nc, 2))
    v2, n2, f2 = v1.copy(), n1.copy(), f1.copy()
    same_blend = all(L._blend(c, disp, v1, n1, f1, 0.2) == blend_np(c, disp, v2, n2, f2, 0.2)
                     and np.array_equal(v1, v2) for _ in range(3))
    vg, ok = rng.normal(size=(nx, nz, 2)), rng.random((nx, nz)) < 0.6
    a, b = vg.copy(), vg.copy()
    L._fill_gaps(a, ok)
    fill_np(b, ok)
    ids, data, keep = np.arange(n, dtype=np.int64), rng.random((n, 2)), rng.random(n) < 0.9
    x, y = pos[:, 0].copy(), pos[:, 1].copy()
    rows = [
        ("_blend vs np.bincount(weights=)", _best_us(lambda: L._blend(c, disp, v1, n1, f1, 0.2)),
         _best_us(lambda: blend_np(c, disp, v2, n2, f2, 0.2)), same_blend),
        ("_fill_gaps vs np.interp per row", _best_us(lambda: L._fill_gaps(vg.copy(), ok)),
         _best_us(lambda: fill_np(vg.copy(), ok)), np.array_equal(a, b)),
        ("_shift vs pos + v[c] * dt", _best_us(lambda: L._shift(pos, vf, c, 1.0)),
         _best_us(lambda: pos + vf[c] * 1.0), np.array_equal(L._shift(pos, vf, c, 1.0), pos + vf[c])),
        ("_rows vs np.column_stack", _best_us(lambda: L._rows(3.0, ids, pos, data, keep)),
         _best_us(lambda: rows_np(3.0, ids, pos, data, keep)),
         np.array_equal(L._rows(3.0, ids, pos, data, keep), rows_np(3.0, ids, pos, data, keep))),
        ("_cell_index vs NumPy", _best_us(lambda: g.index(x, y)), _best_us(lambda: index_np(x, y)),
         np.array_equal(g.index(x, y), index_np(x, y))),
    ]
    print(f"{n} features, {nx}x{nz} cells; microseconds per call (best of 7):")
    print(f"{'helper vs what it replaces':36s} {'compiled':>9s} {'NumPy':>9s} {'gain':>6s} {'equal':>6s}")
    for name, t_fast, t_np, same in rows:
        print(f"{name:36s} {t_fast:9.1f} {t_np:9.1f} {t_np / t_fast:5.1f}x {str(bool(same)):>6s}")
    rep = Report("bench_link.py", "Linker kernels against the NumPy they replace",
                 f"{n} features, {nx}x{nz} predictor cells; CPU microseconds per call, best of 7.")
    rep.table(["helper vs what it replaces", "compiled µs", "NumPy µs", "gain", "equal"],
              [[name, f"{t_fast:.1f}", f"{t_np:.1f}", f"{t_np / t_fast:.1f}x", bool(same)]
               for name, t_fast, t_np, same in rows])
    rep.write(markdown)
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200, help="frames linked (the synthetic video's length)")
    ap.add_argument("--tp-frames", type=int, default=40, help="frames linked with trackpy's Linker")
    ap.add_argument("--workdir", default=None, help="folder of the synthetic video (bench_ptv layout: DIR/short)")
    ap.add_argument("--kernels", action="store_true", help="time the compiled helpers against their NumPy one-liners")
    add_option(ap)
    args = ap.parse_args(argv)
    if args.kernels:
        return kernels(args.markdown)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_link_"))
    truth, s0, feeds = load_features(work, args.frames)
    d = float(truth["diameter_px"])
    n = len(feeds)
    print(f"{n} frames, {np.mean([len(f[1]) for f in feeds]):.0f} features/frame, d = {d:g} px, "
          f"surface speed {truth['us_inlet_px_per_frame'] / d:.2f} d/frame")
    dfs = _frames(feeds)
    t_arr, a_arr = cpu(run_array, feeds, s0, d)
    t_df, a_df = cpu(run_frame, StreamLinker, feeds, dfs, s0, d)
    m = min(args.tp_frames, n)
    t_tp, a_tp = cpu(run_frame, StreamLinker, feeds[:m], dfs[:m], s0, d, LinkParams(d, engine="trackpy"), repeat=1)
    t_arr_m, a_arr_m = cpu(run_array, feeds[:m], s0, d)
    rows = [("feed_array", t_arr / n, a_arr), ("feed (DataFrame)", t_df / n, a_df)]
    print(f"\n{'linker':<28}{'CPU ms/frame':>14}{'links':>10}{'correct vs truth':>18}{'wrong':>8}")
    rows.append((f"trackpy Linker ({m} frames)", t_tp / m, a_tp))
    md = []
    for name, ms, a in rows:
        sc, nl = truth_score(a)
        print(f"{name:<28}{ms * 1e3:>14.3f}{nl:>10d}{sc:>18.5f}{round((1 - sc) * nl):>8d}")
        md.append([name, f"{ms * 1e3:.3f}", nl, f"{sc:.5f}", round((1 - sc) * nl)])
    print(f"\nspeed-up of feed_array: {t_df / t_arr:.2f}x feed, "
          f"{(t_tp / m) / (t_arr_m / m):.1f}x trackpy's Linker (on {m} frames: {t_arr_m / m * 1e3:.3f} ms/frame)")
    print(f"same track partition, feed_array and feed: {same_partition(a_arr, a_df)}")
    la, lt = links(a_arr_m), links(a_tp)
    print(f"links shared with trackpy ({m} frames): {len(la & lt) / max(1, len(la)):.5f} of feed_array's, "
          f"{len(la & lt) / max(1, len(lt)):.5f} of trackpy's")
    rep = Report("bench_link.py", "Linking cost per frame: array path, DataFrame path, trackpy's Linker",
                 f"{n} frames, {np.mean([len(f[1]) for f in feeds]):.0f} features/frame, d = {d:g} px; "
                 "CPU time of this process.")
    rep.table(["linker", "CPU ms/frame", "links", "correct vs truth", "wrong"], md)
    rep.text(f"Speed-up of feed_array: {t_df / t_arr:.2f}x feed, {(t_tp / m) / (t_arr_m / m):.1f}x trackpy's "
             f"Linker; links shared with trackpy ({m} frames): {len(la & lt) / max(1, len(la)):.5f} of "
             f"feed_array's, {len(la & lt) / max(1, len(lt)):.5f} of trackpy's.")
    rep.write(args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
