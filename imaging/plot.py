"""``deposit.png``: the original with the box, the rectified strip, and c_l(x) (the paper's Figs 2 and 3c)."""

from __future__ import annotations

import numpy as np
from matplotlib.gridspec import GridSpec

from heapseg.io import agg_figure

__all__ = ["deposit_figure"]


def _display_range(a):
    lo, hi = np.percentile(a, [0.5, 99.5])
    return (float(lo), float(hi)) if hi > lo else (float(lo), float(lo) + 1.0)


def deposit_figure(result, title: str | None = None, truth=None, fig=None):
    """Build the three-panel deposit figure.

    Parameters
    ----------
    result : imaging.deposit.DepositResult
        The measurement to draw.
    title : str, optional
        Figure title.
    truth : (x_norm, c) arrays, optional
        A reference profile drawn for comparison (e.g. a synthetic image's truth).
    fig : matplotlib.figure.Figure, optional
        An empty figure to draw the three panels into; default a new 7.2 x 8.4 in
        constrained-layout figure drawn by Agg alone (no pyplot).

    Returns
    -------
    matplotlib.figure.Figure
        ``fig``, or the new figure.

    Examples
    --------
    >>> fig = deposit_figure(measure_deposit("deposit.png", "heavy.png", "light.png"))  # doctest: +SKIP
    >>> save_figure(fig, "deposit.png")  # doctest: +SKIP
    """
    rows, cols = result.image.shape
    if fig is None:
        fig = agg_figure((7.2, 8.4), layout="constrained")
    gs = GridSpec(3, 1, figure=fig, height_ratios=[rows / cols * 1.0 + 0.05, 0.42, 0.62])

    _image_panel(fig.add_subplot(gs[0]), result)
    _strip_panel(fig.add_subplot(gs[1]), result)
    _profile_panel(fig.add_subplot(gs[2]), result, truth)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def _image_panel(ax, result) -> None:
    """(a) the original with the box, the bin edges and the surface."""
    img = result.image
    rows = img.shape[0]
    box = result.box
    vmin, vmax = _display_range(img)
    ax.imshow(img, cmap="gray", vmin=vmin, vmax=vmax, interpolation="antialiased")
    poly = np.vstack([box, box[:1]])
    ax.plot(poly[:, 0], poly[:, 1], color="white", lw=1.6)
    ax.plot(poly[:, 0], poly[:, 1], color="tab:red", lw=0.7, ls="--")
    # bin edges drawn back on the original through the inverse affine map
    r = result.rectifier
    for e in result.edges[1:-1]:
        u = e * r.width - 0.5
        xs, ys = r.to_image([u, u], [-0.5, r.height - 0.5])
        ax.plot(xs, ys, color="white", lw=0.4, alpha=0.6)
    if result.surface is not None:
        s = result.surface
        ax.plot([s.x0, s.x1], [s.y0, s.y1], color="tab:orange", lw=1.2, ls=":")
        ax.plot([s.x0], [s.y0], "o", color="tab:orange", ms=4)
        lab = "detected" if result.surface_source == "detected" else "given"
        ax.text(0.01, 0.02, f"free surface ({lab}): α = {result.alpha_deg:.2f}°", transform=ax.transAxes,
                color="white", fontsize=8, va="bottom",
                bbox=dict(facecolor="black", alpha=0.5, lw=0, pad=2))
    else:
        ax.text(0.01, 0.02, f"box top edge: α = {result.alpha_deg:.2f}°", transform=ax.transAxes,
                color="white", fontsize=8, va="bottom", bbox=dict(facecolor="black", alpha=0.5, lw=0, pad=2))
    lab_box = dict(facecolor="black", alpha=0.55, lw=0, pad=1.5)
    pad = 0.012 * rows
    for (top, bottom), text in (((box[0], box[3]), "x = 0"), ((box[1], box[2]), "x = 1")):
        below = bottom[1] + pad + 0.05 * rows < rows        # room under the box, else above it
        ax.text(bottom[0] if below else top[0], bottom[1] + pad if below else top[1] - pad, text,
                color="white", fontsize=7, ha="center", va="top" if below else "bottom", bbox=lab_box, clip_on=True)
    ax.set_xlabel("image column x (px)")
    ax.set_ylabel("image row y (px)")
    ax.set_title("(a) deposit image with the analysed box", fontsize=10, loc="left")


def _strip_panel(ax, result) -> None:
    """(b) the rectified strip with the bin edges."""
    box = result.box
    strip = result.strip
    svmin, svmax = _display_range(strip)
    bh = box[3, 1] - box[0, 1]
    ax.imshow(strip, cmap="gray", vmin=svmin, vmax=svmax, aspect="auto",
              extent=(0.0, 1.0, bh, 0.0), interpolation="antialiased")
    ax.set_xlim(0, 1)
    ax.set_xticks(result.edges, minor=True)
    ax.tick_params(axis="x", which="minor", length=3, top=True, bottom=False)
    ax.set_xlabel("streamwise position x/L_box (-)")
    ax.set_ylabel("depth in box (px)")
    ax.set_title("(b) box rotated by α and sheared into a rectangle", fontsize=10, loc="left")


def _profile_panel(ax, result, truth) -> None:
    """(c) the profile c_l(x) with its standard errors (and a reference profile if given)."""
    prof = result.profile
    x = prof["x_norm"].to_numpy()
    ax.axhline(0.5, color="0.8", lw=0.8, zorder=0)
    if truth is not None:
        tx, tc = truth
        ax.plot(tx, tc, "s", mfc="none", color="tab:orange", ms=6, label="truth", zorder=2)
    ax.errorbar(x, prof["c_light"], yerr=prof["stderr"], fmt="o-", color="tab:blue", ms=4, lw=1.2,
                capsize=2, label="measured $c_l$ (± s.e.)", zorder=3)
    raw = prof["c_light_raw"].to_numpy()
    if np.any((raw < 0) | (raw > 1)):
        ax.plot(x, raw, "x", color="tab:gray", ms=4, label="unclipped")
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("streamwise position x/L_box (-)")
    ax.set_ylabel("light concentration $c_l$ (-)")
    cal = result.calibration
    ax.set_title(f"(c) deposit profile, {len(x)} bins, calibration per {'column' if cal.mode == 'columns' else 'mean'}"
                 + (" + mixtures" if cal.curve is not None else ""), fontsize=10, loc="left")
    if result.px_size is not None and "x_m" in prof:
        L = result.length_px * result.px_size
        sec = ax.secondary_xaxis("top", functions=(lambda v: v * L * 100, lambda v: v / (L * 100)))
        sec.set_xlabel("distance from the box's upstream edge (cm)")
    ax.legend(fontsize=8, loc="best", frameon=False)
    ax.grid(alpha=0.25)
