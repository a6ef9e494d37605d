"""Overlays of an experiment's inputs, for notebooks and ``heapseg inspect``.

Each function draws on ``ax`` (a matplotlib Axes) and returns it; with ``ax=None``
it makes its own Figure with the object API (``Figure`` + ``FigureCanvasAgg``, no
pyplot state, as trackpy's ``plots.make_axes``), sized to the image::

    from heapseg import plot
    ax = plot.geometry(image, exp.deposit)           # surface, box, bins
    ax = plot.detections(frame, tracks)               # beads by species, displacements
    ax.figure.savefig("frame.png")

Image coordinates are pixels, y down, as in the experiment TOML.
"""

from __future__ import annotations

import math

import numpy as np

from heapseg.geometry import Surface, box_below_surface

__all__ = ["geometry", "detections", "issues", "surface_line", "band", "inlet_region", "make_axes", "box_of",
           "SPECIES_COLOURS", "INLET_FRACTION"]

#: species -> colour of its detections
SPECIES_COLOURS = {"light": "#ff8c00", "heavy": "#1e90ff"}
SURFACE_COLOUR = "#ff00ff"
BOX_COLOUR = "#00e000"
ISSUE_COLOUR = "#ff2020"
INLET_COLOUR = "#ffd700"
#: the inlet region of the c0 check: x_s < INLET_FRACTION L (heapseg.species' ThresholdLabeller.check)
INLET_FRACTION = 0.2


def make_axes(image=None, ax=None, width_in: float = 9.0):
    """``ax`` itself, or the Axes of a new Agg figure (the image's aspect, no pyplot)."""
    if ax is not None:
        return ax
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h, w = (np.asarray(image).shape[:2] if image is not None else (3, 4))
    fig = Figure(figsize=(width_in, max(2.0, width_in * h / max(w, 1))), dpi=110)
    FigureCanvasAgg(fig)
    return fig.add_axes((0, 0, 1, 1))


def _show(ax, image):
    if image is None:
        return
    a = np.asarray(image)
    kw = {} if a.ndim == 3 else {"cmap": "gray"}
    ax.imshow(a, interpolation="nearest", **kw)
    ax.set_xlim(-0.5, a.shape[1] - 0.5)
    ax.set_ylim(a.shape[0] - 0.5, -0.5)
    ax.set_axis_off()


def _surface(s) -> Surface | None:
    if s is None or isinstance(s, str):
        return None
    return s if isinstance(s, Surface) else Surface.from_points(s)


def box_of(setup) -> np.ndarray | None:
    """The deposit box corners (UT, DT, DB, UB) a DepositSetup-like object describes, or None."""
    box = getattr(setup, "box", None)
    if box is not None:
        return np.asarray(box, dtype=float)
    s = _surface(getattr(setup, "surface", None))
    below, height = getattr(setup, "below", None), getattr(setup, "height", None)
    if s is None or below is None or height is None:
        return None
    try:
        return box_below_surface(s, float(below), float(height), getattr(setup, "columns", None))
    except ValueError:
        return None


def surface_line(ax, surface, *, colour=SURFACE_COLOUR, label="surface", ls="-", lw=2.0, ends=True):
    """The free-surface line, its upstream end marked U and downstream end D."""
    s = _surface(surface)
    if s is None:
        return ax
    ax.plot([s.x0, s.x1], [s.y0, s.y1], ls, color=colour, lw=lw, label=f"{label} ({s.alpha_deg:.1f}°)")
    if ends:
        for x, y, t in ((s.x0, s.y0, "U"), (s.x1, s.y1, "D")):
            ax.plot([x], [y], "o", color=colour, ms=6, mec="k")
            ax.annotate(t, (x, y), xytext=(4, -8), textcoords="offset points", color=colour, fontsize=9,
                        weight="bold")
    return ax


def band(ax, surface, d: float, depth: float, above: float, *, colour="#ffff00"):
    """The tracked band ``-depth d <= zs <= above d`` about the surface (dashed)."""
    s = _surface(surface)
    if s is None:
        return ax
    xs = np.array([0.0, s.length])
    for k, z in enumerate((above * d, -depth * d)):
        x, y = s.to_image(xs, np.full(2, z))
        ax.plot(x, y, "--", color=colour, lw=1.3, label=f"tracked band ({depth:g} d below, {above:g} d above)"
                if k == 0 else None)
    return ax


def inlet_region(ax, surface, depth_px: float, *, frac: float = INLET_FRACTION, colour=INLET_COLOUR,
                 label=None):
    """The inlet region of the species' c0 check, shaded: the first ``frac`` L of the flowing layer
    (``0 <= x_s <= frac L``, ``-depth_px <= z_s <= 0`` about the surface; the labels there are
    checked against the feed's light fraction, and segregation's c_feed calibration uses the first
    streamwise bin column, inside it)."""
    from matplotlib.patches import Polygon

    s = _surface(surface)
    if s is None:
        return ax
    xs = np.array([0.0, frac * s.length, frac * s.length, 0.0])
    zs = np.array([0.0, 0.0, -float(depth_px), -float(depth_px)])
    x, y = s.to_image(xs, zs)
    label = label or f"inlet region of the c0 check (x_s < {frac:g} L)"
    ax.add_patch(Polygon(np.column_stack([x, y]), closed=True, fc=colour, ec=colour, alpha=0.3, lw=1.2,
                         label=label, zorder=3))
    return ax


def geometry(image, setup, ax=None, *, profile=None, band_depth=None, band_above=None, title=None):
    """The geometry an experiment's section describes, over its image.

    Parameters
    ----------
    image : 2D/3D array or None
    setup : DepositSetup, VideoSetup or Experiment (its deposit, else its video)
        Anything with ``surface`` and either ``box`` or ``below``/``height`` (a deposit:
        the box and its ``bins``), or ``surface`` and ``diameter_px`` (a video: the
        tracked band, ``band_depth``/``band_above`` diameters, default 14 and 2).
    profile : DataFrame, optional
        A measured deposit profile (``c_light`` per bin): each bin filled in its colour.
    """
    if hasattr(setup, "deposit") and hasattr(setup, "video"):
        setup = setup.deposit if setup.deposit is not None else setup.video
    ax = make_axes(image, ax)
    _show(ax, image)
    surf = getattr(setup, "surface", None)
    surface_line(ax, surf, label="surface (TOML)")
    box = box_of(setup)
    if box is not None:
        bins = int(getattr(setup, "bins", 0) or 0)
        closed = np.vstack([box, box[:1]])
        ax.plot(closed[:, 0], closed[:, 1], "-", color=BOX_COLOUR, lw=1.8, label="deposit box")
        if bins > 1:
            for t in np.linspace(0, 1, bins + 1)[1:-1]:
                top = box[0] + t * (box[1] - box[0])
                bot = box[3] + t * (box[2] - box[3])
                ax.plot([top[0], bot[0]], [top[1], bot[1]], "-", color=BOX_COLOUR, lw=0.6, alpha=0.8)
        if profile is not None and "c_light" in profile and bins >= 1:
            from matplotlib import cm, colormaps, colors
            from matplotlib.patches import Polygon

            cmap, norm = colormaps["viridis"], colors.Normalize(0, 1)
            c = np.asarray(profile["c_light"], float)
            edges = np.linspace(0, 1, len(c) + 1)
            for k, ck in enumerate(c):
                t0, t1 = edges[k], edges[k + 1]
                quad = [box[0] + t0 * (box[1] - box[0]), box[0] + t1 * (box[1] - box[0]),
                        box[3] + t1 * (box[2] - box[3]), box[3] + t0 * (box[2] - box[3])]
                ax.add_patch(Polygon(quad, closed=True, fc=cmap(norm(ck)) if math.isfinite(ck) else "none",
                                     ec="none", alpha=0.55))
            sm = cm.ScalarMappable(norm=norm, cmap=cmap)
            cax = ax.inset_axes((0.70, 0.04, 0.26, 0.025))
            cb = ax.figure.colorbar(sm, cax=cax, orientation="horizontal")
            cb.set_label("calibrated c_l per bin", color="w", fontsize=8)
            cb.ax.tick_params(colors="w", labelsize=7)
    dpx = getattr(setup, "diameter_px", None)
    if dpx is not None and surf is not None and not isinstance(surf, str):
        band(ax, surf, float(dpx), 14.0 if band_depth is None else band_depth,
             2.0 if band_above is None else band_above)
    if title:
        ax.set_title(title)
    _legend(ax)
    return ax


def detections(frame, tracks, ax=None, *, frame_no=None, vectors: bool = True, magnify: float = 1.0,
               min_conf: float = 0.0):
    """The beads located in one frame, coloured by species, their confidence as opacity.

    Parameters
    ----------
    frame : 2D array or None
        The grey frame.
    tracks : DataFrame
        ``frame, x, y`` and optionally ``particle``, ``species``, ``species_conf`` (``ptv.track_frames``).
    frame_no : int, optional
        Which ``frame`` of ``tracks`` (default the first).
    vectors : bool
        Draw each track's displacement from its first to its last detection (with ``particle``),
        ``magnify`` times.
    """
    ax = make_axes(frame, ax)
    _show(ax, frame)
    if tracks is None or len(tracks) == 0:
        return ax
    f0 = int(tracks["frame"].min()) if frame_no is None else int(frame_no)
    rows = tracks[tracks["frame"] == f0]
    species = rows["species"].astype(str).to_numpy() if "species" in rows else np.full(len(rows), "bead")
    conf = (rows["species_conf"].to_numpy(float) if "species_conf" in rows else np.ones(len(rows)))
    conf = np.nan_to_num(conf, nan=0.5)
    for sp in sorted(set(species)):
        m = (species == sp) & (conf >= min_conf)
        if not m.any():
            continue
        rgba = np.zeros((int(m.sum()), 4))
        from matplotlib.colors import to_rgba

        rgba[:] = to_rgba(SPECIES_COLOURS.get(sp, "#ffffff"))
        rgba[:, 3] = 0.25 + 0.75 * np.clip((conf[m] - 0.5) / 0.5, 0, 1)
        ax.scatter(rows["x"].to_numpy()[m], rows["y"].to_numpy()[m], s=14, facecolors="none", edgecolors=rgba,
                   linewidths=1.2, label=f"{sp} ({int(m.sum())}, mean confidence {conf[m].mean():.2f})")
    if vectors and "particle" in tracks and tracks["frame"].nunique() > 1:
        g = tracks.sort_values("frame").groupby("particle")
        first, last = g[["x", "y"]].first(), g[["x", "y"]].last()
        n = g.size()
        keep = n >= 2
        dx = (last["x"] - first["x"])[keep].to_numpy()
        dy = (last["y"] - first["y"])[keep].to_numpy()
        if dx.size:
            ax.quiver(first["x"][keep].to_numpy(), first["y"][keep].to_numpy(), dx, dy, angles="xy",
                      scale_units="xy", scale=1.0 / magnify, color="#ff3030", width=0.0018,
                      label=f"displacement over frames {int(tracks['frame'].min())}-{int(tracks['frame'].max())}"
                            + (f" (x{magnify:g})" if magnify != 1 else ""))
    _legend(ax)
    return ax


def issues(ax, problems):
    """Problems written on the picture (red), each with its geometry when it has one.

    ``problems``: items with ``message`` and optionally ``points`` ([[x, y], ...], drawn as a red line
    or marker).
    """
    for k, p in enumerate(problems):
        pts = getattr(p, "points", None)
        if pts:
            a = np.asarray(pts, float).reshape(-1, 2)
            ax.plot(a[:, 0], a[:, 1], "x-" if len(a) > 1 else "X", color=ISSUE_COLOUR, lw=3, ms=12, mew=3)
        ax.text(0.01, 0.99 - 0.07 * k, "\u26a0 " + _wrap(p.message), transform=ax.transAxes, va="top",
                ha="left", fontsize=8, color="w", bbox={"fc": ISSUE_COLOUR, "ec": "none", "alpha": 0.85})
    return ax


def _wrap(text: str, n: int = 120) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, n)[:3])


def _legend(ax):
    h, _ = ax.get_legend_handles_labels()
    if h:
        leg = ax.legend(loc="lower left", fontsize=7, framealpha=0.7)
        leg.set_zorder(10)
