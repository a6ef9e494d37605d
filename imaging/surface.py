"""Automatic free-surface and repose-angle detection from a heap image.

The packed particles of the heap give the image a strong texture (edges of
beads, highlights, gaps) while the empty cell above the free surface is smooth
(glass and background, only camera noise).  The detector

1. maps the texture: the gradient magnitude (Sobel) smoothed with a Gaussian a
   little wider than the gaps between beads;
2. splits textured from smooth with Otsu's threshold and keeps the largest
   connected textured region (the heap);
3. takes in every image column the first row of the heap (sub-pixel: where the
   texture crosses the threshold);
4. fits one straight line to those edge points robustly (RANSAC, then least
   squares on the inliers), so that the feed zone, the wall or a stray bead
   do not tilt it, and takes the longest run of columns that follow the line as
   the surface's extent (upstream end first).

The repose angle is the line's inclination, alpha = atan(dy/dx) (> 0: the
surface falls to the right, as the heap is fed on the left).  The edge follows
the tops of the uppermost beads, so the detected line lies parallel to, and
about a bead radius above, a surface drawn through their centres.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from scipy.ndimage import median_filter

from heapseg.errors import InputError
from heapseg.geometry import Surface

from .io import as_grey

__all__ = ["MIN_SURFACE_CONTRAST", "detect_free_surface", "surface_edge"]

#: the heap below the surface must be this many times as textured as the empty cell above it
#: (a heap image: about 15; pure noise, where "above" and "below" are alike: about 1)
MIN_SURFACE_CONTRAST = 3.0


def _texture(g: np.ndarray, sigma: float) -> np.ndarray:
    lo, hi = np.percentile(g, [0.5, 99.5])
    if not hi > lo:
        raise InputError("image: uniform grey, no particles to find a free surface in")
    g = ((g - lo) / (hi - lo)).astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy)
    k = int(2 * math.ceil(3 * sigma) + 1)
    return cv2.GaussianBlur(mag, (k, k), sigma).astype(np.float64)


def surface_edge(image, sigma: float | None = None, frac_level: float = 0.25):
    """Per-column top edge of the heap.

    Returns
    -------
    cols : ndarray
        Image columns where the heap was found.
    rows : ndarray
        Sub-pixel row of the heap's top edge in each of those columns.
    """
    g = as_grey(image).data
    rows, cols = g.shape
    if sigma is None:
        sigma = max(3.0, min(rows, cols) / 150.0)
    tex = _texture(g, sigma)
    t8 = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    thr8, _ = cv2.threshold(t8, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    otsu = tex.min() + (thr8 / 255.0) * (tex.max() - tex.min())
    # Otsu splits smooth background from textured heap; the heap's texture is broad (dark beads
    # on a dark background are faint), so the edge is placed a quarter of the way from the
    # background's typical texture to the heap's
    lo, hi = np.median(tex[tex <= otsu]), np.median(tex[tex > otsu])
    thr = lo + frac_level * (hi - lo)
    mask = (tex > thr).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=4)
    if n < 2:
        raise InputError("image: no particles found (no textured region) to detect a free surface")
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    heap = lab == big
    if stats[big, cv2.CC_STAT_AREA] < 0.02 * rows * cols:
        raise InputError("image: no heap found (the textured region is too small) to detect a free surface")
    has = heap.any(axis=0)
    first = np.argmax(heap, axis=0)
    cc = np.nonzero(has & (first > 0))[0]
    top = first[cc]
    # sub-pixel: linear interpolation of the texture's threshold crossing between rows top-1 and top
    t_above = tex[top - 1, cc]
    t_at = tex[top, cc]
    frac = np.clip((thr - t_above) / np.where(t_at > t_above, t_at - t_above, np.inf), 0.0, 1.0)
    return cc.astype(float), top - 1 + frac


def _ransac_line(x, y, tol, rng, n_iter=300):
    best, best_n = None, -1
    n = len(x)
    for _ in range(n_iter):
        i, j = rng.choice(n, 2, replace=False)
        if abs(x[j] - x[i]) < 0.05 * (x.max() - x.min()):
            continue
        m = (y[j] - y[i]) / (x[j] - x[i])
        b = y[i] - m * x[i]
        k = int(np.count_nonzero(np.abs(y - (m * x + b)) < tol))
        if k > best_n:
            best, best_n = (m, b), k
    return best


def _check_contrast(g: np.ndarray, surf: Surface, sigma: float) -> None:
    """Refuse a "surface" with as much texture above it as below it (noise, a picture without a heap)."""
    rows, cols = g.shape
    tex = _texture(g, sigma)
    yy, xx = np.mgrid[0:rows, 0:cols]
    inside = (xx >= surf.x0) & (xx <= surf.x1)
    y_line = surf.y0 + (xx - surf.x0) * (surf.y1 - surf.y0) / (surf.x1 - surf.x0)
    above = inside & (yy < y_line - 3 * sigma)
    below = inside & (yy > y_line + 3 * sigma)
    if above.sum() < 0.01 * rows * cols or below.sum() < 0.01 * rows * cols:
        raise InputError(f"image: no free surface: no smooth empty cell above the best line (angle "
                         f"{surf.alpha_deg:.2f} deg) and heap below it: noise or a picture without a heap?")
    ratio = float(np.median(tex[below]) / max(float(np.median(tex[above])), 1e-12))
    if ratio < MIN_SURFACE_CONTRAST:
        raise InputError(f"image: no free surface: the image is as textured above the best line (angle "
                         f"{surf.alpha_deg:.2f} deg) as below it ({ratio:.2g} times, a heap gives >= "
                         f"{MIN_SURFACE_CONTRAST:g}): noise or a picture without a heap?")


def detect_free_surface(image, *, sigma: float | None = None, tol: float | None = None, seed: int = 0):
    """Find the free surface and the repose angle in a heap image.

    Parameters
    ----------
    image : array, path or GreyImage
        A still of the heap (bed and empty cell above it).
    sigma : float, optional
        Smoothing of the texture map in pixels (default ``max(3, min(shape)/150)``).
    tol : float, optional
        Inlier distance of edge points from the line, pixels (default ``3 sigma``).
    seed : int
        Seed of the RANSAC sampler (the result is deterministic).

    Returns
    -------
    surface : heapseg.geometry.Surface
        The surface line between the ends of its extent, upstream point first.
    alpha_deg : float
        The repose angle in degrees.
    """
    g = as_grey(image)
    rows, cols = g.data.shape
    if sigma is None:
        sigma = max(3.0, min(rows, cols) / 150.0)
    x, y = surface_edge(g, sigma)
    if len(x) < max(10, 0.1 * cols):
        raise InputError("image: the heap's top edge was found in too few columns to fit a free surface")
    tol = 3.0 * sigma if tol is None else float(tol)
    rng = np.random.default_rng(seed)
    line = _ransac_line(x, y, tol, rng)
    if line is None:
        raise InputError("image: could not fit a straight free surface")
    m, b = line
    inl = np.abs(y - (m * x + b)) < tol
    for _ in range(3):                                   # refine on the inliers
        m, b = np.polyfit(x[inl], y[inl], 1)
        inl = np.abs(y - (m * x + b)) < tol
    # extent: the longest run of columns whose running-median residual stays within tol
    # (single columns dip into holes between the top beads; the median ignores them)
    r = y - (m * x + b)
    win = max(15, int(0.02 * cols) | 1)
    rm = median_filter(r, size=win, mode="nearest")
    ok = np.abs(rm) < tol
    breaks = np.nonzero(~ok | np.concatenate([[False], np.diff(x) > win]))[0]
    bounds = np.concatenate([[-1], breaks, [len(x)]])
    k = int(np.argmax(np.diff(bounds)))
    i0, i1 = bounds[k] + 1, bounds[k + 1] - 1
    if i1 <= i0:
        raise InputError("image: could not find a straight free surface")
    xa, xb = float(x[i0]), float(x[i1])
    if xb - xa < 0.1 * cols:
        raise InputError("image: the detected free surface is too short")
    sel = np.zeros(len(x), bool)
    sel[i0:i1 + 1] = True
    for _ in range(3):                                   # final fit: robust to holes in the top layer
        m, b = np.polyfit(x[sel], y[sel], 1)
        r = y - (m * x + b)
        mad = 1.4826 * np.median(np.abs(r[i0:i1 + 1] - np.median(r[i0:i1 + 1])))
        sel[:] = False
        sel[i0:i1 + 1] = np.abs(r[i0:i1 + 1] - np.median(r[i0:i1 + 1])) < max(2.5 * mad, 1.0)
    surf = Surface(xa, float(m * xa + b), xb, float(m * xb + b))
    _check_contrast(g.data, surf, sigma)
    if surf.alpha_deg <= 0:
        raise InputError(f"image: the detected surface does not fall to the right (angle {surf.alpha_deg:.2f} deg); "
                         f"the heap must be fed on the left")
    return surf, surf.alpha_deg
