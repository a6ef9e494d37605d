"""The simplest species model: one appearance value per bead split by a threshold.

:func:`learn_species` fits a two-Gaussian mixture (Otsu's threshold, then EM) to the
values; :func:`label_species` labels beads with it and gives each label's posterior.
The tracker uses it when no classifier is given.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from heapseg.errors import InputError

__all__ = ["SpeciesModel", "learn_species", "label_species"]



@dataclass(frozen=True)
class SpeciesModel:
    """Two-class appearance model: two Gaussians in the feature ``appearance``.

    Parameters
    ----------
    threshold : float
        Appearance value above which a bead is of the brighter class.
    mu, sigma, weight : (float, float)
        Means, standard deviations and weights of the (dark, bright) classes.
    bright : str
        Species name of the brighter class (``"light"`` for ceramic or glass
        against steel).
    dark : str
        Species name of the other class.
    meta : dict
        Notes of the fit (``single_class`` when one class only was found).
    """

    threshold: float
    mu: tuple = (0.0, 1.0)        # (dark, bright) class means
    sigma: tuple = (1.0, 1.0)
    weight: tuple = (0.5, 0.5)
    bright: str = "light"
    dark: str = "heavy"
    meta: dict = field(default_factory=dict, compare=False)

    def to_dict(self) -> dict:
        return {"threshold": self.threshold, "mu": list(self.mu), "sigma": list(self.sigma),
                "weight": list(self.weight), "bright": self.bright, "dark": self.dark}



def _otsu(values: np.ndarray, nbins: int = 256) -> float:
    hist, edges = np.histogram(values, bins=nbins)
    centres = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mt = m0[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 / w0[-1] - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1
    return float(centres[int(np.argmax(between))])



def learn_species(appearance, bright: str = "light", dark: str = "heavy", n_iter: int = 30) -> SpeciesModel:
    """Learn the two-class threshold from feature appearances (Otsu, then 2-Gaussian EM).

    Parameters
    ----------
    appearance : array_like
        One appearance value per bead (non-finite values are dropped).
    bright, dark : str
        Species names of the brighter and the darker class.
    n_iter : int
        EM iterations.

    Returns
    -------
    SpeciesModel
        The threshold is where the weighted class posteriors are equal.

    Raises
    ------
    heapseg.errors.InputError
        With fewer than 10 finite values.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> v = np.r_[rng.normal(0.2, 0.02, 200), rng.normal(0.8, 0.02, 200)]
    >>> m = learn_species(v)
    >>> 0.4 < m.threshold < 0.6, [round(float(u), 1) for u in m.mu]
    (True, [0.2, 0.8])
    """
    v = np.asarray(appearance, dtype=float)
    v = v[np.isfinite(v)]
    if v.size < 10:
        raise InputError("too few particles to learn the species threshold")
    thr = _otsu(v)
    lo, hi = v[v <= thr], v[v > thr]
    if lo.size < 2 or hi.size < 2:
        s = float(np.std(v)) or 1.0
        return SpeciesModel(thr, (thr - s, thr + s), (s, s), (0.5, 0.5), bright, dark,
                            meta={"single_class": True})
    mu = np.array([lo.mean(), hi.mean()])
    sg = np.array([lo.std() + 1e-6, hi.std() + 1e-6])
    wt = np.array([lo.size, hi.size], float) / v.size
    for _ in range(n_iter):  # EM on a 1D two-Gaussian mixture
        pdf = wt / sg * np.exp(-0.5 * ((v[:, None] - mu) / sg) ** 2)
        resp = pdf / np.maximum(pdf.sum(axis=1, keepdims=True), 1e-300)
        nk = resp.sum(axis=0) + 1e-9
        mu = (resp * v[:, None]).sum(axis=0) / nk
        sg = np.sqrt((resp * (v[:, None] - mu) ** 2).sum(axis=0) / nk) + 1e-6
        wt = nk / nk.sum()
    if mu[0] > mu[1]:
        mu, sg, wt = mu[::-1], sg[::-1], wt[::-1]
    # threshold where the weighted posteriors are equal, between the means
    grid = np.linspace(mu[0], mu[1], 512)
    pdf = wt / sg * np.exp(-0.5 * ((grid[:, None] - mu) / sg) ** 2)
    thr = float(grid[np.argmin(np.abs(pdf[:, 0] - pdf[:, 1]))])
    return SpeciesModel(thr, tuple(mu), tuple(sg), tuple(wt), bright, dark)



def label_species(appearance, model: SpeciesModel) -> tuple[np.ndarray, np.ndarray]:
    """Species names and confidences (posterior probability of the chosen class).

    Parameters
    ----------
    appearance : array_like
        One appearance value per bead.
    model : SpeciesModel
        From :func:`learn_species`.

    Returns
    -------
    names : ndarray of str
        ``model.bright`` above the threshold, ``model.dark`` otherwise.
    conf : ndarray
        Posterior probability of the chosen class.
    """
    v = np.asarray(appearance, dtype=float)
    mu = np.asarray(model.mu)
    sg = np.asarray(model.sigma)
    wt = np.asarray(model.weight)
    z = -0.5 * ((v[:, None] - mu) / sg) ** 2 + np.log(wt / sg)
    z -= z.max(axis=1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=1, keepdims=True)
    is_bright = v > model.threshold
    conf = np.where(is_bright, p[:, 1], p[:, 0])
    names = np.where(is_bright, model.bright, model.dark)
    return names, conf
