"""The model against the quasi-2D DEM's deposit in the bed (the box a camera or ``heap-imaging`` reads).

``benchmarks/dem_validation.py`` compares the model with the light fraction of the beads that
left the flowing layer through z = -delta during the window (``synthetic.dem_truth``'s
``deposit_truth``, by where they left).  This script reads the deposit as the experiment does:
the beads in the box under the last frame's surface (``truth.json``'s ``deposit`` box, the one
``heap-synth`` writes for ``heap-imaging``), once for the front layer (y_gap < d, what the camera
sees) and once for every bead across the gap (the paper's DEM average), with binomial counting
errors.  Against each, ``model.solve`` at the run's own Pe and Lambda (``dem_validation.json``,
the same side) and the best fit of ``model.fit.fit_deposit`` (Lambda and Pe free, then Pe fixed
at the run's own)::

    python benchmarks/dem_box_deposit.py --runs runs/ --validation benchmarks/results/dem_validation.json \\
        --json benchmarks/results/dem_box_deposit.json --markdown benchmarks/results/dem_box_deposit.md
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _markdown import Report, add_option  # noqa: E402
from dem_validation import _model_chi2  # noqa: E402


def box_deposit(folder: Path) -> dict:
    """``{"front": (x, c, n), "gap": (x, c, n)}``: the box's per-bin light fraction (by count)."""
    from heapseg.geometry import Surface
    from heapseg.synthetic.dem import box_counts

    truth = json.loads((folder / "truth.json").read_text())
    dep, d = truth["deposit"], truth["dem"]["setup"]["diameter"]
    t = pq.read_table(folder / "trajectories.parquet", columns=["frame", "x", "y", "light", "y_gap", "d_m"],
                      filters=[("frame", "=", dep["frame"])]).to_pandas()
    (x0, y0), (x1, y1) = dep["surface"]
    s = Surface(x0, y0, x1, y1)
    x = np.asarray(dep["bin_centres"], float)
    out = {}
    for side, m in (("front", t["y_gap"].to_numpy() < d), ("gap", np.ones(len(t), bool))):
        g = t[m]
        bc = box_counts(g["x"], g["y"], g["light"], g["d_m"].to_numpy() ** 2, s, dep["box"], dep["below"],
                        dep["height"], len(x))
        out[side] = (x, bc["light_fraction"], bc["n"].astype(float))
    return out


def compare(x, c, n, pe: float, lam: float) -> dict:
    """The model at ``pe, lam`` against the deposit (``dem_validation``'s χ²), and the best fits."""
    from heapseg.model.fit import fit_deposit

    ok = np.isfinite(c) & (n >= 10)
    se = np.sqrt(np.clip(c * (1 - c), 0.02, None) / np.maximum(n, 1))
    free = fit_deposit(x[ok], c[ok], se[ok])
    fixed = fit_deposit(x[ok], c[ok], se[ok], pe=pe)
    own = _model_chi2({"pe": pe, "lam": lam}, {"bin_centres": x, "c_light": c, "n": n})
    return {**own, "fit": {k: free[k] for k in ("lambda", "pe", "lambda_ci", "pe_ci", "chi2_red")},
            "fit_pe_fixed": {k: fixed[k] for k in ("lambda", "lambda_ci", "chi2_red")}}


def _ci(v):
    return f"[{v[0]:.3g}, {v[1]:.3g}]"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, required=True, help="folder of the run folders (gs_s0, cs_s0, ...)")
    ap.add_argument("--validation", type=Path, required=True, help="dem_validation.py's --json output")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON here")
    add_option(ap)
    args = ap.parse_args(argv)
    results, rows = [], []
    for r in json.loads(args.validation.read_text()):
        folder = args.runs / r["name"]
        if not (folder / "trajectories.parquet").is_file():
            continue
        dep = box_deposit(folder)
        res = {"name": r["name"]}
        for side in ("gap", "front"):
            num = r[side]
            m = compare(*dep[side], num["pe"], num["lam"])
            res[side] = m
            lay = r["model_" + side]
            rows.append([r["name"], side, f"{num['pe']:.3g}", f"{num['lam']:.3g}", f"{m['beads_per_bin']:.0f}",
                         f"{m['chi2_dof']:.3g}", f"{m['rms']:.3f}",
                         f"{m['fit']['pe']:.3g} {_ci(m['fit']['pe_ci'])}",
                         f"{m['fit']['lambda']:.3g} {_ci(m['fit']['lambda_ci'])}", f"{m['fit']['chi2_red']:.3g}",
                         f"{m['fit_pe_fixed']['lambda']:.3g}", f"{m['fit_pe_fixed']['chi2_red']:.3g}",
                         f"{lay['chi2_dof']:.3g} ({lay['beads_per_bin']:.0f})"])
        results.append(res)
        print(f"{r['name']}: done", file=sys.stderr)
    rep = Report("dem_box_deposit.py", "The model against the DEM deposit in the bed",
                 note="The box under the last frame's surface (truth.json's deposit), the front layer and every "
                      "bead across the gap; binomial counting errors; the model at each run's own Pe and Λ "
                      "(dem_validation.json), and fitted.")
    rep.table(["run", "beads", "own Pe", "own Λ", "beads/bin", "χ²/dof at own Pe, Λ", "RMS", "fitted Pe [95 %]",
               "fitted Λ [95 %]", "χ²/dof fitted", "Λ at own Pe", "χ²/dof", "layer-leaving χ²/dof (beads/bin)"],
              rows, caption="Each run's box deposit against the model:")
    rep.write(args.markdown)
    if args.json:
        from heapseg.io import write_json
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
