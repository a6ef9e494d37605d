"""The free-surface frame of a heap image (a leaf utility shared by all packages).

Conventions (see ``docs/conventions.md``): image pixels ``(x, y)`` with y down,
the surface given by two points upstream first, streamwise ``xs`` along the
surface from the upstream point and ``zs`` along the upward normal, z = 0 on the
surface and z < 0 inside the heap.  The deposit box has two edges parallel to
the surface and two vertical edges; its corners are listed upstream-top,
downstream-top, downstream-bottom, upstream-bottom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["Surface", "box_below_surface", "box_x_norm"]


@dataclass(frozen=True)
class Surface:
    """A straight free surface through two image points, upstream first.

    Parameters
    ----------
    x0, y0 : float
        Upstream point (the feed-zone edge, streamwise x = 0), pixels.
    x1, y1 : float
        Downstream point (the end of the flowing layer, x = L), pixels.
    """

    x0: float
    y0: float
    x1: float
    y1: float

    def __post_init__(self):
        vals = (self.x0, self.y0, self.x1, self.y1)
        if not all(math.isfinite(float(v)) for v in vals):
            raise InputError(f"surface points must be finite, got {vals}")
        if self.x1 <= self.x0:
            raise InputError(
                f"surface: the downstream point must lie right of the upstream one "
                f"(got x0={self.x0:g}, x1={self.x1:g}); give the upstream point first")

    @classmethod
    def from_points(cls, points) -> "Surface":
        """From ``[[x0, y0], [x1, y1]]`` or ``[x0, y0, x1, y1]``."""
        p = np.asarray(points, dtype=float).ravel()
        if p.size != 4:
            raise InputError(f"surface needs two points (4 numbers), got {p.size}")
        return cls(*map(float, p))

    @property
    def points(self) -> list[list[float]]:
        return [[self.x0, self.y0], [self.x1, self.y1]]

    @property
    def alpha(self) -> float:
        """Inclination in radians (positive: surface falls to the right)."""
        return math.atan2(self.y1 - self.y0, self.x1 - self.x0)

    @property
    def alpha_deg(self) -> float:
        return math.degrees(self.alpha)

    @property
    def length(self) -> float:
        """L in pixels, measured along the surface."""
        return math.hypot(self.x1 - self.x0, self.y1 - self.y0)

    @property
    def tangent(self) -> np.ndarray:
        a = self.alpha
        return np.array([math.cos(a), math.sin(a)])

    @property
    def normal(self) -> np.ndarray:
        """Upward unit normal in image coordinates (y down)."""
        a = self.alpha
        return np.array([math.sin(a), -math.cos(a)])

    def to_surface(self, x, y):
        """Image ``(x, y)`` -> surface frame ``(xs, zs)`` in pixels."""
        dx = np.asarray(x, dtype=float) - self.x0
        dy = np.asarray(y, dtype=float) - self.y0
        t, n = self.tangent, self.normal
        return dx * t[0] + dy * t[1], dx * n[0] + dy * n[1]

    def to_image(self, xs, zs):
        """Surface frame ``(xs, zs)`` (pixels) -> image ``(x, y)``."""
        xs = np.asarray(xs, dtype=float)
        zs = np.asarray(zs, dtype=float)
        t, n = self.tangent, self.normal
        return self.x0 + xs * t[0] + zs * n[0], self.y0 + xs * t[1] + zs * n[1]

    def y_at(self, x):
        """Image row of the surface at image column(s) ``x``."""
        return self.y0 + (np.asarray(x, dtype=float) - self.x0) * math.tan(self.alpha)

    def shifted(self, dy: float) -> "Surface":
        """The same surface moved vertically by ``dy`` pixels (negative: up)."""
        return Surface(self.x0, self.y0 + dy, self.x1, self.y1 + dy)


def box_below_surface(surface: Surface, below: float, height: float, columns=None) -> np.ndarray:
    """Deposit box under the surface: corners (4, 2), order UT, DT, DB, UB.

    Parameters
    ----------
    surface : Surface
        The free surface.
    below : float
        Vertical distance (pixels) from the surface down to the box's top edge.
    height : float
        Vertical height (pixels) of the box.
    columns : (float, float), optional
        Image columns of the upstream and downstream edges; default the
        surface's own extent ``(x0, x1)``.

    Returns
    -------
    box : ndarray, shape (4, 2)
        Corners upstream-top, downstream-top, downstream-bottom, upstream-bottom,
        ``(x, y)`` image pixels; the sides are vertical.

    Raises
    ------
    InputError
        If ``below < 0``, ``height <= 0`` or the columns do not increase downstream.

    Examples
    --------
    >>> box_below_surface(Surface(0.0, 0.0, 100.0, 50.0), below=10.0, height=20.0).round(6).tolist()
    [[0.0, 10.0], [100.0, 60.0], [100.0, 80.0], [0.0, 30.0]]
    """
    if not (math.isfinite(below) and below >= 0):
        raise InputError(f"--below must be >= 0 pixels, got {below}")
    if not (math.isfinite(height) and height > 0):
        raise InputError(f"--height must be > 0 pixels, got {height}")
    xa, xb = (surface.x0, surface.x1) if columns is None else map(float, columns)
    if not xb > xa:
        raise InputError(f"box columns must increase downstream, got {xa:g}, {xb:g}")
    ya, yb = float(surface.y_at(xa)) + below, float(surface.y_at(xb)) + below
    return np.array([[xa, ya], [xb, yb], [xb, yb + height], [xa, ya + height]])


def box_x_norm(box, columns) -> np.ndarray:
    """Normalised streamwise coordinate of image column(s) in a vertical-sided box.

    Parameters
    ----------
    box : array_like, shape (4, 2)
        Box corners (:func:`box_below_surface`).
    columns : array_like
        Image columns.

    Returns
    -------
    x_norm : ndarray
        0 at the box's upstream side, 1 at its downstream side.

    Examples
    --------
    >>> box = box_below_surface(Surface(0.0, 0.0, 100.0, 50.0), 10.0, 20.0)
    >>> box_x_norm(box, [0.0, 25.0, 100.0]).tolist()
    [0.0, 0.25, 1.0]
    """
    box = np.asarray(box, dtype=float)
    xa, xb = box[0, 0], box[1, 0]
    return (np.asarray(columns, dtype=float) - xa) / (xb - xa)
