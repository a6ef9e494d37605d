"""Is the quasi-2D DEM heap steady?  Its Figure 10 numbers in consecutive windows of one run.

    .venv/bin/python benchmarks/dem_steadiness.py RUN_FOLDER [--window S] [--json PATH] [--markdown PATH]

RUN_FOLDER is a ``heap-synth dem --geometry quasi2d`` output (``trajectories.parquet``).  Each
window (default 1 s) is reduced by ``synthetic.dem_truth.heap_truth`` on every bead across the
gap (as the paper's DEM averages): the repose angle α, u_s(0), q, δ̄ (mean over 0 < x < L),
D (``D_long_time``, 10-20 memory times) and S_D (``S_D_drift``, 6 memory times).  A trend of α
or D over the windows says the run is still spinning up; a flat series says the filmed
window's numbers are the heap's own.  A measurement, not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from _markdown import Report, add_option


def windows(folder: Path, window_s: float) -> list:
    """The numbers of each ``window_s`` window of the run in ``folder`` (SI units)."""
    from heapseg.synthetic.dem import read_trajectories
    from heapseg.synthetic.dem_truth import HeapGeometry, heap_truth

    df, meta = read_trajectories(folder / "trajectories.parquet")
    geo = HeapGeometry(meta["width"], meta["diameter"], meta["x0"], meta["frame_dt"])
    t = df.rename(columns={"x_m": "x", "y_m": "y", "d_m": "d"})
    f0, f1 = int(t["frame"].min()), int(t["frame"].max())
    n = max(2, int(round(window_s / geo.dt)))
    rows = []
    for a in range(f0, f1 - n + 2, n):
        t0 = time.perf_counter()
        T = heap_truth(t[(t["frame"] >= a) & (t["frame"] < a + n)], geo)
        kin, diff, seg = T["kinematics"], T["diffusion"], T["segregation"]
        rows.append({"t0_s": (a - f0) * geo.dt, "alpha_deg": kin["alpha_deg"], "us0": kin["us_inlet"],
                     "q": kin["q"], "delta": kin.get("delta_bar_inside_L", kin["delta"]),
                     "D": diff["D_long_time"], "S_D": seg.get("S_D_drift", seg["S_D"])})
        print(f"window at {rows[-1]['t0_s']:.2f} s reduced in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a heap-synth dem --geometry quasi2d output folder")
    ap.add_argument("--window", type=float, default=1.0, help="window length, s (default 1)")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON here")
    add_option(ap)
    args = ap.parse_args(argv)
    import json

    setup = json.loads((args.run / "truth.json").read_text())["dem"]["setup"]
    rows = windows(args.run, args.window)
    rep = Report("dem_steadiness.py", f"Steadiness of the DEM heap {args.run.name}",
                 note=(f"d {setup['diameter'] * 1e3:g} mm, R_D {setup['density_ratio']:g}, "
                       f"plate friction {setup.get('plate_friction') or setup['friction']:g}, "
                       f"{setup['spinup']:g} s spin-up then {setup['seconds']:g} s filmed at "
                       f"{setup['fps']:g} frames/s; every bead across the gap, synthetic.dem_truth's "
                       f"definitions, {args.window:g} s windows (t from the start of filming)."))
    rep.table(["t (s)", "α (°)", "u_s(0) (m/s)", "q (10⁻³ m²/s)", "δ̄ (mm)", "D (mm²/s)", "S_D (mm)"],
              [[f"{r['t0_s']:.1f}", f"{r['alpha_deg']:.2f}", f"{r['us0']:.3f}", f"{r['q'] * 1e3:.2f}",
                f"{r['delta'] * 1e3:.1f}", f"{r['D'] * 1e6:.2f}", f"{r['S_D'] * 1e3:.3f}"] for r in rows])
    print(rep.render())
    rep.write(args.markdown)
    if args.json:
        from heapseg.io import write_json
        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
