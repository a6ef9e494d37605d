"""Figures: ``kinematics.png`` (paper Figures 4a-c and 5a) and ``diffusion.png`` (§3d, Figure 9)."""

from __future__ import annotations

import math

import numpy as np

from heapseg.io import agg_figure

__all__ = ["plot_kinematics", "plot_diffusion"]


def _fig(fig, nrows, ncols, figsize):
    """The given figure, or a new one without pyplot (:func:`heapseg.io.agg_figure`), and its
    ``nrows x ncols`` axes (as trackpy's ``plots.make_axes`` gives an ``ax``)."""
    if fig is None:
        fig = agg_figure(figsize)
    return fig, fig.subplots(nrows, ncols)


def plot_kinematics(kin, summary: dict | None = None, fig=None):
    """u_s(x) with its linear fit, δ(x), collapsed u/u_s vs z/δ with e^{kz/δ}, and w vs eq. 3.2.

    Parameters
    ----------
    kin : Kinematics
        From :func:`heapseg.kinematics.compute_kinematics`.
    summary : dict, optional
        Default ``kin.summary``.
    fig : matplotlib.figure.Figure, optional
        Drawn on (its four panels added); default a new figure without pyplot.

    Returns
    -------
    matplotlib.figure.Figure
    """
    summary = kin.summary if summary is None else summary
    lu, tu = summary.get("length_unit", "px"), summary.get("time_unit", "frame")
    fig, ax = _fig(fig, 2, 2, figsize=(10, 8))
    pr = kin.profiles
    a = ax[0, 0]
    a.errorbar(pr["x"], pr["u_s"], yerr=pr["u_s_err"], fmt="o", ms=4, label="PTV")
    if math.isfinite(summary.get("us_slope", float("nan"))):
        xx = np.linspace(0, max(pr["x"].max(), 0), 50)
        a.plot(xx, summary["us_inlet"] + summary["us_slope"] * xx, "k-",
               label=f"fit, L = {summary['L']:.4g} {lu}")
    a.set_xlabel(f"x ({lu})")
    a.set_ylabel(f"$u_s$ ({lu}/{tu})")
    a.set_title("(a) surface velocity", y=1.0)
    a.legend()
    a = ax[0, 1]
    a.plot(pr["x"], pr["delta"] / summary["diameter"], "o", ms=4)
    if math.isfinite(summary.get("delta", float("nan"))):
        a.axhline(summary["delta"] / summary["diameter"], color="k", ls="--",
                  label=r"$\bar\delta$ = %.2f d" % (summary["delta"] / summary["diameter"]))
        a.legend()
    a.set_xlabel(f"x ({lu})")
    a.set_ylabel(r"$\delta / d$")
    a.set_ylim(bottom=0)
    a.set_title(r"(b) flowing-layer depth, $u(-\delta) = 0.1\,u_s$", y=1.0)
    a = ax[1, 0]
    c = kin.collapse
    if len(c):
        sc = a.scatter(c["ratio"], c["zeta"], c=c["x"], s=10, cmap="viridis")
        fig.colorbar(sc, ax=a, label=f"x ({lu})")
    k = summary.get("k", float("nan"))
    if math.isfinite(k):
        zz = np.linspace(-1.5, 0, 100)
        a.plot(np.exp(k * zz), zz, "k-", label=f"$e^{{kz/\\delta}}$, k = {k:.2f}")
        a.legend(loc="lower right")
    a.set_xlabel(r"$u / u_s$")
    a.set_ylabel(r"$z / \bar\delta$")
    a.set_xlim(0, 1.3)
    a.set_ylim(-1.6, 0.1)
    a.set_title("(c) normalised streamwise profiles (eq. 3.1)", y=1.0)
    a = ax[1, 1]
    f = kin.field
    L, q, delta = summary.get("L"), summary.get("q"), summary.get("delta")
    if all(v is not None and math.isfinite(v) for v in (L, q, delta)) and q > 0 and L > 0:
        prof = f.groupby("z").apply(lambda g: np.average(g["w"], weights=g["n"]), include_groups=False)
        a.plot(prof.to_numpy() * L / q, prof.index.to_numpy() / delta, "o", ms=4, label="PTV (x-averaged)")
        zz = np.linspace(-1.5, 0, 100)
        kk = k if math.isfinite(k) else 2.3
        a.plot((np.exp(kk * zz) - 1) / (1 - math.exp(-kk)), zz, "k-", label="eq. 3.2")
        a.legend()
    a.set_xlabel(r"$w L / q$")
    a.set_ylabel(r"$z / \bar\delta$")
    a.set_ylim(-1.6, 0.1)
    a.set_title("(d) normal velocity, rising frame (eq. 3.2)", y=1.0)
    fig.subplots_adjust(left=0.08, right=0.97, bottom=0.07, top=0.95, wspace=0.3, hspace=0.3)
    return fig


def plot_diffusion(kin, summary: dict | None = None, fig=None):
    """<ΔZ²>(Δt) with the fit 2DΔt + c, and D against γ̇d² per depth (Figure 9).

    SI results are drawn in the paper's units: Δt in ms, lengths in mm, D in mm²/s.

    Parameters
    ----------
    kin : Kinematics
        From :func:`heapseg.kinematics.compute_kinematics`.
    summary : dict, optional
        Default ``kin.summary``.
    fig : matplotlib.figure.Figure, optional
        Drawn on (its two panels added); default a new figure without pyplot.

    Returns
    -------
    matplotlib.figure.Figure
    """
    summary = kin.summary if summary is None else summary
    lu, tu = summary.get("length_unit", "px"), summary.get("time_unit", "frame")
    si = lu == "m"
    ls, ts = (1e3, 1e3) if si else (1.0, 1.0)         # length and Δt display scales
    lu_d, tu_d = ("mm", "ms") if si else (lu, tu)
    du = "mm²/s" if si else f"{lu}²/{tu}"                # D and γ̇d²
    dscale = 1e6 if si else 1.0
    fig, ax = _fig(fig, 1, 2, figsize=(10, 4))
    rows = [r[:2] for r in (summary.get("msd") or [])]
    msd = np.array(rows, float).reshape(-1, 2)
    a = ax[0]
    if len(msd):
        # MSD/(2 dt): levels off at D where the motion is diffusive (ballistic below the
        # correlation time); the local slope and the fitted window of kinematics
        a.semilogx(msd[:, 0] * ts, msd[:, 1] / (2 * msd[:, 0]) * dscale, "o", mfc="none",
                   label=r"$\langle \Delta Z^2\rangle / 2\Delta t$")
        loc = np.array(summary.get("D_local") or [], float)
        if loc.size == len(msd):
            a.semilogx(msd[:, 0] * ts, loc * dscale, ".-", label="local slope")
        D = summary.get("D", float("nan"))
        Dp = summary.get("D_pooled")
        win = summary.get("D_window") or [float("nan")] * 2
        if Dp is not None and math.isfinite(Dp) and Dp != D:
            a.axhline(Dp * dscale, color="k", lw=1, ls="--", label=f"this curve's fit: {Dp * dscale:.3g} {du}")
        if D is not None and math.isfinite(D):
            a.axhline(D * dscale, color="k", lw=1.2,
                      label=f"layer D = {D * dscale:.3g} {du}" + ("" if summary.get("D_plateau") else " (lower bound)"))
        if all(w is not None and math.isfinite(w) for w in win):
            a.axvspan(win[0] * ts, win[1] * ts, color="0.9", zorder=0, label="window")
        a.legend(fontsize=8)
    a.set_xlabel(f"Δt ({tu_d})")
    a.set_ylabel(f"D ({du})")
    a.set_title("non-affine path, pooled interior (§3d)", y=1.0)
    a = ax[1]
    dd = kin.diffusion
    if len(dd):
        pl = dd["plateau"].to_numpy(bool) if "plateau" in dd else np.ones(len(dd), bool)
        for m, mfc, lab in ((pl, None, "diffusive"), (~pl, "none", "lower bound")):
            if m.any():
                a.errorbar(dd["gd2"][m] * dscale, dd["D"][m] * dscale, yerr=dd["D_err"][m] * dscale, fmt="o",
                           mfc=mfc, color="C0", label=lab)
        D = summary.get("D")
        if D is not None and math.isfinite(D):
            a.axhline(D * dscale, color="k", lw=1.2, label="layer D (depth average)")
        a.legend(fontsize=8)
    a.set_xlabel(rf"$\dot\gamma d^2$ ({du})")
    a.set_ylabel(f"D ({du})")
    a.set_title("D against local shear (Figure 9)", y=1.0)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.14, top=0.9, wspace=0.28)
    return fig
