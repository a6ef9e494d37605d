"""Dense, nearly touching random packings of discs (the beads seen at the front plate).

The paper's Figure 2b shows beads packed edge to edge, mostly hexagonal with
defects; its DEM uses diameters spread by +-10 %.  :func:`pack_discs` makes
such a packing quickly and without a Python loop over particles:

1. a hexagonal lattice of spacing ``a = d_mean * (1 + gap) * sqrt(1 + spread**2 / 3)``
   (the rms diameter of the uniform spread, so the mean overlap is about zero),
   rotated by ``angle_deg``, filling the bounding box;
2. a random fraction ``vacancy`` of sites removed and every site jittered by up
   to ``jitter * d_mean``, which breaks the crystal into a glassy, defective one;
3. ``n_relax`` passes of pairwise overlap removal: each pair closer than
   ``(d_i + d_j) / 2 * (1 + gap)`` is pushed apart by half the overlap each
   (pairs from :class:`scipy.spatial.cKDTree`, displacements summed with
   :func:`numpy.bincount`), positions clipped to the box.

   The discs grow from 85 % to full size over the first 60 % of the passes,
   a short Lubachevsky-Stillinger-like compression that lets jammed clusters
   rearrange.

With the defaults (d = 10 px, +-10 %, gap 0.02) a 1000 x 500 px region takes
~0.1 s and holds ~5400 discs at area fraction ~0.83, nearly every bead touching
its neighbours (median nearest-neighbour clearance ~0), with residual overlaps
of random dense packings: 99th percentile ~0.08 d, maximum ~0.15 d.  The
renderer blends overlapping edges, so these are invisible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from heapseg.errors import InputError, check_fraction, check_nonnegative, check_positive

__all__ = ["Packing", "pack_discs", "max_overlap"]


@dataclass(frozen=True)
class Packing:
    """Disc centres and diameters, pixels.

    Parameters
    ----------
    x, y : numpy.ndarray
        Centres (image pixels, y down).
    diameter : numpy.ndarray
        Diameters (pixels).
    """

    x: np.ndarray
    y: np.ndarray
    diameter: np.ndarray

    def __len__(self) -> int:
        return int(self.x.size)

    def select(self, mask) -> "Packing":
        """The discs where ``mask`` is True."""
        mask = np.asarray(mask, dtype=bool)
        return Packing(self.x[mask], self.y[mask], self.diameter[mask])

    @property
    def area_fraction(self) -> float:
        """Disc area over the bounding box of the centres (a rough density check)."""
        if self.x.size < 2:
            return 0.0
        box = (np.ptp(self.x) + self.diameter.mean()) * (np.ptp(self.y) + self.diameter.mean())
        return float(np.sum(np.pi * self.diameter ** 2 / 4) / box)


def _rng(rng):
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)


def max_overlap(x, y, diameter) -> float:
    """Largest pairwise overlap ``(d_i + d_j)/2 - |r_i - r_j|`` (pixels; <= 0 if none)."""
    pos = np.c_[x, y]
    if len(pos) < 2:
        return 0.0
    pairs = cKDTree(pos).query_pairs(float(np.max(diameter)), output_type="ndarray")
    if len(pairs) == 0:
        return 0.0
    i, j = pairs[:, 0], pairs[:, 1]
    dist = np.hypot(*(pos[i] - pos[j]).T)
    return float(np.max(0.5 * (diameter[i] + diameter[j]) - dist))


def pack_discs(bounds, d_mean: float, spread: float = 0.10, *, rng=None, gap: float = 0.02,
               jitter: float = 0.2, vacancy: float = 0.02, angle_deg: float = 0.0, n_relax: int = 30,
               mask=None) -> Packing:
    """A dense random packing of discs in a rectangle, optionally cut by a mask.

    Parameters
    ----------
    bounds : (float, float, float, float)
        ``(x_min, y_min, x_max, y_max)`` of the region for the centres, pixels.
    d_mean : float
        Mean diameter, pixels.
    spread : float
        Relative half-width of the uniform diameter distribution
        (0.10: ``d`` uniform in ``[0.9, 1.1] * d_mean``, the paper's +-10 %).
    rng : int or numpy.random.Generator, optional
        Seed or generator (``None`` = seed 0: deterministic).
    gap : float
        Target clearance between neighbours as a fraction of their mean diameter.
    jitter : float
        Initial random displacement of the lattice sites, fraction of ``d_mean``.
    vacancy : float
        Fraction of lattice sites left empty.
    angle_deg : float
        Rotation of the lattice (degrees); e.g. the repose angle so the rows
        run parallel to the free surface.
    n_relax : int
        Passes of overlap removal.
    mask : callable, optional
        ``mask(x, y) -> bool array``: keep only discs whose centre it accepts
        (applied after relaxation, so the cut edge is as dense as the interior).

    Returns
    -------
    Packing
    """
    try:
        x0, y0, x1, y1 = (float(v) for v in bounds)
    except (TypeError, ValueError):
        raise InputError(f"bounds must be (x_min, y_min, x_max, y_max), got {bounds!r}") from None
    if not (x1 > x0 and y1 > y0):
        raise InputError(f"bounds must have x_max > x_min and y_max > y_min, got {bounds!r}")
    d_mean = check_positive(d_mean, "d_mean (pixels)")
    spread = check_fraction(spread, "diameter spread")
    if spread >= 0.5:
        raise InputError(f"diameter spread must be < 0.5, got {spread}")
    gap = check_nonnegative(gap, "gap")
    jitter = check_nonnegative(jitter, "jitter")
    vacancy = check_fraction(vacancy, "vacancy")
    gen = _rng(rng)

    a = d_mean * (1.0 + gap) * math.sqrt(1.0 + spread ** 2 / 3.0)
    # lattice in its own frame, covering the rotated bounding box
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    half = 0.5 * math.hypot(x1 - x0, y1 - y0) + a
    ni = int(math.ceil(half / a)) + 1
    nj = int(math.ceil(half / (a * math.sqrt(3) / 2))) + 1
    ii, jj = np.meshgrid(np.arange(-ni, ni + 1), np.arange(-nj, nj + 1))
    u = (ii + 0.5 * (jj % 2)) * a
    v = jj * a * math.sqrt(3) / 2
    th = math.radians(angle_deg)
    px = cx + u * math.cos(th) - v * math.sin(th)
    py = cy + u * math.sin(th) + v * math.cos(th)
    inside = (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
    px, py = px[inside].ravel(), py[inside].ravel()
    keep = gen.random(px.size) >= vacancy
    px, py = px[keep], py[keep]
    n = px.size
    ang = gen.uniform(0, 2 * np.pi, n)
    rad = jitter * d_mean * np.sqrt(gen.random(n))
    pos = np.c_[px + rad * np.cos(ang), py + rad * np.sin(ang)]
    diam = d_mean * gen.uniform(1 - spread, 1 + spread, n)
    pos = _relax(pos, diam, gap, n_relax, (x0, y0, x1, y1))
    out = Packing(pos[:, 0].copy(), pos[:, 1].copy(), diam)
    if mask is not None:
        out = out.select(mask(out.x, out.y))
    return out


def _relax(pos, diam, gap, n_relax, bounds):
    x0, y0, x1, y1 = bounds
    n = len(pos)
    if n < 2:
        return np.clip(pos, [x0, y0], [x1, y1])
    reach = float(diam.max()) * (1 + gap)
    n_relax = int(n_relax)
    n_grow = int(0.6 * n_relax)
    for it in range(n_relax):
        # grow the discs from 85 % to full size over the first passes (a short
        # Lubachevsky-Stillinger-like compression) so jammed clusters can rearrange
        scale = 1.0 if it >= n_grow else 0.85 + 0.15 * it / n_grow
        pairs = cKDTree(pos).query_pairs(reach, output_type="ndarray")
        if len(pairs) == 0:
            break
        i, j = pairs[:, 0], pairs[:, 1]
        delta = pos[i] - pos[j]
        dist = np.maximum(np.hypot(delta[:, 0], delta[:, 1]), 1e-9)
        over = 0.5 * (diam[i] + diam[j]) * (1 + gap) * scale - dist
        hit = over > 0
        if not np.any(hit):
            if scale == 1.0:
                break
            continue
        i, j, delta, dist, over = i[hit], j[hit], delta[hit], dist[hit], over[hit]
        push = (0.5 * over / dist)[:, None] * delta  # half the overlap to each disc
        for k in (0, 1):
            step = np.bincount(i, weights=push[:, k], minlength=n) - np.bincount(j, weights=push[:, k], minlength=n)
            pos[:, k] += step
        np.clip(pos, [x0, y0], [x1, y1], out=pos)
    return pos
