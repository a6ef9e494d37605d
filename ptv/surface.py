"""The flowing-layer frame: the free surface, found or given, followed as it rises.

The surface is a straight line through two image points, upstream first
(``heapseg.geometry.Surface``).  Automatic detection (:func:`surface_from_positions`)
fits a line to the *top envelope* of the particle centres (the highest centre
in each streamwise strip two diameters wide, robustly, over a few frames) and
moves it up by half a diameter so that it lies on the visible top of the beads.
The repose angle is that line's inclination.

While the heap fills, the surface rises: :func:`surface_offset` measures, in
one frame, how far the envelope lies above the reference surface (along its
normal); :func:`fit_rise` fits those offsets linearly in time, giving the
normal rise velocity ``v_r'`` (§2a: ``v_r' = v_r cos(alpha)``).  The kinematics
use the frame rising with the surface (the model's frame): ``xs`` along the
surface from the feed-zone edge *where it is now* (it slides along the surface at
``v_r sin(alpha)`` as the surface rises vertically), ``zs`` along its normal with
``zs = (p - P0).n - v_r' t`` (so a bed particle, at rest in the lab, moves at
``w = -v_r'`` and, once the slide is subtracted from the streamwise velocity, ``u = 0``).
"""

from __future__ import annotations

import math

import numpy as np

from heapseg.errors import InputError
from heapseg.geometry import Surface

__all__ = ["surface_offset", "surface_from_positions", "check_surface_in_frame", "fit_rise", "to_rising_frame",
           "slide_rate"]


def _envelope(x, y, surface: Surface, d: float, strip: float = 2.0):
    """Highest centre (largest zs) per streamwise strip of ``strip`` diameters."""
    xs, zs = surface.to_surface(x, y)
    if xs.size == 0:
        return np.zeros(0), np.zeros(0)
    b = np.floor(xs / (strip * d)).astype(int)
    order = np.lexsort((-zs, b))
    b_s = b[order]
    first = np.r_[True, b_s[1:] != b_s[:-1]]
    top = order[first]
    return xs[top], zs[top]


def surface_offset(x, y, surface: Surface, d: float, top_offset: float | None = None) -> float:
    """Median height of the top envelope above ``surface``, along its normal.

    Parameters
    ----------
    x, y : array_like
        Bead centres in one frame, pixels.
    surface : heapseg.geometry.Surface
        The reference free surface.
    d : float
        Bead diameter, pixels (the envelope takes the highest centre per strip of
        two diameters).
    top_offset : float, optional
        Added to the median (default ``d / 2``): centres of the topmost beads lie
        that far below the visible top.

    Returns
    -------
    offset : float
        Pixels along the surface normal (positive: above ``surface``); NaN when
        fewer than 3 strips within the surface's extent hold beads.
    """
    top_offset = 0.5 * d if top_offset is None else top_offset
    xs, zs = _envelope(np.asarray(x, float), np.asarray(y, float), surface, d)
    keep = (xs >= 0) & (xs <= surface.length)
    if keep.sum() < 3:
        return float("nan")
    return float(np.median(zs[keep]) + top_offset)


def surface_from_positions(frames_xy: list[np.ndarray], shape, d: float, top_offset: float | None = None) -> Surface:
    """Fit the free surface to the top envelope of located particles.

    Parameters
    ----------
    frames_xy : list of (n, 2) arrays
        Particle centres (x, y) in a few frames.
    shape : (rows, cols)
        Frame shape.
    d : float
        Particle diameter, pixels.

    Returns
    -------
    Surface through the visible top of the material, spanning the columns where
    particles were found (upstream first).
    """
    top_offset = 0.5 * d if top_offset is None else top_offset
    pts = np.concatenate([np.asarray(f, float).reshape(-1, 2) for f in frames_xy]) if frames_xy else np.zeros((0, 2))
    if len(pts) < 20:
        raise InputError("--surface auto: too few particles found to detect the free surface")
    # top envelope in image columns (y down: the smallest y per column strip), per frame
    ex, ey = [], []
    for f in frames_xy:
        f = np.asarray(f, float).reshape(-1, 2)
        if len(f) == 0:
            continue
        b = np.floor(f[:, 0] / (2 * d)).astype(int)
        order = np.lexsort((f[:, 1], b))
        first = np.r_[True, b[order][1:] != b[order][:-1]]
        ex.append(f[order[first], 0])
        ey.append(f[order[first], 1])
    ex, ey = np.concatenate(ex), np.concatenate(ey)
    # robust line fit: least squares, then refit on points within 1 d (iterated)
    keep = np.ones(ex.size, bool)
    for _ in range(6):
        if keep.sum() < 5:
            raise InputError("--surface auto: cannot fit a straight free surface to the particles")
        A = np.c_[ex[keep], np.ones(keep.sum())]
        (m, c), *_ = np.linalg.lstsq(A, ey[keep], rcond=None)
        res = ey - (m * ex + c)
        mad = np.median(np.abs(res[keep])) * 1.4826 + 1e-9
        keep = np.abs(res) < max(3 * mad, 0.3 * d)
    if m <= 0:
        raise InputError("--surface auto: the detected free surface does not fall to the right "
                         "(the heap must be fed on the left)")
    x0, x1 = float(ex[keep].min()), float(ex[keep].max())
    alpha = math.atan(m)
    # move up along the normal by top_offset: the visible top of the beads
    dy = -top_offset / math.cos(alpha)
    s = Surface(x0, m * x0 + c + dy, x1, m * x1 + c + dy)
    check_surface_in_frame(s, shape)
    return s


def check_surface_in_frame(surface: Surface, shape) -> None:
    """Raise InputError unless both surface points lie inside the frame.

    Parameters
    ----------
    surface : heapseg.geometry.Surface
        The free surface, upstream point first.
    shape : (int, int)
        Frame shape ``(rows, cols)``.

    Raises
    ------
    heapseg.errors.InputError
        If the upstream or the downstream point lies outside the frame.
    """
    rows, cols = shape
    for name, (x, y) in (("upstream", (surface.x0, surface.y0)), ("downstream", (surface.x1, surface.y1))):
        if not (-0.5 <= x <= cols - 0.5 and -0.5 <= y <= rows - 0.5):
            raise InputError(f"--surface: the {name} point ({x:g}, {y:g}) lies outside the "
                             f"{cols}x{rows} frame")


def fit_rise(frames, offsets) -> tuple[float, float, float]:
    """Linear fit of surface offsets against frame number: the normal rise velocity.

    Robust: three passes of least squares, each dropping residuals beyond 4 MAD.
    The slope is ``v_r' = v_r cos(alpha)`` of §2a, in pixels per frame.

    Parameters
    ----------
    frames : array_like
        Frame numbers.
    offsets : array_like
        Surface offsets (:func:`surface_offset`) in those frames, pixels along the
        normal; NaN entries are ignored.

    Returns
    -------
    rise : float
        ``v_r'``, pixels per frame (NaN with fewer than 3 finite offsets).
    stderr : float
        Its standard error (NaN likewise).
    offset0 : float
        Fitted offset at frame 0 (the median offset when no fit is possible).

    Examples
    --------
    >>> v, se, c = fit_rise([0, 10, 20, 30], [1.0, 2.0, 3.0, 4.0])
    >>> round(v, 6), round(c, 6)
    (0.1, 1.0)
    """
    t = np.asarray(frames, float)
    o = np.asarray(offsets, float)
    ok = np.isfinite(o)
    t, o = t[ok], o[ok]
    if t.size < 3 or np.ptp(t) == 0:
        return float("nan"), float("nan"), float(np.nanmedian(o)) if o.size else 0.0
    # robust: two passes, dropping residuals beyond 3 MAD
    keep = np.ones(t.size, bool)
    for _ in range(3):
        A = np.c_[t[keep], np.ones(keep.sum())]
        (v, c), *_ = np.linalg.lstsq(A, o[keep], rcond=None)
        res = o - (v * t + c)
        mad = np.median(np.abs(res[keep])) * 1.4826 + 1e-9
        keep = np.abs(res) < 4 * mad
    n = keep.sum()
    res = o[keep] - (v * t[keep] + c)
    se = math.sqrt(np.sum(res ** 2) / max(n - 2, 1) / max(np.sum((t[keep] - t[keep].mean()) ** 2), 1e-12))
    return float(v), float(se), float(c)


def to_rising_frame(x, y, frame, surface: Surface, rise_px_per_frame: float, offset0: float = 0.0):
    """Image positions -> rising surface frame ``(xs, zs)``, pixels.

    ``zs = (p - P0).n - h``, ``h = offset0 + v_r' frame`` the rise normal to the surface at
    that frame; ``xs = (p - P0).t + h tan(alpha)``: the surface rises *vertically* (a bounded
    heap: its ends stay in the same columns), so the feed-zone edge, x = 0, slides down along
    the surface by ``v_r sin(alpha) = v_r' tan(alpha)`` per frame and x is measured from
    where it is now.  A point fixed in the lab (the bed) therefore has ``dxs/dt = v_r'
    tan(alpha)``: the kinematics subtract that slide from the streamwise velocity
    (``kinematics.FieldAccumulator``, ``x_drift``), so bed grains are still.

    Parameters
    ----------
    x, y : array_like
        Image positions, pixels.
    frame : array_like or int
        Frame number of each position.
    surface : heapseg.geometry.Surface
        The reference free surface (at frame 0 with ``offset0 = 0``).
    rise_px_per_frame : float
        ``v_r'`` (:func:`fit_rise`); NaN is taken as 0 (no rise).
    offset0 : float
        Surface offset at frame 0, pixels along the normal.

    Returns
    -------
    xs, zs : ndarray
        Along the surface from the current feed-zone edge, and along its normal
        (negative: into the heap), pixels.
    """
    xs, zs = surface.to_surface(x, y)
    v = 0.0 if not math.isfinite(rise_px_per_frame) else rise_px_per_frame
    h = offset0 + v * np.asarray(frame, float)
    return xs + h * math.tan(surface.alpha), zs - h


def slide_rate(rise_normal: float, surface: Surface) -> float:
    """Slide of the feed-zone edge along the surface: ``v_r sin(alpha) = v_r' tan(alpha)``.

    Parameters
    ----------
    rise_normal : float
        ``v_r'``, the rise normal to the surface (:func:`fit_rise`), pixels per frame.
    surface : heapseg.geometry.Surface
        The free surface (its inclination ``alpha``).

    Returns
    -------
    rate : float
        Pixels per frame along the surface; 0 when ``rise_normal`` is not finite.

    Examples
    --------
    >>> from heapseg.geometry import Surface
    >>> round(slide_rate(0.2, Surface(0.0, 0.0, 100.0, 100.0)), 6)  # alpha = 45 degrees
    0.2
    """
    return float(rise_normal) * math.tan(surface.alpha) if math.isfinite(rise_normal) else 0.0
