"""Species labels from per-bead appearance features, learned from pure references and checked.

One scalar (the grey level at a bead's centre, the ``appearance`` column of
:data:`heapseg.ptv.locate.FEATURE_COLUMNS`) does not separate every pair of bead looks:
clear glass shows what lies behind it, with a bright rim, a caustic opposite the light
and its own highlight, and its centre can be darker or brighter than a steel bead's
depending on the backdrop.  This module measures a vector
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

**With references** (:func:`heapseg.ptv.train_from_references`): beads in images of a pure heavy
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

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from heapseg.errors import HeapsegWarning, InputError
from heapseg.species.features import FEATURE_NAMES, features_shifted

__all__ = ["SpeciesWarning", "SpeciesClassifier", "reliability_table", "fit_classifier",
           "label_frame", "label_positions"]


class SpeciesWarning(HeapsegWarning):
    """Species labels that cannot be trusted (one line naming the problem)."""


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

    Build it with :func:`heapseg.ptv.train_from_references` / :func:`fit_classifier` or
    :func:`learn_unsupervised`; apply it with :meth:`predict`, :func:`label_frame`.

    Parameters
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
    """Calibration check: per confidence bin the count, mean confidence and fraction correct.

    Parameters
    ----------
    conf : array_like
        Confidences of the chosen labels, in [0.5, 1].
    correct : array_like of bool
        Whether each label is right.
    edges : sequence of float
        Bin edges of the confidence (the last bin closed).

    Returns
    -------
    rows : list of dict
        Per bin ``conf_lo, conf_hi, n, mean_conf, accuracy`` (NaN for empty bins).

    Examples
    --------
    >>> rows = reliability_table([0.6, 0.95, 0.98], [True, True, False], edges=(0.5, 0.9, 1.0))
    >>> [(r["n"], r["accuracy"]) for r in rows]
    [(1, 1.0), (2, 0.5)]
    """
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
        Bead diameter the features were measured at, pixels.
    k : int
        Folds of the stratified cross-validation (accuracy and calibration data).
    shrink : float
        Weight of the pooled covariance in each class's covariance (0 = QDA, 1 = LDA).
    seed : int
        Fold assignment.

    Returns
    -------
    SpeciesClassifier
        ``kind="references"``, with ``cv_accuracy`` (k-fold) and the out-of-fold
        reliability table in ``meta``.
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
    return replace(clf, params=tuple(params))


# --- references -----------------------------------------------------------------


# --- without references ---------------------------------------------------------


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
    """:func:`label_frame` on position arrays (a streaming tracker's located rows).

    Parameters
    ----------
    frame : ndarray
        Grey image.
    x, y : array_like
        Bead centres, pixels.
    classifier : SpeciesClassifier
        The trained classifier.
    diameter_px : float, optional
        Bead diameter (default the classifier's).

    Returns
    -------
    species : ndarray of str
        ``classifier.names`` entry of each bead.
    species_conf : ndarray
        Confidence of the chosen label, ``max(p, 1 - p)``.
    p_light : ndarray
        Probability that the bead is light.

    Raises
    ------
    heapseg.errors.InputError
        If the bead diameter is unknown.
    """
    d = classifier.diameter_px if diameter_px is None else diameter_px
    if not (d and math.isfinite(d)):
        raise InputError("label_positions: the bead diameter is unknown (pass diameter_px)")
    x = np.asarray(x, float).ravel()
    p = classifier.p_light(features_shifted(frame, x, y, d)) if x.size else np.zeros(0)
    light = p > 0.5
    return np.where(light, classifier.names[1], classifier.names[0]), np.where(light, p, 1 - p), p


