"""Species labels from per-bead appearance features, learned from pure references and checked.

One scalar (the grey level at a bead's centre, :func:`ptv.locate.disc_mean`) does not
separate every pair of bead looks: clear glass shows what lies behind it, with a bright
rim, a caustic opposite the light and its own highlight, and its centre can be darker or
brighter than a steel bead's depending on the backdrop.  This module measures a vector
of appearance features per located bead (:func:`features_at`, :data:`FEATURE_NAMES`):

* the radial profile: mean grey level in the centre disc and three annuli out to the rim;
* the highlight: the 95th percentile and the maximum inside 0.85 R;
* dark marks: the 10th percentile inside 0.85 R;
* texture: the standard deviation inside 0.85 R, and that of the residual after the
  radial profile is taken out (fine texture, bands, dots);
* asymmetry: the amplitude of the first angular harmonic in 0.35-0.85 R (oblique
  shading, an off-centre caustic or highlight),

sampled bilinearly on a polar grid around each position (``cv2.remap``, vectorised over
beads), in units of the full scale of the image's dtype.

**With references** (:func:`train_from_references`): beads in images of a pure heavy
and a pure light bed (same lighting, same bead size) are located with the same locator
(:func:`ptv.locate.locate_array`) and a regularised quadratic discriminant (QDA: one
Gaussian per class, covariance shrunk towards the pooled one) is fitted in a few NumPy
lines.  Its accuracy is k-fold cross-validated; the out-of-fold log-likelihood ratios
calibrate the confidence (Platt scaling with Platt's smoothed targets, so separable
references do not give an infinitely steep map), capped by what the out-of-fold beads
vouch for: the Laplace estimate ``1 - (k + 1) / (m + 2)`` of the accuracy of the ``m``
beads calibrated at 0.99 or more (``k`` of them wrong; when ``m >= 20``), and never
above ``1 - 1/(2 n)`` for ``n`` reference beads.  A bead whose
features lie far outside both reference classes (squared Mahalanobis distance beyond
the 99.9 % quantile of the reference beads' own) gets confidence 0.5: the references do
not describe it.

**Without references** (:func:`learn_unsupervised`): a two-Gaussian mixture fitted by
EM to the features of the video itself, with checks that the classes separate (Ashman's
D along the discriminant, and the overlap of the fitted components) and, when the feed's
light fraction ``c0`` is known, that the labelled light fraction (near the inlet) agrees
with it; a one-line :class:`SpeciesWarning` names each failed check.  Which class is the
light species is an assumption there (the brighter one, unless ``c0`` tells them apart).

:func:`label_frame` applies a classifier to the located features of one frame (for a
tracker calling it frame by frame); :func:`label_tracks` to a whole tracks table.
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from heapseg.errors import HeapsegWarning, InputError, check_positive

__all__ = ["FEATURE_NAMES", "SHIFTS", "IDENTITY_PRIOR", "SpeciesWarning", "SpeciesClassifier", "features_at", "features_shifted",
           "reference_features",
           "fit_classifier", "train_from_references", "learn_unsupervised", "label_frame", "label_positions",
           "label_tracks", "track_p_light", "track_species", "draw_track_species",
           "reliability_table"]

#: The appearance features of :func:`features_at`, in column order.
FEATURE_NAMES = ("centre", "ring1", "ring2", "rim", "p95", "max", "p10", "std", "texture", "asym")

# polar sampling grid, radii in units of R (bead radius)
_RADII = np.array([0.0, 0.12, 0.24, 0.36, 0.48, 0.60, 0.72, 0.84, 0.96, 1.05])
_N_ANG = 16
_RINGS = ((0.0, 0.30), (0.30, 0.60), (0.60, 0.90), (0.90, 1.10))  # centre, ring1, ring2, rim
_INNER = 0.85  # highlight / texture / marks are measured inside this radius


class SpeciesWarning(HeapsegWarning):
    """Species labels that cannot be trusted (one line naming the problem)."""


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
    import cv2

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
        # 10th / 95th percentiles (linear interpolation, as numpy.percentile)
        part = np.partition(si, g.kth, axis=1)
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
    """:func:`features_at` at each position moved by each of ``shifts`` (units of the diameter):
    an ``(n, len(shifts), len(FEATURE_NAMES))`` array."""
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    sh = np.asarray(shifts, float).reshape(-1, 2) * float(diameter_px)
    f = features_at(frame, (x[:, None] + sh[:, 0]).ravel(), (y[:, None] + sh[:, 1]).ravel(), diameter_px)
    return f.reshape(x.size, len(sh), len(FEATURE_NAMES))


# --- the classifier -------------------------------------------------------------

def _gauss_fit(z: np.ndarray, shrink: float, pooled: np.ndarray | None = None):
    """Mean and regularised covariance of standardised features ``z`` (n, F)."""
    mu = z.mean(axis=0)
    c = np.cov(z, rowvar=False) if len(z) > 1 else np.eye(z.shape[1])
    c = np.atleast_2d(c)
    target = pooled if pooled is not None else np.diag(np.diag(c))
    c = (1 - shrink) * c + shrink * target + 1e-4 * np.eye(z.shape[1])
    return mu, c


def _qda_params(z0, z1, shrink):
    pooled = np.cov(np.vstack([z0 - z0.mean(0), z1 - z1.mean(0)]), rowvar=False)
    pooled = np.atleast_2d(pooled) + 1e-4 * np.eye(z0.shape[1])
    out = []
    for z in (z0, z1):
        mu, c = _gauss_fit(z, shrink, pooled)
        ci = np.linalg.inv(c)
        out.append((mu, ci, float(np.linalg.slogdet(c)[1])))
    return out


def _qda_terms(z, params):
    """Per class: squared Mahalanobis distance and log density (up to a shared constant)."""
    d2, ll = [], []
    for mu, ci, logdet in params:
        dz = z - mu
        m = np.einsum("ij,jk,ik->i", dz, ci, dz)
        d2.append(m)
        ll.append(-0.5 * m - 0.5 * logdet)
    return np.column_stack(d2), np.column_stack(ll)


def _platt(s: np.ndarray, t: np.ndarray, n_iter: int = 100, intercept: bool = False) -> tuple[float, float]:
    """Platt scaling ``p = 1 / (1 + exp(-(a s + b)))`` with Platt's smoothed targets (Newton).

    By default ``b = 0``: the classes have equal prior weight (the mixture's fraction is not
    the references'), and with separable references the intercept is not identified -- any
    boundary in the gap between the classes fits, and a fitted one lands anywhere in it,
    far from the discriminant's own ``s = 0``."""
    n1, n0 = float(t.sum()), float((1 - t).sum())
    tt = np.where(t > 0, (n1 + 1) / (n1 + 2), 1 / (n0 + 2))
    a, b = 1.0 / max(float(np.std(s)), 1e-9), 0.0
    for _ in range(n_iter):
        p = 1 / (1 + np.exp(-np.clip(a * s + b, -500, 500)))
        w = p * (1 - p) + 1e-12
        if intercept:
            g = np.array([np.sum((p - tt) * s), np.sum(p - tt)])
            h = np.array([[np.sum(w * s * s), np.sum(w * s)], [np.sum(w * s), np.sum(w)]]) + 1e-9 * np.eye(2)
            step = np.linalg.solve(h, g)
        else:
            step = np.array([np.sum((p - tt) * s) / (np.sum(w * s * s) + 1e-12), 0.0])
        a, b = a - step[0], b - step[1]
        if np.max(np.abs(step)) < 1e-10 * (1 + abs(a) + abs(b)):
            break
    return float(a), float(b)


def _platt_margin(s: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Platt calibration of out-of-fold scores with the boundary in the middle of the gap.

    When the classes' scores separate (the 99th percentile of the heavy beads' below the
    1st of the light beads'), the intercept is not identified by the fit -- any boundary
    in the gap fits -- so the boundary is put at the gap's middle (the largest margin to
    both classes: beads of a mixed bed, shifted by their neighbours, cross it least) and
    only the slope is fitted about it.  Otherwise the ordinary two-parameter Platt fit."""
    lo, hi = float(np.quantile(s[y == 0], 0.99)), float(np.quantile(s[y == 1], 0.01))
    if hi <= lo:
        return _platt(s, y.astype(float), intercept=True)
    mid = 0.5 * (lo + hi)
    a, _ = _platt(s - mid, y.astype(float))
    return a, -a * mid


def _folds(y: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Stratified fold index per sample."""
    rng = np.random.default_rng(seed)
    f = np.empty(y.size, int)
    for c in (0, 1):
        idx = np.flatnonzero(y == c)
        rng.shuffle(idx)
        f[idx] = np.arange(idx.size) % k
    return f


@dataclass(frozen=True, eq=False)
class SpeciesClassifier:
    """Two-class appearance classifier (heavy = class 0, light = class 1).

    Build it with :func:`train_from_references` / :func:`fit_classifier` or
    :func:`learn_unsupervised`; apply it with :meth:`predict`, :func:`label_frame`.

    Attributes
    ----------
    diameter_px : float
        Bead diameter the features are measured at.
    center, scale : ndarray
        Feature standardisation (``z = (f - center) / scale``).
    params : tuple
        Per class ``(mean, inverse covariance, log det covariance)`` in ``z``.
    platt : (float, float)
        Calibration ``p_light = sigmoid(a * s + b)`` of the log-likelihood ratio ``s``.
    max_conf : float
        Cap on the confidence (what the calibration data can vouch for).
    d2_max : (float, float)
        Squared Mahalanobis distance beyond which a bead is atypical of a class.
    cv_accuracy : float
        k-fold cross-validated accuracy on the training beads (NaN for unsupervised).
    n_train : (int, int)
        Heavy and light beads it was trained on.
    kind : str
        ``"references"`` or ``"unsupervised"``.
    names : (str, str)
        Species names of class 0 and 1.
    meta : dict
        Cross-validation details, the reliability table of the out-of-fold confidences.
    """

    diameter_px: float
    center: np.ndarray
    scale: np.ndarray
    params: tuple
    platt: tuple
    max_conf: float
    d2_max: tuple
    cv_accuracy: float
    n_train: tuple
    kind: str = "references"
    names: tuple = ("heavy", "light")
    meta: dict = field(default_factory=dict)

    def _z(self, features) -> np.ndarray:
        f = np.asarray(features, float)
        if f.ndim == 1:
            f = f[None, :]
        if f.ndim not in (2, 3) or f.shape[-1] != len(FEATURE_NAMES):
            raise InputError(f"features must have {len(FEATURE_NAMES)} columns ({', '.join(FEATURE_NAMES)}), "
                             f"got shape {f.shape}")
        return (f - self.center) / self.scale

    def _terms(self, features):
        """Squared distances and log densities per class, ``(n, 2)`` each; for ``(n, S, F)``
        features (:func:`features_shifted`) each class at its best offset."""
        z = self._z(features)
        if z.ndim == 2:
            d2, ll = _qda_terms(z, self.params)
            return z, d2, ll
        n, k, nf = z.shape
        d2, ll = _qda_terms(z.reshape(n * k, nf), self.params)
        d2 = d2.reshape(n, k, 2).min(axis=1)
        ll = ll.reshape(n, k, 2).max(axis=1)
        return z[:, 0, :], d2, ll

    def score(self, features) -> np.ndarray:
        """Log-likelihood ratio light : heavy of each bead."""
        _, _, ll = self._terms(features)
        return ll[:, 1] - ll[:, 0]

    def p_light(self, features) -> np.ndarray:
        """Calibrated probability that each bead is light.

        A bead atypical of both classes (squared Mahalanobis distances beyond ``d2_max``)
        has its calibrated log-odds scaled by ``d2_max / d2`` of the nearer class: the
        farther outside the references, the closer to 0.5 (the label keeps its sign).
        Beads with non-finite features get 0.5.
        """
        z, d2, ll = self._terms(features)
        a, b = self.platt
        logit = np.clip(a * (ll[:, 1] - ll[:, 0]) + b, -500, 500)
        with np.errstate(divide="ignore", invalid="ignore"):
            shrink = np.minimum(1.0, np.maximum(self.d2_max[0] / d2[:, 0], self.d2_max[1] / d2[:, 1]))
        logit = logit * np.where(np.isfinite(shrink), shrink, 1.0)
        p = 1 / (1 + np.exp(-logit))
        p = np.clip(p, 1 - self.max_conf, self.max_conf)
        q = float(self.meta.get("identity_prior", 1.0))  # unsupervised: P(the class identity is right)
        if q < 1.0:
            p = q * p + (1 - q) * (1 - p)
        return np.where(np.all(np.isfinite(z), axis=1), p, 0.5)

    def predict(self, features) -> tuple[np.ndarray, np.ndarray]:
        """Species names and calibrated confidences (probability that the name is right)."""
        p = self.p_light(features)
        light = p > 0.5
        return np.where(light, self.names[1], self.names[0]), np.where(light, p, 1 - p)

    def to_dict(self) -> dict:
        """Summary for ``kinematics.json``."""
        out = {"kind": self.kind, "cv_accuracy": None if not math.isfinite(self.cv_accuracy)
               else round(float(self.cv_accuracy), 5),
               "n_train": {"heavy": int(self.n_train[0]), "light": int(self.n_train[1])},
               "features": list(FEATURE_NAMES), "diameter_px": float(self.diameter_px),
               "max_conf": float(self.max_conf)}
        for k in ("cv_folds", "reliability", "checks"):
            if k in self.meta:
                out[k] = self.meta[k]
        if "reliability" in out:  # (empty bins: None, not NaN, in JSON)
            out["reliability"] = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                   for k, v in r.items()} for r in out["reliability"]]
        return out


def reliability_table(conf, correct, edges=(0.5, 0.7, 0.9, 0.97, 0.99, 0.999, 1.0)) -> list[dict]:
    """Calibration check: per confidence bin the count, mean confidence and fraction correct."""
    conf = np.asarray(conf, float)
    correct = np.asarray(correct, bool)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (conf >= lo) & ((conf < hi) if hi < 1.0 else (conf <= hi))
        n = int(sel.sum())
        rows.append({"conf_lo": lo, "conf_hi": hi, "n": n,
                     "mean_conf": float(conf[sel].mean()) if n else float("nan"),
                     "accuracy": float(correct[sel].mean()) if n else float("nan")})
    return rows


def fit_classifier(heavy_features, light_features, diameter_px: float, *, k: int = 5, shrink: float = 0.2,
                   seed: int = 0) -> SpeciesClassifier:
    """Regularised QDA on the features of heavy and light reference beads, cross-validated and calibrated.

    Parameters
    ----------
    heavy_features, light_features : array_like, shape (n, F) or (n, S, F)
        Features of beads of each pure species: :func:`features_at`, or
        :func:`features_shifted` (the class models are fitted at the located positions, the
        first offset; the out-of-fold scores use every offset, as labelling does).
    diameter_px : float
    k : int
        Folds of the stratified cross-validation (accuracy and calibration data).
    shrink : float
        Weight of the pooled covariance in each class's covariance (0 = QDA, 1 = LDA).
    seed : int
        Fold assignment.
    """
    f0 = np.asarray(heavy_features, float)
    f1 = np.asarray(light_features, float)
    nf = len(FEATURE_NAMES)
    for name, f in (("heavy", f0), ("light", f1)):
        if f.ndim not in (2, 3) or f.shape[-1] != nf:
            raise InputError(f"{name} reference features must be an (n, {nf}) or (n, shifts, {nf}) array")
        if len(f) < 2 * k:
            raise InputError(f"{name} reference: {len(f)} beads found, need at least {2 * k} "
                             "(check the image and --diameter-px)")
    if f0.ndim != f1.ndim:
        raise InputError("heavy and light reference features must have the same shape per bead")
    fin = lambda a: np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)  # noqa: E731
    f0, f1 = f0[fin(f0)], f1[fin(f1)]
    fs = np.concatenate([f0, f1])                 # (n, F) or (n, S, F); offset 0 first
    f = fs if fs.ndim == 2 else fs[:, 0, :]
    y = np.r_[np.zeros(len(f0), int), np.ones(len(f1), int)]
    center = f.mean(axis=0)
    scale = f.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    z = (f - center) / scale
    probe = SpeciesClassifier(float(diameter_px), center, scale, (), (1.0, 0.0), 1.0, (np.inf, np.inf),
                              float("nan"), (0, 0))
    folds = _folds(y, k, seed)
    s_oof = np.empty(len(y))
    for j in range(k):
        tr = folds != j
        par = _qda_params(z[tr & (y == 0)], z[tr & (y == 1)], shrink)
        s_oof[~tr] = SpeciesClassifier.score(_with(probe, par), fs[~tr])
    a, b = _platt_margin(s_oof, y)
    params = _qda_params(z[y == 0], z[y == 1], shrink)
    _, d2, _ = _with(probe, params)._terms(fs)
    # atypical: beyond the 99.9 % quantile of the class's own beads, widened by a third
    d2_max = tuple(float(1.33 * np.quantile(d2[y == c, c], 0.999)) for c in (0, 1))
    # the cap: what the out-of-fold beads can vouch for.  Of the m beads calibrated at 0.99 or
    # more, k were wrong: the Laplace estimate 1 - (k + 1) / (m + 2) of their accuracy bounds
    # the confidence (when m >= 20), and never more than 1 - 1/(2n)
    p = 1 / (1 + np.exp(-np.clip(a * s_oof + b, -500, 500)))
    conf = np.where(p > 0.5, p, 1 - p)
    correct = (p > 0.5) == (y == 1)
    cv_acc = float(np.mean(correct))  # out of fold, with the calibrated boundary
    top = conf >= 0.99
    max_conf = 1.0 - 1.0 / (2.0 * len(y))
    if top.sum() >= 20:
        max_conf = min(max_conf, 1.0 - (np.sum(~correct[top]) + 1.0) / (top.sum() + 2.0))
    conf = np.minimum(conf, max_conf)
    meta = {"cv_folds": int(k), "shrink": float(shrink),
            "reliability": reliability_table(conf, correct)}
    return SpeciesClassifier(float(diameter_px), center, scale, tuple(params), (a, b), float(max_conf),
                             d2_max, cv_acc, (int(len(f0)), int(len(f1))), "references", ("heavy", "light"), meta)


def _with(clf: SpeciesClassifier, params) -> SpeciesClassifier:
    from dataclasses import replace

    return replace(clf, params=tuple(params))


# --- references -----------------------------------------------------------------

_STILL_EXT = {".png", ".jpg", ".jpeg", ".bmp"}


def _ref_frames(ref, max_frames: int) -> list[np.ndarray]:
    """Frames of a reference: a 2D array, a sequence of 2D arrays, an image file or a video."""
    if isinstance(ref, (str, Path)):
        p = Path(ref)
        if not p.exists():
            raise InputError(f"reference image not found: {p}")
        if p.is_file() and p.suffix.lower() in _STILL_EXT:
            import cv2

            from .frames import to_grey

            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError(f"cannot read reference image {p}")
            return [to_grey(img)]
        from .frames import open_video

        v = open_video(p)
        out = []
        for _, img in v.frames():
            out.append(img)
            if len(out) >= max_frames:
                break
        return out
    a = np.asarray(ref) if not isinstance(ref, (list, tuple)) else None
    if a is not None and a.ndim == 2:
        return [a]
    if a is not None and a.ndim == 3:
        return list(a[:max_frames])
    frames = [np.asarray(r) for r in list(ref)[:max_frames]]
    if not frames or any(fr.ndim != 2 for fr in frames):
        raise InputError("a reference must be a grey image, a stack or list of them, or a path")
    return frames


def reference_features(ref, diameter_px: float, locate_params=None, background=None, max_frames: int = 10,
                       edge: float = 1.0, shifts=SHIFTS) -> np.ndarray:
    """Locate the beads of a pure reference (same locator as the video) and measure their features.

    Beads closer than ``edge`` diameters to the image border are left out (their
    features are partly outside the image).  Returns :func:`features_shifted`
    (``(n, len(shifts), F)``), or :func:`features_at` (``(n, F)``) when ``shifts`` is None.
    """
    from .locate import LocateParams, locate_array

    lp = locate_params if locate_params is not None else LocateParams(diameter_px)
    out = []
    for img in _ref_frames(ref, max_frames):
        a = locate_array(img, lp, background=background)
        h, w = img.shape[:2]
        m = edge * diameter_px
        keep = (a[:, 0] >= m) & (a[:, 0] <= w - 1 - m) & (a[:, 1] >= m) & (a[:, 1] <= h - 1 - m)
        a = a[keep]
        if shifts is None:
            out.append(features_at(img, a[:, 0], a[:, 1], diameter_px))
        else:
            out.append(features_shifted(img, a[:, 0], a[:, 1], diameter_px, shifts))
    if not out:
        return np.zeros((0, len(FEATURE_NAMES)) if shifts is None else (0, len(shifts), len(FEATURE_NAMES)))
    return np.concatenate(out)


def train_from_references(heavy_ref, light_ref, diameter_px: float, *, locate_params=None, background=None,
                          k: int = 5, shrink: float = 0.2, max_frames: int = 10, seed: int = 0) -> SpeciesClassifier:
    """Species classifier from images of a pure heavy and a pure light bed.

    Parameters
    ----------
    heavy_ref, light_ref :
        Each a grey image (2D array), a stack or list of frames (a short video), or a
        path to an image or video.  Same lighting and bead size as the video.
    diameter_px : float
        Bead diameter, pixels.
    locate_params : ptv.locate.LocateParams, optional
        The locator settings the video is tracked with (default ``LocateParams(diameter_px)``).
    background : ndarray, optional
        Static background subtracted before locating (as for the video).
    k, shrink, seed :
        See :func:`fit_classifier`.
    max_frames : int
        At most this many frames of a reference video are used.

    Returns
    -------
    SpeciesClassifier
        With ``cv_accuracy`` (k-fold) and the out-of-fold reliability table in ``meta``.
    """
    fh = reference_features(heavy_ref, diameter_px, locate_params, background, max_frames)
    fl = reference_features(light_ref, diameter_px, locate_params, background, max_frames)
    return fit_classifier(fh, fl, diameter_px, k=k, shrink=shrink, seed=seed)


# --- without references ---------------------------------------------------------

def _em2(z: np.ndarray, n_iter: int = 200, shrink: float = 0.2, tol: float = 1e-8):
    """Two-component Gaussian mixture by EM (full covariances, shrunk to the pooled one);
    initialised by splitting the first principal component at its Otsu threshold."""
    from .locate import _otsu

    u, sv, vt = np.linalg.svd(z - z.mean(0), full_matrices=False)
    pc = z @ vt[0]
    thr = _otsu(pc)
    r1 = (pc > thr).astype(float)
    if r1.sum() < 3 or (1 - r1).sum() < 3:
        r1 = (pc > np.median(pc)).astype(float)
    resp = np.column_stack([1 - r1, r1])
    prev = -np.inf
    for _ in range(n_iter):
        nk = resp.sum(axis=0) + 1e-9
        wt = nk / nk.sum()
        mus = [(resp[:, c:c + 1] * z).sum(0) / nk[c] for c in (0, 1)]
        covs = []
        for c in (0, 1):
            dz = z - mus[c]
            covs.append((resp[:, c:c + 1] * dz).T @ dz / nk[c])
        pooled = wt[0] * covs[0] + wt[1] * covs[1]
        params = []
        for c in (0, 1):
            cv = (1 - shrink) * covs[c] + shrink * pooled + 1e-4 * np.eye(z.shape[1])
            params.append((mus[c], np.linalg.inv(cv), float(np.linalg.slogdet(cv)[1])))
        _, ll = _qda_terms(z, params)
        ll = ll + np.log(wt)
        m = ll.max(axis=1, keepdims=True)
        lse = m[:, 0] + np.log(np.exp(ll - m).sum(axis=1))
        resp = np.exp(ll - lse[:, None])
        tot = float(lse.sum())
        if tot - prev < tol * abs(tot):
            break
        prev = tot
    return params, wt, resp


def _separation(z: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """Do the beads form two classes?  Cross-fitted: a two-class mixture fitted to one half
    gives a discriminant direction; the other half, projected on it, gets a 1D two-Gaussian
    fit (:func:`ptv.locate.learn_species`), whose components give Ashman's D
    ``|mu1 - mu0| / sqrt((s0^2 + s1^2) / 2)`` and the overlap (mean smaller posterior); the
    worse of the two halves is returned.  A split of one continuous class (bead size,
    highlight position) overfits the direction on one half and does not carry to the other;
    a unimodal projection fits two overlapping components (small D)."""
    from .locate import learn_species

    half = np.random.default_rng(seed).permutation(len(z)) % 2
    ds, ovs = [], []
    for a in (0, 1):
        za, zb = z[half == a], z[half != a]
        params, _, _ = _em2(za)
        ci = 0.5 * (params[0][1] + params[1][1])
        v = zb @ (ci @ (params[1][0] - params[0][0]))
        try:
            m = learn_species(v)
        except InputError:
            return 0.0, 0.5
        mu, sg, wt = np.asarray(m.mu), np.asarray(m.sigma), np.asarray(m.weight)
        ds.append(float(abs(mu[1] - mu[0]) / math.sqrt(0.5 * (sg[0] ** 2 + sg[1] ** 2))))
        lp = -0.5 * ((v[:, None] - mu) / sg) ** 2 + np.log(wt / sg)
        lp -= lp.max(axis=1, keepdims=True)
        post = np.exp(lp)
        post /= post.sum(axis=1, keepdims=True)
        ovs.append(float(np.mean(post.min(axis=1))))
    return min(ds), max(ovs)


#: Fraction of the synthetic looks (synthetic.looks, at located positions) on which the
#: rule "the brighter class is the light species" held: 7 of 10, 10 of 13 with the later looks (it fails for clear glass
#: over a dark backdrop, and for a dark-banded light bead against a plain heavy one).
#: Without references, and unless ``c0`` or the caller settles which class is which, the
#: unsupervised confidence includes this chance that the identity is wrong.
IDENTITY_PRIOR = 0.7


def learn_unsupervised(features, c0: float | None = None, near_inlet=None, diameter_px: float = float("nan"), *,
                       bright: str | None = None, min_d: float = 3.0, max_overlap: float = 0.02,
                       max_conf: float = 0.99, identity_prior: float = IDENTITY_PRIOR,
                       min_brightness_d: float = 2.0, warn: bool = True) -> tuple[SpeciesClassifier, dict]:
    """Two-class labelling of a video's own bead features, with checks; warns when they fail.

    Parameters
    ----------
    features : array_like, shape (n, len(FEATURE_NAMES))
        Features of beads of both species (e.g. from the first frames, in the flowing layer).
    c0 : float, optional
        Light fraction of the feed (0.5 for 50:50).  When given, the labelled light fraction
        of the beads ``near_inlet`` must agree with it within
        ``max(0.06, 3 sqrt(c0 (1 - c0) / n))``.
    near_inlet : array_like of bool, optional
        Which of ``features`` lie near the inlet (default: all of them).
    diameter_px : float
        Recorded in the classifier (features must be measured at this diameter).
    bright : {"light", "heavy"}, optional
        Which species the brighter class (higher mean grey level over the bead) is: the
        caller's knowledge of the beads (steel is darker than ceramic).  None (default):
        assumed ``"light"``, *unverified*: then a ``c0`` far enough from 0.5 decides (the
        assignment that agrees with it), else the identity is reported as unverified, a
        warning says so and the confidences include the chance ``1 - identity_prior``
        that the assignment is the wrong way round.
    min_d : float
        Minimum Ashman's D (separation of the two classes along the discriminant in units
        of their spreads; D > 2 is needed for a bimodal mixture, 3 for < ~7 % overlap).
    max_overlap : float
        Maximum model-estimated fraction of mislabelled beads (mean of the smaller posterior).
    max_conf : float
        Cap on the confidence.  A mixture fitted to the video's own beads cannot calibrate
        itself (its posteriors assume Gaussian classes); 0.99 is what the labels on the
        synthetic looks support when the checks pass (docs/species.md).
    identity_prior : float
        Probability that the unverified identity rule is right (:data:`IDENTITY_PRIOR`).
    min_brightness_d : float
        When the identity is the assumed rule (``bright`` not given, not settled by ``c0``),
        the two classes' mean grey level over the bead must differ by at least this d'
        (difference over the RMS of their spreads); with ``bright`` given, their order must be
        sure (3 standard errors); else "which class is light cannot be told by brightness" is
        a problem.
    warn : bool
        Issue one :class:`SpeciesWarning` line per failed check.

    Returns
    -------
    (SpeciesClassifier, dict)
        The classifier (``kind="unsupervised"``, ``cv_accuracy`` NaN) and the checks:
        ``ashman_d``, ``overlap``, ``weights``, ``separated``, ``light_fraction``,
        ``c0``, ``c0_tolerance``, ``c0_ok``, ``brightness_d``, ``brightness_ok``, ``identity``,
        ``identity_verified``, ``ok``, ``problems``.
    """
    f = np.asarray(features, float)
    if f.ndim != 2 or f.shape[1] != len(FEATURE_NAMES):
        raise InputError(f"features must be an (n, {len(FEATURE_NAMES)}) array")
    if bright not in (None, "light", "heavy"):
        raise InputError(f"bright must be 'light', 'heavy' or None, got {bright!r}")
    if not 0.5 < identity_prior <= 1.0:
        raise InputError(f"identity_prior must be in (0.5, 1], got {identity_prior!r}")
    fin = np.all(np.isfinite(f), axis=1)
    f = f[fin]
    if len(f) < 20:
        raise InputError(f"too few beads ({len(f)}) to learn the species without references (need 20)")
    center = f.mean(axis=0)
    scale = f.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    z = (f - center) / scale
    params, wt, resp = _em2(z)
    # component 1 = the brighter (mean grey level over the bead: the radial profile)
    bright_feat = [FEATURE_NAMES.index(c) for c in ("centre", "ring1", "ring2")]
    lum = [float((params[c][0] * scale + center)[bright_feat].mean()) for c in (0, 1)]
    if lum[0] > lum[1]:
        params, wt, resp = params[::-1], wt[::-1], resp[:, ::-1]
    lab = resp[:, 1] > 0.5
    ashman, overlap = _separation(z)
    separated = bool(ashman >= min_d and overlap <= max_overlap and min(wt) >= 0.03)
    problems = []
    if not separated:
        problems.append(f"the two appearance classes do not separate (Ashman's D {ashman:.2f}, need >= {min_d:g}; "
                        f"estimated overlap {overlap:.3f}, need <= {max_overlap:g}; weights "
                        f"{wt[0]:.2f}/{wt[1]:.2f})")
    bright_is = bright or "light"
    verified = bright is not None
    identity = f"given: the brighter class is {bright}" if verified else "assumed: the brighter class is light"
    inlet = np.ones(len(fin), bool) if near_inlet is None else np.asarray(near_inlet, bool).ravel()
    if inlet.shape != fin.shape:
        raise InputError(f"near_inlet must have one value per bead ({fin.size}), got {inlet.size}")
    inlet = inlet[fin]
    checks = {"ashman_d": ashman, "overlap": overlap, "weights": [float(wt[0]), float(wt[1])],
              "separated": separated, "c0": c0, "light_fraction": None, "c0_tolerance": None, "c0_ok": None}
    if c0 is not None:
        c0 = float(c0)
        if not 0.0 < c0 < 1.0:
            raise InputError(f"c0 must be in (0, 1), got {c0}")
        n_in = int(inlet.sum())
        if n_in == 0:
            raise InputError("near_inlet selects no bead")
        tol = max(0.06, 3.0 * math.sqrt(c0 * (1 - c0) / n_in))
        frac_bright = float(np.mean(resp[inlet, 1] > 0.5))
        frac = frac_bright if bright_is == "light" else 1.0 - frac_bright
        if not verified and abs(c0 - 0.5) > tol:
            # c0 tells the classes apart: the assignment whose light fraction agrees with it
            if abs((1 - frac) - c0) < abs(frac - c0):
                bright_is, frac = "heavy", 1.0 - frac
            verified = True
            identity = f"from c0: the brighter class is {bright_is}"
        c0_ok = bool(abs(frac - c0) <= tol)
        checks.update(light_fraction=frac, c0_tolerance=tol, c0_ok=c0_ok)
        if not c0_ok:
            problems.append(f"the labelled light fraction near the inlet {frac:.2f} disagrees with c0 {c0:.2f} "
                            f"(tolerance {tol:.2f}; a species-dependent detection rate also does this)")
    # the brightness rule needs the classes to differ in brightness: d' of the mean grey level over
    # the bead between the two fitted classes (clear glass over a dark backdrop and steel: 0.1-0.5
    # on the synthetic looks, where the rule fails; 3.5-12 where the classes differ)
    lum_b = f[:, bright_feat].mean(axis=1)
    if lab.any() and (~lab).any():
        bd = float(abs(lum_b[lab].mean() - lum_b[~lab].mean())
                   / max(math.sqrt(0.5 * (lum_b[lab].var() + lum_b[~lab].var())), 1e-12))
    else:
        bd = 0.0
    # (when the caller says which is brighter, only the order of the two means must be sure:
    # their difference at least 3 standard errors)
    n1, n0 = max(int(lab.sum()), 1), max(int((~lab).sum()), 1)
    t_b = float(abs(lum_b[lab].mean() - lum_b[~lab].mean())
                / max(math.sqrt(lum_b[lab].var() / n1 + lum_b[~lab].var() / n0), 1e-12)) if lab.any() and (~lab).any() else 0.0
    brightness_ok = bool(t_b >= 3.0) if bright is not None else bool(bd >= min_brightness_d)
    checks.update(brightness_d=bd, brightness_ok=brightness_ok)
    if not identity.startswith("from c0") and not brightness_ok:
        problems.append(f"which class is light cannot be told by brightness: the two classes are about equally "
                        f"bright (mean grey {lum_b[~lab].mean():.2f} and {lum_b[lab].mean():.2f} of full scale, "
                        f"d' {bd:.2f}" + (f" < {min_brightness_d:g})" if bright is None else f", {t_b:.1f} standard errors)"))
    if not verified:
        problems.append("which class is light is unverified (assumed: the brighter; clear glass over a dark "
                        "backdrop or a marked light bead breaks this), confidence at most "
                        f"{identity_prior * max_conf + (1 - identity_prior) * (1 - max_conf):.2f}")
    checks.update(identity=identity, identity_verified=verified, ok=not problems, problems=problems)
    if warn:
        for msg in problems:
            warnings.warn(f"species labels without references: {msg}; give pure heavy/light reference images",
                          SpeciesWarning, stacklevel=2)
    # the classifier: the mixture components, class 1 = light; the weights in the intercept
    d2, _ = _qda_terms(z, params)
    d2_max = [float(1.33 * np.quantile(d2[lab == bool(c), c], 0.999)) if np.any(lab == bool(c)) else np.inf
              for c in (0, 1)]
    if bright_is == "heavy":
        params, wt, d2_max = params[::-1], wt[::-1], d2_max[::-1]
    max_conf = min(float(max_conf), 1.0 - 1.0 / (2.0 * len(z)))
    clf = SpeciesClassifier(float(diameter_px), center, scale, tuple(params), (1.0, float(np.log(wt[1] / wt[0]))),
                            float(max_conf), tuple(d2_max), float("nan"),
                            (int(round(wt[0] * len(z))), int(round(wt[1] * len(z)))),
                            "unsupervised", ("heavy", "light"),
                            {"checks": checks, "identity_prior": 1.0 if verified else float(identity_prior)})
    return clf, checks


# --- applying it ----------------------------------------------------------------

def label_frame(frame: np.ndarray, features_df: pd.DataFrame, classifier: SpeciesClassifier,
                diameter_px: float | None = None) -> pd.DataFrame:
    """Species and confidence of the located beads of one frame.

    Parameters
    ----------
    frame : ndarray
        The grey frame the beads were located in.
    features_df : DataFrame
        Located beads, with columns ``x, y`` (e.g. :func:`ptv.locate.locate_frame`).
    classifier : SpeciesClassifier
    diameter_px : float, optional
        Default: the classifier's.

    Returns
    -------
    DataFrame
        ``features_df`` with columns ``species`` (``"heavy"``/``"light"``), ``species_conf``
        (calibrated probability that the label is right) and ``p_light``.
    """
    d = classifier.diameter_px if diameter_px is None else diameter_px
    if not (d and math.isfinite(d)):
        raise InputError("label_frame: the bead diameter is unknown (pass diameter_px)")
    for c in ("x", "y"):
        if c not in features_df.columns:
            raise InputError(f"label_frame: features need column '{c}'")
    lab, conf, p = label_positions(frame, features_df["x"].to_numpy(float), features_df["y"].to_numpy(float),
                                   classifier, d)
    return features_df.assign(species=lab, species_conf=conf, p_light=p)


def label_positions(frame: np.ndarray, x, y, classifier: SpeciesClassifier,
                    diameter_px: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`label_frame` on position arrays (a streaming tracker's ``(n, 4)`` located rows):
    ``(species, species_conf, p_light)`` arrays."""
    d = classifier.diameter_px if diameter_px is None else diameter_px
    if not (d and math.isfinite(d)):
        raise InputError("label_positions: the bead diameter is unknown (pass diameter_px)")
    x = np.asarray(x, float).ravel()
    p = classifier.p_light(features_shifted(frame, x, y, d)) if x.size else np.zeros(0)
    light = p > 0.5
    return np.where(light, classifier.names[1], classifier.names[0]), np.where(light, p, 1 - p), p


def track_p_light(tracks: pd.DataFrame) -> pd.Series:
    """Probability that each track is a light bead: the mean of its rows' ``p_light``.

    The mean, not the product of the rows' odds: the frames of one bead are not independent
    looks at it (the same bead, the same neighbours, the same lighting), so multiplying them
    would claim a certainty the references never tested.
    """
    for c in ("particle", "p_light"):
        if c not in tracks.columns:
            raise InputError(f"track_p_light: tracks need column '{c}' (from label_frame / label_tracks)")
    return tracks.groupby("particle")["p_light"].mean()


def track_species(tracks: pd.DataFrame) -> pd.DataFrame:
    """One label per track from :func:`track_p_light`, on every row of the track.

    Rows without ``p_light`` (frames that were not labelled: a tracker may label every
    k-th frame only) get their track's label.  ``species_conf`` is the track's
    ``max(p, 1 - p)``; tracks with no labelled row get NaN and no species.
    """
    pt = track_p_light(tracks).reindex(tracks["particle"]).to_numpy()
    light = pt > 0.5
    species = np.where(np.isnan(pt), None, np.where(light, "light", "heavy"))
    return tracks.assign(species=species, species_conf=np.where(light, pt, 1 - pt))


def draw_track_species(tracks: pd.DataFrame, rng=None) -> pd.DataFrame:
    """One random labelling of the tracks: each track light with probability :func:`track_p_light`.

    For a segregation bootstrap that includes the labelling uncertainty: redraw the labels in
    every bootstrap replicate.  Returns ``tracks`` with ``species`` replaced (the same label
    on every row of a track) and ``species_conf`` set to 1.
    """
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    pt = track_p_light(tracks)
    light = pd.Series(gen.random(len(pt)) < pt.fillna(0.5).to_numpy(), index=pt.index)
    lt = light.reindex(tracks["particle"]).to_numpy()
    return tracks.assign(species=np.where(lt, "light", "heavy"), species_conf=1.0)


def label_tracks(tracks: pd.DataFrame, frames, classifier: SpeciesClassifier,
                 diameter_px: float | None = None) -> pd.DataFrame:
    """:func:`label_frame` over a tracks table (columns ``frame, x, y``).

    ``frames`` maps a frame index to its grey image: a sequence / array indexed by
    frame number, a dict, or a :class:`ptv.frames.Video` (read once, streamed).
    Rows of frames it does not hold keep NaN labels.
    """
    for c in ("frame", "x", "y"):
        if c not in tracks.columns:
            raise InputError(f"label_tracks: tracks need column '{c}'")
    d = classifier.diameter_px if diameter_px is None else diameter_px
    if not (d and math.isfinite(d)):
        raise InputError("label_tracks: the bead diameter is unknown (pass diameter_px)")
    x = tracks["x"].to_numpy(float)
    y = tracks["y"].to_numpy(float)
    p = np.full(len(tracks), np.nan)
    groups = tracks.groupby("frame").indices
    if hasattr(frames, "frames") and callable(frames.frames):
        it = frames.frames()
    elif isinstance(frames, dict):
        it = ((int(k), v) for k, v in frames.items())
    else:
        it = enumerate(frames)
    for i, img in it:
        idx = groups.get(i)
        if idx is not None and len(idx):
            p[idx] = classifier.p_light(features_shifted(img, x[idx], y[idx], d))
    light = p > 0.5
    species = np.where(np.isnan(p), None, np.where(light, classifier.names[1], classifier.names[0]))
    return tracks.assign(species=species, species_conf=np.where(light, p, 1 - p), p_light=p)
