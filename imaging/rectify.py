"""Rectification: one affine map from the deposit box to a rectangle (the paper's Figure 2c).

The box is "rotated by the repose angle and sheared into a rectangular domain so
that each column of the image has the same streamwise coordinate" (§2b).  With
vertical side edges the map is a pure vertical shear plus scaling; it is
computed from three corners with ``cv2.getAffineTransform`` and applied with
``cv2.warpAffine``.

Sampling.  The rectified strip has at least the native resolution of the box
(``oversample`` rectified samples per image pixel, 2 by default) and is
sampled with bilinear interpolation (``INTER_LINEAR``; ``INTER_AREA`` is not
defined for warps).  With at least two samples per pixel the mean of a
rectified column is, to within a fraction of a percent, the area mean of the
bilinear image over that column band, so a box edge at a fractional column is
handled to sub-pixel accuracy.

Pixel convention (``docs/conventions.md``): pixel centres at integers, so the
rectangle of ``width x height`` samples covers [-0.5, width-0.5] x [-0.5, height-0.5];
the box's upstream-top corner maps to (-0.5, -0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from heapseg.errors import InputError

__all__ = ["Rectifier", "box_rectifier"]

#: largest rectified strip, samples (guards against absurd --oversample / box sizes)
MAX_SAMPLES = 40_000_000


@dataclass(frozen=True)
class Rectifier:
    """The affine map of a deposit box onto a ``width x height`` rectangle.

    Attributes
    ----------
    box : ndarray (4, 2)
        Box corners UT, DT, DB, UB in image pixels.
    width, height : int
        Size of the rectified strip in samples.
    matrix : ndarray (2, 3)
        Image -> strip affine map ``[u, v] = M @ [x, y, 1]``.
    inverse : ndarray (2, 3)
        Strip -> image map.
    """

    box: np.ndarray
    width: int
    height: int
    matrix: np.ndarray
    inverse: np.ndarray

    @property
    def samples_per_px(self) -> tuple[float, float]:
        """Rectified samples per image pixel along x and (vertically) along y."""
        bw = self.box[1, 0] - self.box[0, 0]
        bh = self.box[3, 1] - self.box[0, 1]
        return self.width / bw, self.height / bh

    def warp(self, image: np.ndarray) -> np.ndarray:
        """Rectify a grey image (float64 result, ``height x width``)."""
        src = np.ascontiguousarray(image, dtype=np.float32)
        out = cv2.warpAffine(src, self.matrix, (self.width, self.height),
                             flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.astype(np.float64)

    def to_image(self, u, v):
        """Strip coordinates (samples) -> image ``(x, y)`` pixels."""
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        m = self.inverse
        return m[0, 0] * u + m[0, 1] * v + m[0, 2], m[1, 0] * u + m[1, 1] * v + m[1, 2]

    def to_strip(self, x, y):
        """Image ``(x, y)`` pixels -> strip coordinates (samples)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        m = self.matrix
        return m[0, 0] * x + m[0, 1] * y + m[0, 2], m[1, 0] * x + m[1, 1] * y + m[1, 2]


def box_rectifier(box, oversample: float = 2.0, width: int | None = None, height: int | None = None) -> Rectifier:
    """Affine map of ``box`` (UT, DT, DB, UB) onto a rectangle.

    Parameters
    ----------
    box : array_like (4, 2)
        Validated box corners.
    oversample : float
        Rectified samples per image pixel in each direction when ``width`` /
        ``height`` are not given (>= 1: at least the native resolution).
    width, height : int, optional
        Explicit strip size in samples.
    """
    box = np.asarray(box, dtype=float)
    if not (math.isfinite(oversample) and oversample >= 1):
        raise InputError(f"oversample must be >= 1 (samples per pixel), got {oversample}")
    bw = box[1, 0] - box[0, 0]
    bh = box[3, 1] - box[0, 1]
    w = int(width) if width is not None else max(2, int(math.ceil(bw * oversample - 1e-9)))
    h = int(height) if height is not None else max(2, int(math.ceil(bh * oversample - 1e-9)))
    if w < 1 or h < 1 or w * h > MAX_SAMPLES:
        raise InputError(f"rectified strip of {w}x{h} samples is impossible or too large (at most "
                         f"{MAX_SAMPLES:,} samples: {oversample:g} samples per pixel of a {bw:.0f}x{bh:.0f} px box)")
    src = np.float32([box[0], box[1], box[3]])          # UT, DT, UB
    dst = np.float32([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5]])
    matrix = np.asarray(cv2.getAffineTransform(src, dst), dtype=float)   # float32 corners: ~1e-5 px
    inverse = cv2.invertAffineTransform(matrix)
    return Rectifier(box=box, width=w, height=h, matrix=matrix, inverse=np.asarray(inverse, dtype=float))

