"""The shipped quasi-2D DEM dataset: the front layer of a 3 mm glass-steel run over a steady window.

``tests/data/dem/q2d_front.npz`` holds what a camera could track through the front plate
(beads with centres within d of it, ``synthetic.dem.front_layer``) over a steady window of a
full-width run (``benchmarks/dem_validation.py``, case ``gs3_s1``), cut to the flowing layer and
a few diameters of the bed below it, with the truth of that window computed from *all* the
window's front-layer beads by ``synthetic.dem_truth`` (not heapseg's estimators)::

    frame (int16, from 0), id (int32), x_um, y_um (int32, lab frame, y up, µm),
    d_um (int16, µm), light (bool), meta (JSON: geometry, camera frame rate, truth, source)

Run (after the validation runs; the shipped file): ``python benchmarks/dem_reduced.py runs/gs3_s1 --start 0 --seconds 6``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from heapseg.synthetic.dem import front_layer, read_trajectories
from heapseg.synthetic.dem_truth import HeapGeometry, heap_truth, surface_coords

OUT = Path(__file__).resolve().parent.parent / "tests" / "data" / "dem" / "q2d_front.npz"
#: below the layer's depth, this many diameters of the bed are kept (the z = 0 of the top layer and
#: the deposit's surface need them; deeper beads are static)
BED_D = 4.0
TRUTH_KEYS = ("us_inlet", "us_slope", "delta", "delta_bar_inside_L", "k", "L", "rise_velocity", "vertical_rise",
              "q", "alpha_deg")


def reduce_run(folder: Path, start_s: float, seconds: float) -> tuple[dict, dict]:
    """The window's front-layer rows (arrays) and the meta with its truth."""
    df, meta = read_trajectories(folder / "trajectories.parquet")
    geo = HeapGeometry(meta["width"], meta["diameter"], meta["x0"], meta["frame_dt"])
    f0 = int(round(start_s / geo.dt))
    f1 = f0 + int(round(seconds / geo.dt))
    df = front_layer(df[(df["frame"] >= f0) & (df["frame"] <= f1)], geo.d)
    df = df.assign(frame=df["frame"] - f0).rename(columns={"x_m": "x", "y_m": "y", "d_m": "d"})
    T = heap_truth(df, geo)
    kin, diff, seg, surf = T["kinematics"], T["diffusion"], T["segregation"], T["surface"]
    xs, zs = surface_coords(df["x"].to_numpy(), df["y"].to_numpy(), df["frame"].to_numpy(), surf, geo)
    keep = (zs > -kin["delta"] - BED_D * geo.d) & (xs > -2.0 * geo.d)
    cut = df[keep]
    truth = {k: kin[k] for k in TRUTH_KEYS}
    truth.update({
        "D_long_time": diff["D_long_time"], "D_long_time_window_s": diff["D_long_time_window_s"],
        "memory_time_s": diff["memory_time"]["tau"] * geo.dt,
        "S_D_drift": seg["S_D_drift"], "S_D_drift_light": seg["S_D_drift_light"],
        "S_D_drift_heavy": seg["S_D_drift_heavy"], "S_D_drift_lag_s": seg["S_D_drift_lag_s"],
        "surface_h0": surf["h0"], "surface_alpha": surf["alpha"],
    })
    defs = {"D_long_time": diff["definition_long_time"], "S_D_drift": seg["S_D_drift_definition"],
            "us_inlet, delta": "u_s(x): ln u of the upper layer fitted in z, at z = 0; delta: u = 0.1 u_s",
            "delta_bar_inside_L": kin["delta_bar_inside_L_definition"], "surface": surf["definition"]}
    out_meta = {"width": geo.width, "diameter": geo.d, "x0": geo.x0, "frame_dt": geo.dt,
                "setup": meta.get("setup", {}), "params": meta.get("params", {}),
                "source": {"run": folder.name, "start_s": start_s, "seconds": seconds, "frames": [f0, f1]},
                "rows": {"kept": int(len(cut)), "front_layer": int(len(df)),
                         "cut": f"z > -delta - {BED_D:g} d and x > -2 d in the truth's surface frame"},
                "truth": truth, "definitions": defs, "units": "m, s"}
    arrays = {"frame": cut["frame"].to_numpy(np.int16), "id": cut["id"].to_numpy(np.int32),
              "x_um": np.rint(cut["x"].to_numpy() * 1e6).astype(np.int32),
              "y_um": np.rint(cut["y"].to_numpy() * 1e6).astype(np.int32),
              "d_um": np.rint(cut["d"].to_numpy() * 1e6).astype(np.int16),
              "light": cut["light"].to_numpy(bool)}
    return arrays, out_meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a heap-synth dem --geometry quasi2d folder (trajectories.parquet)")
    ap.add_argument("--start", type=float, default=1.0, help="start of the window, s into the filmed run")
    ap.add_argument("--seconds", type=float, default=3.0, help="length of the window, s")
    ap.add_argument("--out", type=Path, default=OUT, help=f"the .npz to write (default {OUT})")
    a = ap.parse_args(argv)
    if not (a.run / "trajectories.parquet").is_file():
        print(f"dem_reduced: no trajectories.parquet in {a.run}", file=sys.stderr)
        return 2
    arrays, meta = reduce_run(a.run, a.start, a.seconds)
    tmp = a.out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, meta=json.dumps(meta), **arrays)
    tmp.replace(a.out)
    t = meta["truth"]
    print(f"{a.out}: {meta['rows']['kept']} rows ({a.out.stat().st_size / 1e6:.1f} MB); truth: "
          f"u_s {t['us_inlet']:.3f} m/s, delta-bar {t['delta_bar_inside_L'] * 1e3:.1f} mm, "
          f"D {t['D_long_time'] * 1e6:.2f} mm^2/s, S_D {t['S_D_drift'] * 1e3:.3f} mm, "
          f"alpha {t['alpha_deg']:.1f} deg, memory time {t['memory_time_s'] * 1e3:.1f} ms"
          + ("" if math.isfinite(t["D_long_time"]) else " (no D)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
