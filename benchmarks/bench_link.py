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
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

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
    m = min(args.tp_frames, n)
    t_tp, a_tp = cpu(run_frame, StreamLinker, feeds[:m], dfs[:m], s0, d, LinkParams(d, engine="trackpy"), repeat=1)
    t_arr_m, a_arr_m = cpu(run_array, feeds[:m], s0, d)
    rows = [("feed_array", t_arr / n, a_arr), ("feed (DataFrame)", t_df / n, a_df)]
    print(f"\n{'linker':<28}{'CPU ms/frame':>14}{'links':>10}{'correct vs truth':>18}{'wrong':>8}")
    rows.append((f"trackpy Linker ({m} frames)", t_tp / m, a_tp))
    for name, ms, a in rows:
        sc, nl = truth_score(a)
        print(f"{name:<28}{ms * 1e3:>14.3f}{nl:>10d}{sc:>18.5f}{round((1 - sc) * nl):>8d}")
    print(f"\nspeed-up of feed_array: {t_df / t_arr:.2f}x feed, "
          f"{(t_tp / m) / (t_arr_m / m):.1f}x trackpy's Linker (on {m} frames: {t_arr_m / m * 1e3:.3f} ms/frame)")
    print(f"same track partition, feed_array and feed: {same_partition(a_arr, a_df)}")
    la, lt = links(a_arr_m), links(a_tp)
    print(f"links shared with trackpy ({m} frames): {len(la & lt) / max(1, len(la)):.5f} of feed_array's, "
          f"{len(la & lt) / max(1, len(lt)):.5f} of trackpy's")
    return 0


if __name__ == "__main__":
    sys.exit(main())
