"""Species labels without references: a two-class mixture of a video's own bead features.

:func:`learn_unsupervised` fits two Gaussian classes to the features of located beads
(:mod:`heapseg.species.features`), checks that they separate, that the labelled light
fraction near the inlet agrees with the feed's ``c0`` and that the brighter class can be
named, and warns (:class:`~heapseg.species.SpeciesWarning`) for each check that fails.
Pure heavy and light reference images (:func:`heapseg.ptv.train_from_references`) are
the better route; this one is the fallback.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from heapseg.errors import InputError
from heapseg.species.classifier import SpeciesClassifier, SpeciesWarning, _qda_terms
from heapseg.species.features import FEATURE_NAMES
from heapseg.species.threshold import _otsu, learn_species

__all__ = ["IDENTITY_PRIOR", "learn_unsupervised"]

#: Features whose mean is the grey level over the bead (its radial profile): the brightness
_BRIGHT_FEATURES = [FEATURE_NAMES.index(c) for c in ("centre", "ring1", "ring2")]


def _em2(z: np.ndarray, n_iter: int = 200, shrink: float = 0.2, tol: float = 1e-8):
    """Two-component Gaussian mixture by EM (full covariances, shrunk to the pooled one);
    initialised by splitting the first principal component at its Otsu threshold."""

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
    fit (:func:`heapseg.species.learn_species`), whose components give Ashman's D
    ``|mu1 - mu0| / sqrt((s0^2 + s1^2) / 2)`` and the overlap (mean smaller posterior); the
    worse of the two halves is returned.  A split of one continuous class (bead size,
    highlight position) overfits the direction on one half and does not carry to the other;
    a unimodal projection fits two overlapping components (small D)."""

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



#: Probability that the rule "the brighter class is the light species" is right, from the
#: synthetic looks (synthetic.looks, at located positions): it held on 10 of the 13 (it fails
#: for clear glass over a dark backdrop, and for a dark-banded light bead against a plain
#: heavy one).  Without references, and unless ``c0`` or the caller settles which class is
#: which, the unsupervised confidence includes this chance that the identity is wrong.
IDENTITY_PRIOR = 0.7



def _check_features(features, bright, identity_prior):
    """The finite rows of ``features`` and the mask of them, after the argument checks."""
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
    return f, fin


def _fit_mixture(f):
    """Standardise ``f`` and fit the two-class mixture, component 1 the brighter class.

    Returns ``(center, scale, z, params, wt, resp)``; brightness is the mean grey level over
    the bead (the radial profile :data:`_BRIGHT_FEATURES`)."""
    center = f.mean(axis=0)
    scale = f.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    z = (f - center) / scale
    params, wt, resp = _em2(z)
    lum = [float((params[c][0] * scale + center)[_BRIGHT_FEATURES].mean()) for c in (0, 1)]
    if lum[0] > lum[1]:
        params, wt, resp = params[::-1], wt[::-1], resp[:, ::-1]
    return center, scale, z, params, wt, resp


def _c0_check(c0, inlet, resp, bright_is, verified, identity, problems):
    """Light fraction near the inlet against the feed's ``c0``; may settle the identity.

    Returns ``(bright_is, verified, identity, updates)`` with ``updates`` the entries
    ``light_fraction``, ``c0_tolerance`` and ``c0_ok`` of the checks; appends to ``problems``."""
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
    if not c0_ok:
        problems.append(f"the labelled light fraction near the inlet {frac:.2f} disagrees with c0 {c0:.2f} "
                        f"(tolerance {tol:.2f}; a species-dependent detection rate also does this)")
    return bright_is, verified, identity, {"light_fraction": frac, "c0_tolerance": tol, "c0_ok": c0_ok}


def _brightness_check(f, lab, bright, min_brightness_d):
    """Do the two fitted classes differ in brightness?  Returns ``(bd, t_b, ok, lum_b)``.

    ``bd`` is d' of the mean grey level over the bead between the classes (clear glass over a
    dark backdrop against steel: 0.1-0.5 on the synthetic looks, where the brightness rule
    fails; 3.5-12 where the classes differ), ``t_b`` the difference of the class means in
    standard errors.  With ``bright`` given only the order of the means must be sure
    (``t_b >= 3``), else ``bd >= min_brightness_d``."""
    lum_b = f[:, _BRIGHT_FEATURES].mean(axis=1)
    both = lab.any() and (~lab).any()
    if both:
        bd = float(abs(lum_b[lab].mean() - lum_b[~lab].mean())
                   / max(math.sqrt(0.5 * (lum_b[lab].var() + lum_b[~lab].var())), 1e-12))
    else:
        bd = 0.0
    n1, n0 = max(int(lab.sum()), 1), max(int((~lab).sum()), 1)
    t_b = float(abs(lum_b[lab].mean() - lum_b[~lab].mean())
                / max(math.sqrt(lum_b[lab].var() / n1 + lum_b[~lab].var() / n0), 1e-12)) if both else 0.0
    ok = bool(t_b >= 3.0) if bright is not None else bool(bd >= min_brightness_d)
    return bd, t_b, ok, lum_b


def _make_classifier(z, params, wt, lab, bright_is, center, scale, diameter_px, max_conf, checks,
                     identity_prior):
    """The classifier from the mixture components: class 1 = light, the weights in the intercept."""
    d2, _ = _qda_terms(z, params)
    d2_max = [float(1.33 * np.quantile(d2[lab == bool(c), c], 0.999)) if np.any(lab == bool(c)) else np.inf
              for c in (0, 1)]
    if bright_is == "heavy":
        params, wt, d2_max = params[::-1], wt[::-1], d2_max[::-1]
    max_conf = min(float(max_conf), 1.0 - 1.0 / (2.0 * len(z)))
    return SpeciesClassifier(float(diameter_px), center, scale, tuple(params), (1.0, float(np.log(wt[1] / wt[0]))),
                             float(max_conf), tuple(d2_max), float("nan"),
                             (int(round(wt[0] * len(z))), int(round(wt[1] * len(z)))),
                             "unsupervised", ("heavy", "light"),
                             {"checks": checks, "identity_prior": identity_prior})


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
    f, fin = _check_features(features, bright, identity_prior)
    center, scale, z, params, wt, resp = _fit_mixture(f)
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
        bright_is, verified, identity, upd = _c0_check(c0, inlet, resp, bright_is, verified, identity, problems)
        checks.update(upd)
    bd, t_b, brightness_ok, lum_b = _brightness_check(f, lab, bright, min_brightness_d)
    checks.update(brightness_d=bd, brightness_ok=brightness_ok)
    if not identity.startswith("from c0") and not brightness_ok:
        problems.append(f"which class is light cannot be told by brightness: the two classes are about equally "
                        f"bright (mean grey {lum_b[~lab].mean():.2f} and {lum_b[lab].mean():.2f} of full scale, "
                        f"d' {bd:.2f}"
                        + (f" < {min_brightness_d:g})" if bright is None else f", {t_b:.1f} standard errors)"))
    if not verified:
        problems.append("which class is light is unverified (assumed: the brighter; clear glass over a dark "
                        "backdrop or a marked light bead breaks this), confidence at most "
                        f"{identity_prior * max_conf + (1 - identity_prior) * (1 - max_conf):.2f}")
    checks.update(identity=identity, identity_verified=verified, ok=not problems, problems=problems)
    if warn:
        for msg in problems:
            warnings.warn(f"species labels without references: {msg}; give pure heavy/light reference images",
                          SpeciesWarning, stacklevel=2)
    clf = _make_classifier(z, params, wt, lab, bright_is, center, scale, diameter_px, max_conf, checks,
                           1.0 if verified else float(identity_prior))
    return clf, checks
