"""The deposit box: from four corners or from the free surface, validated against the image.

The box (the paper's Figure 2a, white) lies in the fixed bed under the flowing
layer.  Its corners are listed upstream-top, downstream-top, downstream-bottom,
upstream-bottom (``docs/conventions.md``); the top and bottom edges are
parallel to the free surface and the two side edges are vertical, so that each
image column inside it holds material deposited at one streamwise position
(§2b).  The upstream edge is x = 0, the downstream edge x = 1.
"""

from __future__ import annotations

import math

import numpy as np

from heapseg.errors import InputError
from heapseg.geometry import Surface, box_below_surface

__all__ = ["box_from_corners", "box_from_surface", "check_box_in_image", "box_alpha_deg"]

#: how far (pixels) the side edges may lean or the box depart from a parallelogram
TOL_PX = 1.0
#: smallest box side, pixels
MIN_SIDE_PX = 2.0


def box_from_corners(corners) -> np.ndarray:
    """Validate four corners (UT, DT, DB, UB) and return them as a (4, 2) float array.

    Raises
    ------
    InputError
        If there are not 8 finite numbers, the side edges are not vertical, the
        shape is not a parallelogram, the corners are out of order, or the box
        is degenerate (narrower or lower than 2 px).
    """
    try:
        b = np.asarray(corners, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"--box: expected 8 numbers X0,Y0,...,X3,Y3, got {corners!r}") from None
    if b.size != 8:
        raise InputError(f"--box: expected 8 numbers (4 corners), got {b.size}")
    if not np.all(np.isfinite(b)):
        raise InputError("--box: corners must be finite")
    b = b.reshape(4, 2)
    ut, dt, db, ub = b
    if abs(ut[0] - ub[0]) > TOL_PX or abs(dt[0] - db[0]) > TOL_PX:
        raise InputError(
            f"--box: the side edges must be vertical (upstream x {ut[0]:g} vs {ub[0]:g}, downstream x "
            f"{dt[0]:g} vs {db[0]:g}); corners go upstream-top, downstream-top, downstream-bottom, upstream-bottom")
    if dt[0] - ut[0] < MIN_SIDE_PX:
        raise InputError(f"--box: degenerate or reversed box, the downstream edge (x={dt[0]:g}) must lie at least "
                         f"{MIN_SIDE_PX:g} px right of the upstream edge (x={ut[0]:g})")
    h_up, h_down = ub[1] - ut[1], db[1] - dt[1]
    if min(h_up, h_down) < MIN_SIDE_PX:
        raise InputError(f"--box: degenerate or upside-down box, the bottom corners must lie at least "
                         f"{MIN_SIDE_PX:g} px below the top ones (heights {h_up:g}, {h_down:g} px)")
    if abs(h_up - h_down) > TOL_PX:
        raise InputError(f"--box: top and bottom edges are not parallel (side heights {h_up:g} and {h_down:g} px)")
    # make it an exact parallelogram with exactly vertical sides (mean of the given values)
    xa, xb = 0.5 * (ut[0] + ub[0]), 0.5 * (dt[0] + db[0])
    h = 0.5 * (h_up + h_down)
    ya, yb = ut[1], dt[1]
    return np.array([[xa, ya], [xb, yb], [xb, yb + h], [xa, ya + h]])


def box_from_surface(surface: Surface, below, height, columns=None) -> np.ndarray:
    """Box whose top edge lies ``below`` px under the surface, ``height`` px high (vertical).

    ``columns`` = (xa, xb) gives the image columns of the upstream and downstream
    edges, by default the surface's own extent.
    """
    if below is None or height is None:
        raise InputError("a box from the surface needs both --below and --height (pixels)")
    return box_below_surface(surface, float(below), float(height), columns)


def check_box_in_image(box, shape, what: str = "--box") -> None:
    """Raise InputError unless the box lies inside an image of ``shape`` (rows, cols).

    Pixel centres are integers, so the image covers [-0.5, cols-0.5] x [-0.5, rows-0.5].
    """
    rows, cols = shape[:2]
    box = np.asarray(box, dtype=float)
    lo = -0.5 - 1e-9
    bad = ((box[:, 0] < lo) | (box[:, 0] > cols - 0.5 + 1e-9) |
           (box[:, 1] < lo) | (box[:, 1] > rows - 0.5 + 1e-9))
    if np.any(bad):
        k = int(np.argmax(bad))
        names = ["upstream-top", "downstream-top", "downstream-bottom", "upstream-bottom"]
        raise InputError(f"{what}: the {names[k]} corner ({box[k, 0]:.1f}, {box[k, 1]:.1f}) lies outside the "
                         f"{cols}x{rows} px image")


def box_alpha_deg(box) -> float:
    """Inclination of the box's top edge (the surface angle), degrees."""
    box = np.asarray(box, dtype=float)
    return math.degrees(math.atan2(box[1, 1] - box[0, 1], box[1, 0] - box[0, 0]))
