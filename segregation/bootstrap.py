"""The bootstrap over tracks of the segregation fits (paper §3c: the interval of S_D).

Tracks, not samples, are resampled: the displacements of one track share its velocity
memory and its label.  With uncertain labels the interval spans two estimators run on the
same replicates -- the labels, and their probabilities taken at their word -- so it widens
the less sure the labels are.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ["bootstrap_interval"]


def bootstrap_interval(fit, n_tracks: int, n_boot: int, conf: float, seed: int = 0,
                       soft: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Percentile interval of ``fit(r, soft)`` over ``n_boot`` replicates of track weights ``r``.

    Parameters
    ----------
    fit : callable
        ``fit(r, soft) -> ndarray``: the estimates for track weights ``r`` (length
        ``n_tracks``, each track's multiplicity in the replicate); ``soft`` selects the
        label-probability estimator.
    n_tracks, n_boot : int
        Tracks, and replicates (fewer than 20: no interval, NaN).
    conf : float
        Confidence level.
    seed : int
        Seed (the interval is a pure function of the inputs).
    soft : bool
        Also run the label-probability estimator on every replicate; the interval spans both.

    Returns
    -------
    lo, hi : ndarray
        The lower and upper bounds of each estimate.
    """
    if int(n_boot) < 20:
        n = len(fit(np.ones(n_tracks), False))
        return np.full(n, np.nan), np.full(n, np.nan)
    rng = np.random.default_rng(seed)
    boot, boot_soft = [], []
    for _ in range(int(n_boot)):
        r = np.bincount(rng.integers(0, n_tracks, size=n_tracks), minlength=n_tracks).astype(float)
        b = fit(r, False)
        boot.append(b)
        boot_soft.append(fit(r, True) if soft else b)
    a = (1 - conf) / 2
    with warnings.catch_warnings():
        # an estimate that no replicate defines (a row of bins without data) stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = np.nanquantile(np.asarray(boot), [a, 1 - a], axis=0)
        if soft:
            lo_s, hi_s = np.nanquantile(np.asarray(boot_soft), [a, 1 - a], axis=0)
            lo, hi = np.fmin(lo, lo_s), np.fmax(hi, hi_s)
    return lo, hi
