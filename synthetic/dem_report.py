"""heapseg's measurements against a DEM experiment folder: error table and a Figure 11-style plot.

``python -m heapseg.synthetic.dem_report EXP RESULTS OUT.png [OUT.json]`` where EXP is a
``heap-synth dem`` folder and RESULTS the output of ``heapseg run EXP/experiment.toml``.

The plot: the deposit c_l(x/L) of the DEM (light fraction of the beads in the box,
counted), heapseg's measurement of it (``heap-imaging profile`` on the rendered still),
the theory (eq. 4.2, ``model.solve``) fed the DEM's own kinematics (Pe and Lambda of
the truth) and the theory fed heapseg's measured kinematics (``heap-model compare``);
beside it the segregation velocities against gamma_dot (1 - c_i) (Figure 7a) and D
against gamma_dot d^2 (Figure 9) of the DEM with heapseg's S_D and D.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from heapseg.model import solve

from heapseg.errors import InputError, require_file
from heapseg.io import agg_figure, save_figure, write_json

__all__ = ["compare_dem", "dem_figure", "comparison_figure"]

_KEYS = (("us_inlet", "u_s(0)", "m/s"), ("delta", "delta", "m"), ("k", "k", ""), ("L", "L", "m"),
         ("q", "q", "m^2/s"), ("rise_velocity", "v_r'", "m/s"), ("D", "D", "m^2/s"),
         ("S_D_light", "S_D,l", "m"), ("S_D_heavy", "S_D,h", "m"), ("S_D", "S_D", "m"))


def compare_dem(exp, results) -> dict:
    """Errors of heapseg's measurements (RESULTS) against the DEM truth (EXP), and the model deposits."""
    exp, results = Path(exp), Path(results)
    truth = json.loads(require_file(exp / "truth.json").read_text())
    kin = json.loads(require_file(results / "ptv" / "kinematics.json").read_text())
    dep = pd.read_csv(require_file(results / "deposit" / "deposit.csv"))
    si = truth["video"]["si"]
    rows = []
    for key, name, unit in _KEYS:
        t, m = si.get(key), kin.get(key)
        rows.append({"quantity": name, "unit": unit, "dem": t, "heapseg": m,
                     "error": (m / t - 1) if (t not in (None, 0) and m is not None) else None})
    c_true = np.array(truth["deposit"]["light_fraction"], float)
    rms_dep = float(np.sqrt(np.nanmean((dep["c_light"].to_numpy() - c_true) ** 2)))
    dem = truth["dem"]
    sol = solve(dem["pe"], dem["lam"], c0=truth["dem"]["setup"]["c0"], kinematics=None)
    x_bins = np.array(truth["deposit"]["bin_centres"])
    c_model = np.interp(x_bins, sol.x, sol.deposit)
    rms_model_box = float(np.sqrt(np.nanmean((c_model - c_true) ** 2)))
    layer = dem["deposit_layer"]
    c_layer = np.array(layer["c_light"], float)
    c_model_layer = np.interp(np.array(layer["bin_centres"]), sol.x, sol.deposit)
    rms_model_layer = float(np.sqrt(np.nanmean((c_model_layer - c_layer) ** 2)))
    out = {"rows": rows, "deposit_rms_imaging_vs_dem": rms_dep, "model_with_dem_kinematics": {
        "pe": dem["pe"], "lam": dem["lam"], "rms_vs_dem_box": rms_model_box, "rms_vs_dem_layer_exit": rms_model_layer},
        "S_D_ci": kin.get("S_D_ci"), "x_model": sol.x.tolist(), "c_model": sol.deposit.tolist()}
    cmp_csv = results / "compare" / "comparison.csv"
    if cmp_csv.is_file():
        c = pd.read_csv(cmp_csv)
        cj = json.loads((results / "compare" / "comparison.json").read_text())
        out["model_with_heapseg_kinematics"] = {"pe": cj.get("pe"), "lam": cj.get("lambda"),
                                                "rms_vs_heapseg_deposit": cj.get("rms"),
                                                "rms_vs_dem_box": float(np.sqrt(np.nanmean(
                                                    (np.interp(x_bins, c["x_norm"], c["c_theory"]) - c_true) ** 2)))}
    return out


def _deposit_panel(a, res, truth, dep, results):
    """Deposit c_l(x/L): theory with DEM and heapseg kinematics, DEM beads, heapseg imaging."""
    dem = truth["dem"]
    a.plot(res["x_model"], res["c_model"], "k-", lw=2,
           label=f"theory, DEM kinematics (Pe = {dem['pe']:.0f}, $\\Lambda$ = {dem['lam']:.3f})")
    cmp_csv = results / "compare" / "comparison.csv"
    if cmp_csv.is_file():
        c = pd.read_csv(cmp_csv)
        mk = res["model_with_heapseg_kinematics"]
        a.plot(c["x_norm"], c["c_theory"], "k--", lw=1.2,
               label=f"theory, heapseg kinematics (Pe = {mk['pe']:.0f}, $\\Lambda$ = {mk['lam']:.3f})")
    xb = np.array(truth["deposit"]["bin_centres"])
    a.plot(xb, truth["deposit"]["light_fraction"], "o", color="tab:red", ms=7, label="DEM (beads in the box)")
    lay = dem["deposit_layer"]
    a.plot(lay["bin_centres"], lay["c_light"], "x", color="tab:orange", ms=6, label="DEM (leaving the layer)")
    a.errorbar(dep["x_norm"], dep["c_light"], yerr=dep.get("stderr"), fmt="s-", color="tab:blue", ms=4,
               lw=1, capsize=2, label=f"heapseg imaging (RMS {res['deposit_rms_imaging_vs_dem']:.3f})")
    a.set(xlabel="x / L", ylabel="$c_l$ at the bottom of the layer", ylim=(-0.02, 1.05),
          title="deposit (Figure 11 style)")
    a.legend(fontsize=7, loc="upper left")


def _segregation_panel(a, exp, dem, kin):
    """Segregation velocity against gamma_dot (1 - c_i) (Figure 7a): DEM bins and fits, heapseg's S_D."""
    pts = pd.read_csv(exp / "dem_segregation_points.csv")
    for sp, col in (("light", "tab:red"), ("heavy", "k")):
        p = pts[pts["species"] == sp]
        a.scatter(p["gamma_1mc"], p["w_s"] * 1e3, s=6, color=col, alpha=0.35, label=f"DEM bins, {sp}")
    g = np.linspace(0, max(pts["gamma_1mc"].max(), 1e-9), 10)
    seg = dem["segregation"]
    a.plot(g, seg["S_D_light"] * g * 1e3, color="tab:red", lw=2, label=f"DEM S_D,l = {seg['S_D_light'] * 1e3:.3f} mm")
    a.plot(g, seg["S_D_heavy"] * g * 1e3, color="k", lw=2, label=f"DEM S_D,h = {seg['S_D_heavy'] * 1e3:.3f} mm")
    if kin.get("S_D") is not None:
        a.plot(g, kin["S_D_light"] * g * 1e3, "--", color="tab:blue", lw=1.5,
               label=f"heapseg S_D = {kin['S_D'] * 1e3:.3f} mm")
        a.plot(g, kin["S_D_heavy"] * g * 1e3, "--", color="tab:blue", lw=1.5)
    a.set(xlabel=r"$\dot\gamma (1 - c_i)$ (1/s)", ylabel="$w_{s,i}$ (mm/s)",
          title=f"segregation velocity (Figure 7a; DEM lag {seg.get('lag_s', 0) * 1e3:.0f} ms)")
    a.set_ylim(np.percentile(pts["w_s"] * 1e3, [1, 99]) * 1.3)
    a.legend(fontsize=7)


def _diffusion_panel(a, dem, kin, results):
    """D against gamma_dot d^2 (Figure 9): DEM per slab and layer, heapseg per slab and layer."""
    bd = pd.DataFrame(dem["diffusion"]["by_depth"])
    a.plot(bd["gd2"] * 1e6, bd["D"] * 1e6, "o-", color="tab:red", label="DEM, per 1 d slab (diffusive slope)")
    a.axhline(dem["diffusion"]["D"] * 1e6, color="tab:red", lw=1, ls=":", label=f"DEM layer D = {dem['diffusion']['D'] * 1e6:.2f}")
    dcsv = results / "ptv" / "diffusion.csv"
    if dcsv.is_file():
        hb = pd.read_csv(dcsv)
        hb = hb[np.isfinite(hb["D"]) & np.isfinite(hb["gd2"])]
        a.plot(hb["gd2"] * 1e6, hb["D"] * 1e6, "s--", color="tab:blue", ms=4, label="heapseg, per 1 d slab")
    if kin.get("D") is not None:
        a.axhline(kin["D"] * 1e6, color="tab:blue", ls="--", label=f"heapseg D = {kin['D'] * 1e6:.2f}")
    a.set(xlabel=r"$\dot\gamma d^2$ (mm$^2$/s)", ylabel="D (mm$^2$/s)", title="diffusion (Figure 9)")
    a.legend(fontsize=7)


def dem_figure(exp, results, res: dict, fig=None):
    """The three-panel Figure 11-style comparison (see the module docstring).

    Parameters
    ----------
    exp, results : str or Path
        The ``heap-synth dem`` folder and the ``heapseg run`` output folder.
    res : dict
        :func:`compare_dem` of the two.
    fig : matplotlib.figure.Figure, optional
        An empty figure to draw into; default a new 15 x 4.6 in figure drawn by Agg
        alone (no pyplot).

    Returns
    -------
    matplotlib.figure.Figure
        ``fig``, or the new figure.
    """
    exp, results = Path(exp), Path(results)
    truth = json.loads((exp / "truth.json").read_text())
    kin = json.loads((results / "ptv" / "kinematics.json").read_text())
    dep = pd.read_csv(results / "deposit" / "deposit.csv")
    dem = truth["dem"]
    d = truth["video"]["si"]["diameter"]
    if fig is None:
        fig = agg_figure((15, 4.6))
    ax = fig.subplots(1, 3)
    _deposit_panel(ax[0], res, truth, dep, results)
    _segregation_panel(ax[1], exp, dem, kin)
    _diffusion_panel(ax[2], dem, kin, results)
    fig.suptitle(f"DEM heap R_D = {dem['setup']['density_ratio']:g}: theory, DEM and heapseg (d = {d * 1e3:g} mm)",
                 fontsize=10)
    return fig


def comparison_figure(exp, results, out_png, out_json=None) -> dict:
    """Write the Figure 11-style comparison (see the module docstring).

    Parameters
    ----------
    exp, results : str or Path
        The ``heap-synth dem`` folder and the ``heapseg run`` output folder.
    out_png : str or Path
        The figure (:func:`dem_figure`), written atomically.
    out_json : str or Path, optional
        :func:`compare_dem` without the model curve, written atomically.

    Returns
    -------
    dict
        :func:`compare_dem`.
    """
    res = compare_dem(exp, results)
    save_figure(dem_figure(exp, results, res), out_png)
    if out_json is not None:
        write_json(out_json, {k: v for k, v in res.items() if k not in ("x_model", "c_model")})
    return res


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (3, 4):
        print("usage: python -m heapseg.synthetic.dem_report EXP RESULTS OUT.png [OUT.json]", file=sys.stderr)
        return 2
    try:
        res = comparison_figure(*argv)
    except InputError as exc:
        print(f"dem_report: {exc}", file=sys.stderr)
        return 2
    for r in res["rows"]:
        err = "" if r["error"] is None else f"{100 * r['error']:+.1f} %"
        print(f"{r['quantity']:8s} DEM {r['dem']:.4g}  heapseg {r['heapseg']:.4g}  {err}")
    print(f"deposit RMS (imaging vs DEM box) {res['deposit_rms_imaging_vs_dem']:.3f}; model with DEM kinematics vs "
          f"DEM box {res['model_with_dem_kinematics']['rms_vs_dem_box']:.3f}, vs layer exit "
          f"{res['model_with_dem_kinematics']['rms_vs_dem_layer_exit']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
