"""Figures of a model solution (paper Figure 10 layout), matplotlib Agg."""

from __future__ import annotations

import matplotlib
import numpy as np

from heapseg.io import agg_figure

__all__ = ["prediction_figure"]


def prediction_figure(sol, title: str | None = None, fig=None):
    """c_l contour in the flowing layer above the deposit profile c_l(x, -1).

    Parameters
    ----------
    sol : model.Solution
        The solution to draw.
    title : str, optional
        Figure title; default Pe, Lambda and c0.
    fig : matplotlib.figure.Figure, optional
        An empty figure to draw the two panels into; default a new 6.4 x 5.2 in
        figure drawn by Agg alone (no pyplot).

    Returns
    -------
    matplotlib.figure.Figure
        ``fig``, or the new figure.

    Examples
    --------
    >>> fig = prediction_figure(solve(pe=189, lam=0.21))  # doctest: +SKIP
    >>> save_figure(fig, "prediction.png")  # doctest: +SKIP
    """
    if fig is None:
        fig = agg_figure((6.4, 5.2))
    ax0, ax1 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [1.0, 1.0], "hspace": 0.12})
    # the field resampled onto a uniform (x, z) raster and drawn as one image:
    # the look of a 40-level contourf at a fraction of its drawing time
    xg = np.linspace(0.0, 1.0, 481)
    zg = np.linspace(-1.0, 0.0, 161)
    cx = np.array([np.interp(xg, sol.x, row) for row in sol.c])           # (nz, 481)
    cz = np.array([np.interp(zg, sol.z, col) for col in cx.T]).T          # (161, 481)
    levels = np.linspace(0.0, 1.0, 41)
    cmap = matplotlib.colormaps["jet"].resampled(levels.size - 1)  # = pyplot.get_cmap("jet", 40)
    cf = ax0.imshow(np.clip(cz, 0, 1), origin="lower", extent=(0.0, 1.0, -1.0, 0.0), aspect="auto",
                    cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest")
    ax0.set_ylabel(r"$z/\delta$")
    ax0.set_ylim(-1.0, 0.0)
    ax0.set_yticks([-1.0, -0.5, 0.0])
    cb = fig.colorbar(cf, ax=[ax0, ax1], location="right", fraction=0.04, pad=0.02,
                      ticks=[0, 0.25, 0.5, 0.75, 1.0])
    cb.set_label(r"light concentration $c_l$")
    ax1.plot(sol.x, sol.deposit, "k-", lw=1.6, label="theory")
    ax1.set_xlim(0.0, 1.0)
    ax1.set_ylim(0.0, 1.0)
    ax1.set_xlabel(r"$x/L$")
    ax1.set_ylabel(r"$c_l(x/L,\ z/\delta=-1)$")
    ax1.grid(alpha=0.3)
    lam = sol.lam
    lam_txt = r"$\Lambda(c)$" if callable(lam) else rf"$\Lambda$ = {lam:.3g}"
    ax0.set_title(title or rf"Pe = {sol.pe:.3g}, {lam_txt}, $c_0$ = {sol.c0:.2g}", fontsize=10)
    return fig
