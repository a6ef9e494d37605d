"""Appearance features of located beads, the input of every species classifier.

:func:`features_at` samples each bead's grey levels on a polar grid scaled to its
diameter and reduces them to :data:`FEATURE_NAMES` (radial profile, rim, highlights,
spread, texture, asymmetry) on the image's full scale; :func:`features_shifted` measures
them again at small offsets (:data:`SHIFTS`), for classifiers robust to locating error.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from heapseg.errors import InputError, check_positive

__all__ = ["FEATURE_NAMES", "features_at", "SHIFTS", "features_shifted"]


#: The appearance features of :func:`features_at`, in column order.
FEATURE_NAMES = ("centre", "ring1", "ring2", "rim", "p95", "max", "p10", "std", "texture", "asym")


# polar sampling grid, radii in units of R (bead radius)
_RADII = np.array([0.0, 0.12, 0.24, 0.36, 0.48, 0.60, 0.72, 0.84, 0.96, 1.05])


_N_ANG = 16


_RINGS = ((0.0, 0.30), (0.30, 0.60), (0.60, 0.90), (0.90, 1.10))  # centre, ring1, ring2, rim


_INNER = 0.85  # highlight / texture / marks are measured inside this radius


def _full_scale(img: np.ndarray) -> float:
    if img.dtype == np.uint8:
        return 255.0
    if img.dtype == np.uint16:
        return 65535.0
    return 1.0


def features_at(frame: np.ndarray, x, y, diameter_px: float) -> np.ndarray:
    """Appearance features of beads at ``(x, y)`` in a grey frame.

    Parameters
    ----------
    frame : ndarray
        2D grey frame (uint8, uint16: scaled to 0..1 by the dtype's full scale; float as is).
    x, y : array_like
        Bead centres, pixels (pixel centres at integers, docs/conventions.md).
    diameter_px : float
        Bead diameter, pixels.

    Returns
    -------
    ndarray, shape (n, len(FEATURE_NAMES))
        Columns :data:`FEATURE_NAMES`.  Samples beyond the frame edge are the edge's (clamped).
    """
    img = np.asarray(frame)
    if img.ndim != 2:
        raise InputError(f"frame must be a 2D grey image, got shape {img.shape}")
    rad = 0.5 * check_positive(diameter_px, "diameter_px")
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    if x.shape != y.shape:
        raise InputError(f"x and y must have the same length, got {x.size} and {y.size}")
    n = x.size
    if n == 0:
        return np.zeros((0, len(FEATURE_NAMES)))
    g = _grid(rad)
    f = img.astype(np.float32) * np.float32(1.0 / _full_scale(img))
    out = np.empty((n, len(FEATURE_NAMES)))
    x32, y32 = x.astype(np.float32)[:, None], y.astype(np.float32)[:, None]
    ni, nr = g.n_inner, g.prof_inner.shape[1]
    for i in range(0, n, _CHUNK):  # cv2.remap maps must have < 32767 rows; chunks bound memory
        s = cv2.remap(f, x32[i:i + _CHUNK] + g.dx, y32[i:i + _CHUNK] + g.dy, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)              # (m, K), samples ordered by radius
        o = out[i:i + _CHUNK]
        lin = s @ g.weights          # ring means, inner mean, radial profile, cos / sin harmonics
        o[:, 0:4] = lin[:, 0:4]                                     # centre, ring1, ring2, rim
        si = s[:, :ni]                                              # inside 0.85 R (a prefix)
        # 10th / 95th percentiles (linear interpolation, as numpy.percentile); a full sort of
        # the rows gives the same order statistics as np.partition(si, g.kth) and is ~10x
        # faster here (SIMD sort of short rows against one introselect per kth)
        part = np.sort(si, axis=1)
        o[:, 6] = part[:, g.kth[0]] + g.frac[0] * (part[:, g.kth[1]] - part[:, g.kth[0]])
        o[:, 4] = part[:, g.kth[2]] + g.frac[1] * (part[:, g.kth[3]] - part[:, g.kth[2]])
        o[:, 5] = si.max(axis=1)
        m1 = lin[:, 4:5]
        dev = si - m1                                               # (centred: no cancellation)
        var = np.einsum("ij,ij->i", dev, dev).astype(np.float64) / ni
        o[:, 7] = np.sqrt(var)
        # texture: what the radial profile (the mean at each radius) does not explain; the
        # residuals of one radius sum to zero, so their mean square is var - var_r(prof_r)
        dp = (lin[:, 5:5 + nr] - m1).astype(np.float64)
        o[:, 8] = np.sqrt(np.maximum(var - np.einsum("ij,ij->i", dp, dp) / nr, 0.0))
        # asymmetry: amplitude of the first angular harmonic in 0.3-0.85 R
        o[:, 9] = np.hypot(lin[:, 5 + nr], lin[:, 6 + nr])
    return out


_CHUNK = 30000


@dataclass(frozen=True)
class _Grid:
    dx: np.ndarray          # (1, K) sample offsets, px (float32)
    dy: np.ndarray
    weights: np.ndarray     # (K, 4 + 1 + n_radii_inside + 2): the linear features
    n_inner: int
    kth: tuple
    frac: tuple
    prof_inner: np.ndarray


@functools.lru_cache(maxsize=32)
def _grid(rad: float) -> _Grid:
    """The polar sampling grid of :func:`features_at` for bead radius ``rad`` and the weight
    matrices that turn its samples into features (samples ordered by radius, then angle)."""
    ang = (np.arange(_N_ANG) + 0.5) * (2 * np.pi / _N_ANG)
    ru = np.repeat(_RADII, _N_ANG)
    aa = np.tile(ang, _RADII.size)
    rings = np.zeros((ru.size, 4), np.float32)
    for k, (a, b) in enumerate(_RINGS):
        sel = (ru >= a) & (ru < b)
        rings[sel, k] = 1.0 / sel.sum()
    n_inner = int(np.sum(ru <= _INNER))
    assert np.all(ru[:n_inner] <= _INNER)
    pos = [0.10 * (n_inner - 1), 0.95 * (n_inner - 1)]
    kth = (int(math.floor(pos[0])), min(int(math.floor(pos[0])) + 1, n_inner - 1),
           int(math.floor(pos[1])), min(int(math.floor(pos[1])) + 1, n_inner - 1))
    frac = (pos[0] - math.floor(pos[0]), pos[1] - math.floor(pos[1]))
    nr = n_inner // _N_ANG
    prof = np.zeros((n_inner, nr))
    for r in range(nr):
        prof[r * _N_ANG:(r + 1) * _N_ANG, r] = 1.0 / _N_ANG
    mid = ((ru >= 0.3) & (ru <= _INNER))[:n_inner]
    cos_mid = np.where(mid, np.cos(aa[:n_inner]), 0.0) / mid.sum()
    sin_mid = np.where(mid, np.sin(aa[:n_inner]), 0.0) / mid.sum()
    inner = np.zeros(ru.size)
    inner[:n_inner] = 1.0 / n_inner
    pad = np.zeros((ru.size - n_inner, 1))
    w = np.column_stack([rings, inner, np.vstack([prof, np.zeros((ru.size - n_inner, nr))]),
                         np.r_[cos_mid, pad[:, 0]], np.r_[sin_mid, pad[:, 0]]]).astype(np.float32)
    return _Grid((ru * rad * np.cos(aa))[None, :].astype(np.float32), (ru * rad * np.sin(aa))[None, :].astype(np.float32),
                 w, n_inner, kth, frac, prof)


#: Offsets (units of the diameter) at which :func:`features_shifted` measures each bead: the
#: located position and eight around it at 0.15 d and at 0.3 d.  A locator puts a bead's
#: centre off by up to ~0.3 d next to a brighter neighbour (a steel bead beside glass); the
#: classifier scores each class at its best-fitting offset.
SHIFTS = ((0.0, 0.0),) + tuple((r * math.cos(a), r * math.sin(a))
                               for r in (0.1, 0.2) for a in np.arange(8) * (math.pi / 4))


def features_shifted(frame: np.ndarray, x, y, diameter_px: float, shifts=SHIFTS) -> np.ndarray:
    """:func:`features_at` at each position moved by each of ``shifts``.

    Parameters
    ----------
    frame : ndarray
        Grey image.
    x, y : array_like
        Bead centres, pixels.
    diameter_px : float
        Bead diameter, pixels.
    shifts : sequence of (float, float)
        Offsets in units of the diameter (:data:`SHIFTS`: the centre and 16 points
        0.1 and 0.2 d away).

    Returns
    -------
    features : ndarray, shape (n, len(shifts), len(FEATURE_NAMES))
        The features at every shifted position.
    """
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    sh = np.asarray(shifts, float).reshape(-1, 2) * float(diameter_px)
    f = features_at(frame, (x[:, None] + sh[:, 0]).ravel(), (y[:, None] + sh[:, 1]).ravel(), diameter_px)
    return f.reshape(x.size, len(sh), len(FEATURE_NAMES))


