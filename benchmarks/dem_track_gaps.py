"""Where a tracked DEM run's D goes wrong: the same estimator on selections of the exact paths.

A quasi-2D DEM folder (``heap-synth dem --geometry quasi2d``: ``trajectories.parquet``) and a
``heapseg run`` (or ``heap-ptv track``) on its video: every tracked detection is matched to the
nearest drawn (front-layer) bead of its frame, and heapseg's kinematics are recomputed on

* every front-layer bead, whole paths (the rising frame of the tracked run);
* the tracked rows as tracked, and with the matched beads' exact positions;
* the detected rows of each bead, joined across the frames it was missed in (with at most
  ``0, 2, 5`` missed frames, or any), and cut at random at the same mean length.

The truth is ``truth.json``'s front-layer ``D_long_time`` (``synthetic.dem_truth``).  Run::

    python benchmarks/dem_track_gaps.py runs/gs3_s1 runs/gs3_s1_run/ptv

It writes ``benchmarks/results/dem_track_gaps.md`` (docs/ptv.md, "Gaps in the tracks").
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
from scipy.spatial import cKDTree

from heapseg.geometry import Surface
from heapseg.kinematics import compute_kinematics
from heapseg.ptv import load_tracks
from heapseg.synthetic.dem import front_layer

OUT = Path(__file__).resolve().parent / "results" / "dem_track_gaps.md"
MATCH_PX = 2.5          # a detection within this of a drawn bead's centre is that bead


def _front(src: Path, d: float) -> pd.DataFrame:
    """The drawn beads (the front layer), image positions in px."""
    t = pq.read_table(src / "trajectories.parquet", columns=["frame", "id", "x", "y", "y_gap", "light"]).to_pandas()
    return front_layer(t, d)


def _match(tracks: pd.DataFrame, front: pd.DataFrame) -> pd.DataFrame:
    """Each detection's nearest drawn bead of its frame (``tid``) and the distance (px)."""
    tid = np.full(len(tracks), -1)
    dist = np.full(len(tracks), np.inf)
    by_frame = {f: g for f, g in front.groupby("frame")}
    for f, g in tracks.groupby("frame"):
        h = by_frame.get(f)
        if h is None:
            continue
        dd, ii = cKDTree(h[["x", "y"]].to_numpy()).query(g[["x", "y"]].to_numpy())
        tid[g.index], dist[g.index] = h["id"].to_numpy()[ii], dd     # (a RangeIndex: positions)
    return tracks.assign(tid=tid, dist=dist)


def _frame_map(tracks: pd.DataFrame, meta: dict):
    """The tracked run's rising frame as a function of image position and frame (it is linear
    in both: the surface line and a uniform rise)."""
    s = Surface.from_points(meta["surface"])
    a, b = s.to_surface(tracks["x"].to_numpy(), tracks["y"].to_numpy())
    f = tracks["frame"].to_numpy()
    L = meta["px_size"]
    px_ = np.polyfit(f, a * L - tracks["xs"].to_numpy(), 1)
    pz_ = np.polyfit(f, b * L - tracks["zs"].to_numpy(), 1)

    def to_frame(x, y, frame):
        A, B = s.to_surface(x, y)
        return A * L - np.polyval(px_, frame), B * L - np.polyval(pz_, frame)
    return to_frame


def _d(df: pd.DataFrame, meta: dict) -> float:
    df = df.sort_values("frame", kind="stable")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(compute_kinematics(df, meta=meta).summary["D"])


def _cut(df: pd.DataFrame, gap_max: int | None, rng=None, p: float = 0.0) -> pd.DataFrame:
    """Paths renumbered: a new one after a gap of more than ``gap_max`` missed frames (None:
    never) and, with ``p``, at random after a row with probability ``p``."""
    df = df.sort_values(["particle", "frame"])
    pid, fr = df["particle"].to_numpy(), df["frame"].to_numpy()
    new = np.r_[True, pid[1:] != pid[:-1]]
    if gap_max is not None:
        new[1:] |= np.diff(fr) > gap_max + 1
    if p:
        new[1:] |= rng.random(len(df) - 1) < p
    return df.assign(particle=np.cumsum(new))


def gap_table(src: Path, ptv_dir: Path) -> list[tuple[str, float]]:
    """``(selection, D in m^2/s)`` rows."""
    tracks, meta = load_tracks(ptv_dir)
    d = float(meta["diameter"])
    front = _front(src, d)
    m = _match(tracks.reset_index(drop=True), front)
    to_frame = _frame_map(m, meta)
    xs, zs = to_frame(front["x"].to_numpy(), front["y"].to_numpy(), front["frame"].to_numpy())
    lo, hi = float(m["xs"].min()), float(m["xs"].max())
    exact = pd.DataFrame({"frame": front["frame"].to_numpy(), "particle": front["id"].to_numpy(), "xs": xs,
                          "zs": zs, "species": np.where(front["light"].to_numpy(bool), "light", "heavy")})
    exact = exact[(exact["xs"] > lo) & (exact["xs"] < hi) & (exact["zs"] > float(m["zs"].min()))]
    good = m[m["dist"] <= MATCH_PX].drop_duplicates(["frame", "tid"], keep=False)
    rows = [("every front-layer bead, whole paths", _d(exact, meta)),
            ("the tracked rows, tracked positions", _d(m[["frame", "particle", "xs", "zs", "species"]], meta))]
    # the matched beads' exact positions on the tracked segments (cut where a row was dropped)
    seg = good[["frame", "tid", "particle"]].rename(columns={"tid": "bead"})
    on_seg = exact.rename(columns={"particle": "bead"}).merge(seg, on=["frame", "bead"], how="inner")
    rows.append(("the tracked segments, the matched beads' exact positions",
                 _d(_cut(on_seg.drop(columns="bead"), 0), meta)))
    det = exact.merge(good[["frame", "tid"]].rename(columns={"tid": "particle"}), on=["frame", "particle"])
    for gmax, label in ((0, "cut at every missed frame"), (2, "joined across at most 2 missed frames"),
                        (5, "joined across at most 5"), (None, "joined across any")):
        rows.append((f"the detected rows of each bead, {label}", _d(_cut(det, gmax), meta)))
    whole = _cut(exact, 0)
    n_paths = int(_cut(det, 0)["particle"].nunique())
    p = max(0.0, n_paths / len(det) - whole["particle"].nunique() / len(whole))
    rows.append((f"every row, cut at random at the same mean length ({len(det) / n_paths:.0f} frames)",
                 _d(_cut(exact, 0, np.random.default_rng(0), p), meta)))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path, help="the heap-synth dem folder (trajectories.parquet, truth.json)")
    ap.add_argument("ptv", type=Path, help="the tracked run's ptv folder (tracks.parquet)")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    for f in (a.src / "trajectories.parquet", a.src / "truth.json", a.ptv / "tracks.parquet"):
        if not f.is_file():
            print(f"dem_track_gaps: not found: {f}", file=sys.stderr)
            return 2
    truth = json.loads((a.src / "truth.json").read_text())["video"]["si"]["D_long_time"]
    rows = gap_table(a.src, a.ptv)
    lines = [f"D of `{a.ptv}` and of selections of `{a.src}`'s exact front-layer paths "
             f"(truth `D_long_time` {truth * 1e6:.2f} mm²/s)", "",
             "| paths fed to the estimator | D (mm²/s) | against the truth |", "| --- | --- | --- |"]
    lines += [f"| {name} | {D * 1e6:.2f} | {D / truth - 1:+.0%} |" for name, D in rows]
    text = "\n".join(lines) + "\n"
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(text)
    tmp.replace(a.out)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
