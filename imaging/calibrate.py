"""Grey-level calibration: pure heavy and pure light references, optional mixtures.

§2b: "Reference image intensities of pure heavy particles and pure light
particles were used to calibrate the grey scale."  The calibration is linear,

    s = (I - I_h) / (I_l - I_h),        c_light = s,

where I is the mean grey level of an image column of the deposit and I_h, I_l
those of the references.  When the references are pictures of the same framing
(same camera, same lights, same size) they are rectified with the deposit's own
box and I_h, I_l are taken **per column** (mode ``"columns"``): a gradient or
vignette in the lighting multiplies deposit and references alike and cancels.
Optionally (``ref_smooth`` > 0, sigma as a fraction of the box width) the
reference column profiles are smoothed by a Gaussian-weighted local linear
fit, so that the bead pattern of references that are other beds does not add
noise; illumination varies on much longer scales.  By default they are used
column by column as they are.  Otherwise
(mode ``"mean"``) I_h, I_l are the references' mean grey levels.

Multi-point calibration: images of mixtures of known light fraction give
points (s_k, c_k); with (0, 0) and (1, 1) they are fitted by a polynomial
c(s) of degree up to 3 that must increase monotonically on [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d

from heapseg.errors import InputError

from .profile import column_weights

__all__ = ["Calibration", "two_point", "fit_mixtures", "out_of_range", "MIN_CONTRAST", "MIN_CONTRAST_FULL_SCALE"]

#: smallest accepted |I_l - I_h| relative to the mean reference grey level
MIN_CONTRAST = 0.05
#: smallest accepted |I_l - I_h| as a fraction of full scale (grey levels are fractions of full
#: scale when :func:`imaging.measure_deposit` calibrates: 0.01 is 2.5 levels of an 8-bit image)
MIN_CONTRAST_FULL_SCALE = 0.01


@dataclass(frozen=True)
class Calibration:
    """A grey-level -> light-fraction calibration.

    Attributes
    ----------
    mode : str
        ``"columns"`` (per rectified column) or ``"mean"``.
    i_heavy, i_light : ndarray
        Reference grey levels per rectified column (constant in mode ``"mean"``).
    curve : ndarray or None
        Polynomial coefficients of c(s), highest power first (``np.polyval``);
        ``None`` for the linear two-point calibration c = s.
    mixtures : list of dict
        The mixture points ``{"c": c_k, "s": s_k, "grey": mean grey}`` used for ``curve``.
    fit_rms : float or None
        RMS residual of the mixture fit in c.
    """

    mode: str
    i_heavy: np.ndarray
    i_light: np.ndarray
    curve: np.ndarray | None = None
    mixtures: list = field(default_factory=list)
    fit_rms: float | None = None

    def normalise(self, grey_cols: np.ndarray) -> np.ndarray:
        """Linear normalised grey level s = (I - I_h)/(I_l - I_h), column by column."""
        return (np.asarray(grey_cols, dtype=float) - self.i_heavy) / (self.i_light - self.i_heavy)

    def concentration(self, s):
        """Light fraction from normalised grey level(s) (unclipped)."""
        s = np.asarray(s, dtype=float)
        return s.copy() if self.curve is None else np.polyval(self.curve, s)

    def slope(self, s):
        """dc/ds at ``s`` (1 for the linear calibration)."""
        s = np.asarray(s, dtype=float)
        if self.curve is None:
            return np.ones_like(s)
        return np.polyval(np.polyder(self.curve), s)

    def summary(self) -> dict:
        """JSON-ready description (grey levels in the image's own units)."""
        out = {
            "mode": self.mode,
            "formula": ("s = sum over the bin's columns of (I - I_heavy) / sum of (I_light - I_heavy); "
                        + ("c_light = s" if self.curve is None else "c_light = polyval(curve, s)")),
            "units": "fractions of full scale (grey level / (2^bits - 1) of each image's own bit depth)",
            "i_heavy_mean": float(np.mean(self.i_heavy)),
            "i_light_mean": float(np.mean(self.i_light)),
            "i_heavy_range": [float(np.min(self.i_heavy)), float(np.max(self.i_heavy))],
            "i_light_range": [float(np.min(self.i_light)), float(np.max(self.i_light))],
            "contrast": float(np.mean(self.i_light) - np.mean(self.i_heavy)),
        }
        if self.curve is not None:
            out["curve"] = [float(v) for v in self.curve]
            out["mixtures"] = self.mixtures
            out["fit_rms"] = self.fit_rms
        return out


def two_point(heavy_cols, light_cols, *, mode: str = "columns", ref_smooth: float = 0.0,
              light_darker: bool = False, full_scale: bool = False) -> Calibration:
    """Two-reference calibration from the references' rectified column means.

    Parameters
    ----------
    heavy_cols, light_cols : array_like
        Mean grey level of each rectified column of the heavy / light reference
        (mode ``"columns"``), or any sample of grey levels whose mean is used
        (mode ``"mean"``).
    mode : {"columns", "mean"}
    ref_smooth : float
        Gaussian smoothing of the reference column profiles, sigma as a
        fraction of the box width (0: none).
    light_darker : bool
        The light particles are the darker species (the paper's light glass or
        ceramic beads are brighter than steel, so by default a light reference
        darker than the heavy one is treated as swapped references).
    full_scale : bool
        The grey levels are fractions of full scale: the contrast must also
        reach ``MIN_CONTRAST_FULL_SCALE``.

    Raises
    ------
    InputError
        References not clearly different (relative contrast < 5 %, or below
        ``MIN_CONTRAST_FULL_SCALE`` of full scale), or in the wrong order.
    """
    h = np.asarray(heavy_cols, dtype=float).ravel()
    l = np.asarray(light_cols, dtype=float).ravel()
    if mode not in ("columns", "mean"):
        raise InputError(f"calibration mode must be 'columns' or 'mean', got {mode!r}")
    if not (math.isfinite(ref_smooth) and ref_smooth >= 0):
        raise InputError(f"ref_smooth must be >= 0 (fraction of the box width), got {ref_smooth}")
    mh, ml = float(h.mean()), float(l.mean())
    scale = max(abs(mh), abs(ml), 1e-300)
    rel = abs(ml - mh) / scale
    if rel < MIN_CONTRAST or (full_scale and abs(ml - mh) < MIN_CONTRAST_FULL_SCALE):
        raise InputError(
            f"heavy and light references are not clearly different: too little contrast to calibrate (mean grey {mh:.4g} vs {ml:.4g}"
            + (" of full scale" if full_scale else "")
            + f", {100 * rel:.1f} % apart; at least {100 * MIN_CONTRAST:.0f} %"
            + (f" and {MIN_CONTRAST_FULL_SCALE:g} of full scale" if full_scale else "")
            + "): check that they are the pure heavy and pure light beds, exposed like the deposit")
    if (ml < mh) and not light_darker:
        raise InputError(
            f"light reference is darker than the heavy one (mean grey {ml:.4g} < {mh:.4g}): references swapped? "
            f"(pass --light-darker if the light particles really are the darker ones)")
    if (ml > mh) and light_darker:
        raise InputError(f"light reference is brighter than the heavy one (mean grey {ml:.4g} > {mh:.4g}) "
                         f"although the light particles were said to be darker")
    if mode == "mean":
        return Calibration("mean", np.array([mh]), np.array([ml]))
    if h.size != l.size:
        raise InputError("per-column calibration needs references rectified with the same box")
    sigma = ref_smooth * h.size
    if sigma > 0:
        h, l = local_linear(h, sigma), local_linear(l, sigma)
    return Calibration("columns", h, l)


def local_linear(y: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-weighted local linear regression of ``y`` on its index (sigma in samples).

    Unlike a plain Gaussian filter it reproduces a linear trend exactly up to
    the ends, so a lighting gradient is not flattened at the box edges.
    """
    y = np.asarray(y, dtype=float)
    n = y.size
    x = (np.arange(n) - 0.5 * (n - 1)) / max(n, 1)
    one = np.ones(n)

    def g(a):
        return gaussian_filter1d(a, sigma, mode="constant", cval=0.0, truncate=4.0)

    s0, s1, s2 = g(one), g(x), g(x * x)
    t0, t1 = g(y), g(x * y)
    det = s0 * s2 - s1 * s1
    ok = det > 1e-12 * np.maximum(s0 * s2, 1e-300)
    slope = np.where(ok, (s0 * t1 - s1 * t0) / np.where(ok, det, 1.0), 0.0)
    return (t0 - slope * s1) / s0 + slope * x


def fit_mixtures(cal: Calibration, points, degree: int | None = None) -> Calibration:
    """Add a multi-point curve c(s) fitted to mixture points ``[(s_k, c_k, grey_k), ...]``.

    The pure references contribute (0, 0) and (1, 1).  Degree defaults to
    ``min(3, n_mixtures + 1)`` (exact through the points for one or two
    mixtures, least squares beyond).  The curve must increase on [0, 1] and the
    mixtures must be ordered consistently (higher light fraction, higher s).
    """
    pts = sorted((float(s), float(c), float(g)) for s, c, g in points)
    if not pts:
        return cal
    for s, c, _ in pts:
        if not 0.0 < c < 1.0:
            raise InputError(f"mixture light fraction must lie strictly between 0 and 1, got {c:g}")
    by_c = sorted(pts, key=lambda p: p[1])
    if any(b[0] <= a[0] for a, b in zip(by_c, by_c[1:])) or by_c[0][0] <= 0 or by_c[-1][0] >= 1:
        desc = ", ".join(f"c={c:g}: s={s:.3f}" for s, c, _ in by_c)
        raise InputError(f"mixture calibration images are in the wrong order (normalised grey must rise from "
                         f"heavy 0 to light 1 with the light fraction; got {desc})")
    s_all = np.array([0.0] + [p[0] for p in pts] + [1.0])
    c_all = np.array([0.0] + [p[1] for p in pts] + [1.0])
    deg = min(3, len(pts) + 1) if degree is None else int(degree)
    if not 1 <= deg <= len(s_all) - 1:
        raise InputError(f"mixture calibration degree must be 1..{len(s_all) - 1}, got {deg}")
    curve = np.polyfit(s_all, c_all, deg)
    grid = np.linspace(0, 1, 201)
    if np.any(np.polyval(np.polyder(curve), grid) <= 0):
        raise InputError("mixture calibration curve is not monotonic on [0, 1]: check the mixtures' light fractions")
    rms = float(np.sqrt(np.mean((np.polyval(curve, s_all) - c_all) ** 2)))
    mixtures = [{"c": c, "s": s, "grey": g} for s, c, g in by_c]
    return Calibration(cal.mode, cal.i_heavy, cal.i_light, curve=curve, mixtures=mixtures, fit_rms=rms)


def out_of_range(strip, heavy, light, edges, *, per_column: bool = True, q: float = 0.005,
                 margin: float = 0.05):
    """Per bin, the fraction of the deposit's rectified pixels outside the references' range.

    The range of bin k is the ``q`` to ``1 - q`` quantile interval of the heavy
    and light references' rectified samples in the bin's columns (pooled),
    widened on both sides by ``margin`` times the references' mean contrast
    (so that a small exposure drift of a few grey levels on flat-coloured beads
    is not counted): a deposit made of the same beads under the same light has
    about ``2 q`` of its pixels outside it or fewer, while a changed exposure, a
    covered box or a wrong bit depth puts a large part of them outside.

    Parameters
    ----------
    strip : ndarray (h, w)
        The rectified deposit.
    heavy, light : ndarray
        The rectified references (same width as ``strip``) when ``per_column``;
        otherwise any samples of them (one interval for all bins).
    edges : ndarray
        Bin edges in x_norm.

    Returns
    -------
    (fraction per bin, overall fraction)
    """
    strip = np.asarray(strip, dtype=float)
    pad = margin * abs(float(np.mean(light)) - float(np.mean(heavy)))
    width = strip.shape[1]
    owner = np.argmax(column_weights(width, edges), axis=0)       # the bin holding most of each column
    nb = len(edges) - 1
    frac = np.zeros(nb)
    out_total = n_total = 0
    if not per_column:
        lo, hi = np.quantile(np.r_[np.ravel(heavy), np.ravel(light)], [q, 1 - q]) + np.array([-pad, pad])
    for k in range(nb):
        cols = owner == k
        if not cols.any():
            continue
        d = strip[:, cols]
        if per_column:
            lo, hi = np.quantile(np.r_[heavy[:, cols].ravel(), light[:, cols].ravel()], [q, 1 - q]) + np.array([-pad, pad])
        n_out = int(np.count_nonzero((d < lo) | (d > hi)))
        frac[k] = n_out / d.size
        out_total += n_out
        n_total += d.size
    return frac, (out_total / n_total if n_total else 0.0)
