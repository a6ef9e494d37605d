"""Figure 7a of the paper from measured tracks (w_s,i against gamma_dot (1 - c_i)) and the Figure 13 asymmetry."""

from __future__ import annotations

import numpy as np

from heapseg.io import agg_figure
from heapseg.segregation.estimate import asymmetry_curve

__all__ = ["COLOURS", "plot_segregation"]

COLOURS = {"light": "#d62728", "heavy": "black"}  # the paper's red / black


def _unit_labels(units: str):
    length, time = (units.split(",") + ["frame"])[:2]
    return length, time


def plot_segregation(res, units: str = "px,frame", C=None, fig=None):
    """Draw ``w_s,i`` per bin against ``gamma_dot (1 - c_i)`` with the fitted lines.

    Light in red, heavy in black, error bars one standard error per bin, the
    lines through the origin with slopes ``S_D,l`` and ``S_D,h`` and their
    bootstrap intervals in the legend; a second panel shows the local slope in
    classes of ``1 - c_i`` with the fitted ``S_D(c)``.

    Parameters
    ----------
    res : SegregationResult
    units : str
        ``"px,frame"`` or ``"m,s"`` (lengths in mm on the axes).
    C : float, optional
        The density constant of eq. 3.4, shown in the title.
    fig : matplotlib.figure.Figure, optional
        Drawn on (two panels added); default a new figure without pyplot.

    Returns
    -------
    matplotlib.figure.Figure
    """
    length, time = _unit_labels(units)
    scale, lunit = (1e3, "mm") if length == "m" else (1.0, length)
    fig = agg_figure((9.6, 4.0)) if fig is None else fig  # (without pyplot)
    ax, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.35, 1]})
    b = res.bins
    xmax = 0.0
    for s, slope, ci in (("light", res.sd_light, res.sd_light_ci), ("heavy", res.sd_heavy, res.sd_heavy_ci)):
        m = (b["species"] == s) & b["used"]
        X, y, e = b["X"][m], b["w_s"][m] * scale, b["w_s_se"][m] * scale
        ax.errorbar(X, y, yerr=e, fmt="o", ms=3.5, color=COLOURS[s], alpha=0.75, lw=0.8,
                    label=f"{s} bins")
        if len(X):
            xmax = max(xmax, float(np.nanmax(X)))
        xx = np.linspace(0, xmax if xmax > 0 else 1.0, 50)
        if np.isfinite(slope):
            ax.plot(xx, slope * xx * scale, color=COLOURS[s], lw=1.8,
                    label=(f"$S_{{D,{s[0]}}}$ = {slope * scale:.3g} {lunit} "
                           f"[{ci[0] * scale:.3g}, {ci[1] * scale:.3g}]"))
    ax.axhline(0, color="0.6", lw=0.6)
    ax.set_xlabel(r"$\dot\gamma\,(1-c_i)$ (1/%s)" % time)
    ax.set_ylabel(r"$w_{s,i}$ (%s/%s)" % (lunit, time))
    title = f"$S_D$ = {res.sd * scale:.3g} {lunit}, {res.conf:.0%} CI [{res.sd_ci[0] * scale:.3g}, " \
            f"{res.sd_ci[1] * scale:.3g}]"
    if C is not None:
        title += f", C = {C:.3g}"
    if not res.significant:
        title += "\n(not significant)"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7.5, frameon=False, loc="best")
    ax.set_xlim(left=0)
    ax.set_title("(a) " + ax.get_title(), fontsize=9)
    # (b) the local slope against 1 - c_i (the asymmetry of Figure 13, §4c)

    a = asymmetry_curve(res)
    for s in ("light", "heavy"):
        m = a["species"] == s
        sign = 1.0 if s == "light" else -1.0
        ax2.errorbar(a["one_minus_c"][m], sign * a["slope"][m] * scale, yerr=a["slope_se"][m] * scale,
                     fmt="o-", ms=4, color=COLOURS[s], label=f"{s}" + ("" if s == "light" else " (sign flipped)"))
    cc = np.linspace(0.05, 0.95, 50)
    s0, s1 = res.sd_c_coef
    if np.isfinite(s0) and np.isfinite(s1):
        ax2.plot(cc, (s0 + s1 * ((1 - cc) - 0.5)) * scale, color=COLOURS["light"], lw=1, ls="--",
                 label=r"fit $S_D(c)$ at $c_l = c_i$")
        ax2.plot(cc, (s0 + s1 * (cc - 0.5)) * scale, color=COLOURS["heavy"], lw=1, ls="--",
                 label=r"fit $S_D(c)$ at $c_l = 1 - c_i$")
    ax2.axhline(res.sd * scale, color="0.5", lw=0.8, ls=":")
    ax2.set_xlim(0, 1)
    ax2.set_xlabel(r"$1 - c_i$")
    ax2.set_ylabel(r"$|w_{s,i}| / (\dot\gamma (1-c_i))$ (%s)" % lunit)
    ax2.set_title(r"(b) local $S_{D,i}$ against $1 - c_i$ (Fig. 13)", fontsize=9)
    ax2.legend(fontsize=7, frameon=False, loc="best")
    fig.tight_layout()
    return fig
