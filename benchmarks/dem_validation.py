"""The quasi-2D DEM heap against the paper's Figure 10 numbers (§2a, §3, Table 2).

    .venv/bin/python benchmarks/dem_validation.py --runs DIR --run      # the DEM runs (resumable)
    .venv/bin/python benchmarks/dem_validation.py --runs DIR [--markdown PATH] [--json PATH]

``--run`` makes every missing case of :data:`CASES` with ``heap-synth dem --geometry quasi2d``
(one after another; a killed run is resumed from its restart files with ``--resume``).
Without it, each finished run folder (``truth.json`` + ``trajectories.parquet``) is reduced:

* the front layer's truth (what a camera sees, ``truth.json``'s ``dem``) and the truth of
  every bead across the gap (what the paper's DEM averages; :func:`heap_truth` on the whole
  table): δ̄ over 0 < x < L, L, u_s(0), q, α, the long-time D (10-20 memory times), S_D
  from the drift (6 memory times, light and heavy separately), Pe = 2qδ/(DL), Λ = S_D L/δ²;
* C = S_D/(d ln R_D) of eq. 3.4, per run and fitted through the origin over all runs;
* steadiness: the spread of α, u_s(0), q and S_D over 1 s sub-windows of the front layer;
* the model (``heapseg.model.solve``) fed each run's own gap-averaged Pe and Λ against the
  run's gap-averaged deposit, with binomial counting errors: χ²/dof and beads per bin;
* the cost: the DEM's wall time and atom-steps/s (``truth.json`` ``runtime``).

Every definition is ``synthetic.dem_truth``'s (plain numpy, no heapseg estimator).  A
measurement, not a test; its tables are in docs/dem.md.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _markdown import Report, add_option

#: the paper's Figure 10 (top row) DEM numbers, glass-steel, q = 0.0035 m^2/s, d = 3 mm
PAPER = {"delta": 0.024, "L": 0.40, "D": 2.24e-6, "S_D": 0.29e-3, "pe": 189.0, "lam": 0.21, "C": 0.081}

#: name, R_D, seed, d (m); W = 0.5 m, T = 16 mm, q = 0.0035 m^2/s, 2.5 s spin-up, 4 s filmed.
#: 4 mm to save time (a run ~25 min on one core); 3 mm is the paper's Figure 10 size
#: (2.4x the beads, ~1.5 h on one core shared with other work)
CASES = [("gs_s0", 3.04, 0, 0.004), ("cs_s0", 1.88, 0, 0.004), ("gs_s1", 3.04, 1, 0.004),
         ("cs_s1", 1.88, 1, 0.004), ("gs3_s0", 3.04, 0, 0.003), ("cs3_s0", 1.88, 0, 0.003),
         ("gs3_s1", 3.04, 1, 0.003)]
#: seconds filmed, where not 4 (gs3_s1: 6 s, for an S_D interval within +-20 % in heapseg run;
#: run on two ranks, --np 2)
SECONDS = {"gs3_s1": 6}
RUN_ARGS = ["--geometry", "quasi2d", "--light-look", "auto", "--feed-rate", "0.0035",
            "--spinup", "2.5", "--fps", "200"]


def run_cases(root: Path, exe: str) -> None:
    """Run every case of :data:`CASES` that has no ``truth.json`` yet (resuming a killed one)."""
    root.mkdir(parents=True, exist_ok=True)
    for name, rd, seed, d in CASES:
        out = root / name
        if (out / "truth.json").is_file():
            continue
        cmd = [exe, "dem", *RUN_ARGS, "--seconds", str(SECONDS.get(name, 4)), "--diameter", str(d),
               "--density-ratio", str(rd), "--seed", str(seed), "--out", str(out)]
        if (out / ".dem-staging").is_dir():
            cmd.append("--resume")
        print("+", " ".join(cmd), file=sys.stderr)
        subprocess.run(cmd, check=True)


def _truths(folder: Path):
    """``(front, all_beads, geo, table)``: the front layer's truth from ``truth.json`` and the
    truth of every bead, recomputed here."""
    from heapseg.synthetic.dem import read_trajectories
    from heapseg.synthetic.dem_truth import HeapGeometry, heap_truth

    truth = json.loads((folder / "truth.json").read_text())
    df, meta = read_trajectories(folder / "trajectories.parquet")
    geo = HeapGeometry(meta["width"], meta["diameter"], meta["x0"], meta["frame_dt"])
    t = df.rename(columns={"x_m": "x", "y_m": "y", "d_m": "d"})
    return truth, heap_truth(t, geo), geo, t


def _numbers(T: dict, d: float, rd: float) -> dict:
    """The Figure 10 numbers of one truth (``heap_truth``'s dict)."""
    kin, diff, seg = T["kinematics"], T["diffusion"], T["segregation"]
    delta = kin.get("delta_bar_inside_L", kin["delta"])
    D, L, q = diff["D_long_time"], kin["L"], kin["q"]
    sd = seg.get("S_D_drift", seg["S_D"])
    return {"alpha_deg": kin["alpha_deg"], "us0": kin["us_inlet"], "q": q, "delta": delta, "L": L, "D": D,
            "S_D": sd, "S_D_light": seg.get("S_D_drift_light"), "S_D_heavy": seg.get("S_D_drift_heavy"),
            "pe": 2 * q * delta / (D * L), "lam": sd * L / delta ** 2, "C": sd / (d * math.log(rd)),
            "memory_time_frames": diff["memory_time"]["tau"]}


def _steadiness(t, geo, n_sub: int | None = None) -> dict:
    """Spread (max - min over mean) of α, u_s(0), q and S_D over ``n_sub`` sub-windows (default
    one per second filmed)."""
    from heapseg.synthetic.dem import front_layer
    from heapseg.synthetic.dem_truth import heap_truth

    f = front_layer(t, geo.d)
    if n_sub is None:
        n_sub = max(1, int(round((f["frame"].max() + 1 - f["frame"].min()) * geo.dt)))
    edges = np.linspace(f["frame"].min(), f["frame"].max() + 1, n_sub + 1).astype(int)
    rows = []
    for a, b in zip(edges[:-1], edges[1:]):
        T = heap_truth(f[(f["frame"] >= a) & (f["frame"] < b)], geo)
        rows.append([T["kinematics"]["alpha_deg"], T["kinematics"]["us_inlet"], T["kinematics"]["q"],
                     T["segregation"].get("S_D_drift", T["segregation"]["S_D"])])
    r = np.asarray(rows, float)
    spread = (np.nanmax(r, axis=0) - np.nanmin(r, axis=0)) / np.abs(np.nanmean(r, axis=0))
    return {"alpha_deg": r[:, 0].tolist(), "alpha_spread_deg": float(np.ptp(r[:, 0])),
            "us0_spread": float(spread[1]), "q_spread": float(spread[2]), "S_D_spread": float(spread[3])}


def _model_chi2(num: dict, dep: dict) -> dict:
    """The model at the run's own Pe and Λ against its deposit: χ²/dof with binomial errors."""
    from heapseg.model import solve

    x = np.asarray(dep["bin_centres"], float)
    c = np.asarray(dep["c_light"], float)
    n = np.asarray(dep["n"], float)
    ok = np.isfinite(c) & (n >= 10)
    sol = solve(num["pe"], num["lam"], 0.5)
    cm = np.interp(x, sol.x, sol.deposit)
    var = np.clip(cm * (1 - cm), 0.02, None) / np.maximum(n, 1)
    chi2 = float(np.sum((c[ok] - cm[ok]) ** 2 / var[ok]))
    return {"chi2_dof": chi2 / max(int(ok.sum()), 1), "bins": int(ok.sum()), "beads_per_bin": float(np.median(n[ok])),
            "rms": float(np.sqrt(np.mean((c[ok] - cm[ok]) ** 2)))}


def reduce_run(folder: Path, rd: float) -> dict:
    """Every number of one run (see the module docstring)."""
    truth, T_all, geo, t = _truths(folder)
    dem = truth["dem"]
    out = {"name": folder.name, "R_D": rd, "seed": dem["setup"].get("seed"), "d": geo.d,
           "front": _numbers(dem, geo.d, rd), "gap": _numbers(T_all, geo.d, rd),
           "runtime": dem["runtime"], "steadiness": _steadiness(t, geo)}
    out["model_gap"] = _model_chi2(out["gap"], T_all["deposit"])
    out["model_front"] = _model_chi2(out["front"], dem["deposit_layer"])
    return out


def _fmt(v, scale=1.0, nd=3):
    return "—" if v is None or not np.isfinite(v) else f"{v * scale:.{nd}g}"


def report(results: list, rep: Report) -> None:
    rows = []
    for r in results:
        for side in ("gap", "front"):
            n = r[side]
            m = r["model_" + side]
            rows.append([r["name"], r["R_D"], side, _fmt(n["alpha_deg"]), _fmt(n["delta"], 1e3), _fmt(n["L"]),
                         _fmt(n["us0"]), _fmt(n["q"], 1e3), _fmt(n["D"], 1e6), _fmt(n["S_D"], 1e3),
                         _fmt(n["pe"]), _fmt(n["lam"]), _fmt(n["C"]), _fmt(m["chi2_dof"]), _fmt(m["beads_per_bin"])])
    p = PAPER
    rows.append(["paper (Figure 10, 3 mm)", 3.04, "gap", "18–21", p["delta"] * 1e3, p["L"], "—", 3.5, p["D"] * 1e6,
                 p["S_D"] * 1e3, p["pe"], p["lam"], p["C"], "—", "—"])
    rep.table(["run", "R_D", "beads", "α (°)", "δ̄ (mm)", "L (m)", "u_s(0) (m/s)", "q (10⁻³ m²/s)",
               "D (mm²/s)", "S_D (mm)", "Pe", "Λ", "C", "model χ²/dof", "beads/bin"], rows,
              caption="Each run, every bead across the gap ('gap', as the paper's DEM averages) and the front "
                      "layer (y_gap < d, what the camera sees):")
    # C of eq. 3.4 through the origin over all runs: S_D = C d ln R_D
    x = np.array([r["d"] * math.log(r["R_D"]) for r in results])
    y = np.array([r["gap"]["S_D"] for r in results])
    C = float(np.sum(x * y) / np.sum(x * x)) if len(results) else float("nan")
    rep.text(f"C fitted through the origin over the runs (gap-averaged S_D = C d ln R_D): {C:.3g} "
             f"(paper 0.081, {C / 0.081 - 1:+.0%}).")
    srows = [[r["name"], " ".join(f"{a:.1f}" for a in r["steadiness"]["alpha_deg"]),
              f"{r['steadiness']['alpha_spread_deg']:.1f}", f"{r['steadiness']['us0_spread']:.0%}",
              f"{r['steadiness']['q_spread']:.0%}", f"{r['steadiness']['S_D_spread']:.0%}"] for r in results]
    rep.table(["run", "α per 1 s (°)", "α spread (°)", "u_s(0) spread", "q spread", "S_D spread"], srows,
              caption="Steadiness of the front layer over 1 s sub-windows (spread = (max − min)/mean):")
    crow = [[r["name"], f"{r['runtime']['dem_s']:.0f}", f"{r['runtime']['particle_steps']:.3g}",
             f"{r['runtime']['particle_steps_per_s']:.3g}", r["runtime"].get("ranks", 1)] for r in results]
    rep.table(["run", "DEM wall (s)", "atom-steps", "atom-steps/s", "MPI ranks"], crow,
              caption="Cost (the LAMMPS runs inside the command, this machine shared with other jobs):")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, required=True, help="folder of the run folders (gs_s0, cs_s0, ...)")
    ap.add_argument("--run", action="store_true", help="run the missing DEM cases first (minutes each)")
    ap.add_argument("--json", type=Path, default=None, help="also write the reduced numbers as JSON here")
    ap.add_argument("--exe", default="heap-synth", help="the heap-synth command (default: on PATH)")
    add_option(ap)
    args = ap.parse_args(argv)
    if args.run:
        run_cases(args.runs, args.exe)
    results = []
    for name, rd, _, _ in CASES:
        folder = args.runs / name
        if (folder / "truth.json").is_file():
            t0 = time.perf_counter()
            results.append(reduce_run(folder, rd))
            print(f"{name}: reduced in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    rep = Report("dem_validation.py", "The quasi-2D DEM heap against the paper's Figure 10",
                 note="W 0.5 m, T 16 mm, d 4 mm (gs3/cs3: 3 mm) ±10 %, q 0.0035 m²/s nominal, c0 0.5, 2.5 s spin-up, "
                      "4 s (gs3_s1: 6 s) filmed at 200 frames/s; truths by synthetic.dem_truth's definitions.")
    report(results, rep)
    print(rep.render())
    rep.write(args.markdown)
    if args.json:
        from heapseg.io import write_json
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
