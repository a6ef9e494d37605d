"""Species-resolved segregation velocity and the segregation length S_D from tracks.

The paper measured the density segregation velocity only in DEM (its Figure 7a):
per bin of the flowing layer, the segregation velocity of species i is its mean
normal velocity minus that of the mixture, ``w_s,i = w_i - w`` (§1, eq. 1.1), and
it is linear in the local shear rate times the local concentration of the other
species (eq. 3.3)::

    w_s,i = S_D,i * gamma_dot * (1 - c_i),   S_D,l > 0 (light rises), S_D,h < 0,

with ``S_D = (|S_D,l| + |S_D,h|) / 2`` the model's segregation length (§4a,
``Lambda = S_D L / delta**2``) and ``S_D / d = C ln R_D`` (eq. 3.4, C = 0.081).
This module measures all of it from the tracks of ``heap-ptv track``
(``tracks.csv.gz``: ``frame, particle, xs, zs, species, species_conf`` in the
rising surface frame) and its ``kinematics.json``.

Estimator, in short (details and the experiment it needs in ``docs/segregation.md``):

* The segregation velocity is the species' *drift* (eq. 3.3), not its flux velocity
  ``w + w_s,i - D d(ln c_i)/dz``, which is what a grain's mean velocity where it is
  measures when its velocity has memory (and which vanishes where segregation and
  diffusion balance).  Default (``drift="auto"``): the Fick-corrected drift -- one-frame
  displacements binned at their midpoint (the flux velocity whatever the memory, and no
  localisation bias) plus ``D d(ln c_i)/dz``, D per depth slab from the kinematics, the
  concentration gradient from the species' detections at the bins' z edges.  Without a
  D: displacements over three correlation times (``drift="lag"``, reads low by ~tau/lag of
  the diffusive term); ``drift="flux"``: the former one-frame estimator.
* The local light concentration is the ratio of species counts corrected by the
  per-species detection probability measured on the data (from the gaps inside
  tracks, or from the inlet flux ratio when the feed concentration is known).
* The mixture velocity is the concentration-weighted mean, ``w = c_l w_l + c_h w_h``,
  so ``w_s,l = c_h (w_l - w_h)`` and ``w_s,h = -c_l (w_l - w_h)``: what is measured
  is the velocity *difference* between species in the same bin, which is
  independent of the rising frame, of the surface detection and of drift terms
  common to both species (a diffusivity gradient, the mean normal flow of eq. 3.2).
* The shear rate is ``gamma_dot = (k/delta) u`` from the fitted exponential
  profile (eq. 3.1) averaged over the samples of each bin.
* The fits through the origin are weighted least squares over bins; the confidence
  intervals come from a bootstrap over whole tracks (a track's velocities are
  correlated in time, so resampling points would understate the error).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from heapseg.errors import HeapsegWarning, InputError, check_positive
from heapseg.io import to_jsonable
from heapseg.segregation.bootstrap import bootstrap_interval
from heapseg.species.rule import track_label, track_p_light

__all__ = ["SPECIES", "C_PAPER", "DRIFTS", "SegregationWarning", "SegregationResult", "detection_probability",
           "correlation_time", "measure_segregation", "asymmetry_curve", "density_constant",
           "summary_line"]

SPECIES = ("light", "heavy")
C_PAPER = 0.081  # eq. (3.4)


class SegregationWarning(HeapsegWarning):
    """The fit is not significant (video too short or layer too thin)."""


@dataclass(frozen=True)
class SegregationResult:
    """What :func:`measure_segregation` measured.

    Lengths are in the length unit of the tracks (m or px), velocities in that
    unit per time unit of the kinematics (s or frame).

    Attributes
    ----------
    sd : float
        ``S_D = (S_D,l - S_D,h) / 2``: equals ``(|S_D,l| + |S_D,h|)/2`` of §4a when
        the signs are the physical ones; kept signed so that its interval can
        contain 0 when there is no segregation.
    sd_light, sd_heavy : float
        Slopes of ``w_s,i`` against ``gamma_dot (1 - c_i)`` through the origin.
    sd_ci, sd_light_ci, sd_heavy_ci : tuple of float
        Bootstrap confidence intervals (level ``conf``) over tracks.
    sd_c_coef : tuple of float
        ``(s0, s1)`` of the concentration-dependent ``S_D(c) = s0 + s1 (c - 1/2)``,
        c the local light concentration (§4c, Figure 13); see :meth:`sd_of_c`.
    sd_c_ci : tuple of tuple
        Intervals of ``s0`` and ``s1``.
    significant : bool
        True when the interval of S_D excludes 0.
    precise : bool
        Significant and the interval's half-width below half of |S_D| (else the warning
        says "poorly determined" with the relative half-width).
    drift, lag : str, int
        How the normal velocities were formed (``"fick"``, ``"lag"``, ``"flux"``) and their lag.
    by_depth : DataFrame
        S_D,l and S_D,h per row of bins (``z``) with their intervals, and their mean ``sd``.
    D_source : str or None
        Where the Fick drift's D came from.
    bins : pandas.DataFrame
        One row per (bin, species): ``x, z`` (bin centre), ``species``, ``n``
        (displacements), ``c_light`` (corrected light concentration), ``c`` (that of
        the row's species), ``u`` (mixture) and ``u_i`` (species) streamwise
        velocity, ``u_fit`` (eq. 3.1 at the centre), ``gamma_dot``, ``w_i``
        (species normal velocity, rising frame), ``w_mix``, ``w_s = w_i - w_mix``,
        ``w_s_se``, ``X = gamma_dot (1 - c_i)`` and ``used`` (the bins of the fit).
    efficiency : dict
        Detection probability per species and how it was measured.
    sd_corrected : float
        S_D with the labels' stated uncertainty corrected for (the species means from
        ``E[w] = q w_l + (1 - q) w_h``, ``q`` a track's ``p_light``; docs/segregation.md);
        equal to ``sd`` when every label is sure (NaN without ``p_light``).
    label_error : float
        The labels' expected fraction wrong, ``mean min(q, 1 - q)`` over the tracks.
    """

    sd: float
    sd_light: float
    sd_heavy: float
    sd_ci: tuple
    sd_light_ci: tuple
    sd_heavy_ci: tuple
    sd_c_coef: tuple
    sd_c_ci: tuple
    significant: bool
    bins: pd.DataFrame = field(repr=False)
    efficiency: dict = field(default_factory=dict)
    n_tracks: int = 0
    n_samples: int = 0
    n_boot: int = 0
    conf: float = 0.95
    warning: str | None = None
    delta: float = float("nan")
    L: float = float("nan")
    bin_lag: int = 1
    tau: float | None = None
    sd_corrected: float = float("nan")
    label_error: float = 0.0
    drift: str = "flux"
    lag: int = 1
    precise: bool = True
    by_depth: pd.DataFrame | None = field(default=None, repr=False)
    D_source: str | None = None

    def sd_of_c(self, c):
        """Segregation length as a function of the local light concentration.

        ``S_D(c) = s0 + s1 (c - 1/2)``, clipped at 0, in the length unit of the
        tracks.  For the model (eq. 4.2) use ``Lambda(c) = S_D(c) L / delta**2``
        (see :meth:`lam_of_c`).
        """
        s0, s1 = self.sd_c_coef
        return np.maximum(s0 + s1 * (np.asarray(c, dtype=float) - 0.5), 0.0)

    def lam_of_c(self, c):
        """``Lambda(c) = S_D(c) L / delta**2`` (§4a), dimensionless, for ``model.solve``."""
        return self.sd_of_c(c) * self.L / self.delta ** 2

    @property
    def lam(self) -> float:
        """Constant ``Lambda = S_D L / delta**2``."""
        return self.sd * self.L / self.delta ** 2

    def to_dict(self) -> dict:
        """:meth:`summary` (``kinematics.json["segregation"]`` holds it, with the inputs)."""
        return self.summary()

    def summary(self) -> dict:
        """Plain-number summary (JSON-ready)."""
        return {
            "S_D": self.sd, "S_D_light": self.sd_light, "S_D_heavy": self.sd_heavy,
            "S_D_ci": list(self.sd_ci), "S_D_light_ci": list(self.sd_light_ci),
            "S_D_heavy_ci": list(self.sd_heavy_ci),
            "S_D_c_coef": list(self.sd_c_coef), "S_D_c_ci": [list(v) for v in self.sd_c_ci],
            "S_D_significant": self.significant, "S_D_conf": self.conf,
            "S_D_n_tracks": self.n_tracks, "S_D_n_samples": self.n_samples,
            "S_D_n_boot": self.n_boot, "S_D_warning": self.warning,
            "detection_probability": self.efficiency,
            "Lambda": self.lam,
            "S_D_bin_lag_frames": self.bin_lag, "S_D_correlation_time_frames": self.tau,
            "S_D_label_corrected": self.sd_corrected, "S_D_label_error": self.label_error,
            "S_D_drift": self.drift, "S_D_lag_frames": self.lag, "S_D_precise": self.precise,
            "S_D_D_source": self.D_source,
            "S_D_by_depth": (None if self.by_depth is None
                             else to_jsonable(self.by_depth.to_dict(orient="list"))),
        }


# --------------------------------------------------------------------------- inputs

def _entries(t, b, B: int, vals: list):
    """Sums of ``vals`` per (track, bin) pair present: ``(track, bin, [sums])``."""
    key = np.asarray(t, np.int64) * B + np.asarray(b, np.int64)
    uk, inv = np.unique(key, return_inverse=True)
    return (uk // B).astype(np.intp), (uk % B).astype(np.intp), [np.bincount(inv, v, minlength=len(uk))
                                                                  for v in vals]


def _check_tracks(tracks) -> pd.DataFrame:
    if not isinstance(tracks, pd.DataFrame):
        raise InputError("tracks must be a pandas DataFrame")
    missing = [c for c in ("frame", "particle", "xs", "zs", "species") if c not in tracks.columns]
    if missing:
        raise InputError(f"tracks: missing column(s) {', '.join(missing)}")
    if len(tracks) == 0:
        raise InputError("tracks: no rows")
    return tracks


def detection_probability(tracks: pd.DataFrame) -> dict:
    """Per-species probability that a particle is detected in a frame.

    Measured from the gaps inside tracks (trackpy links across missed frames with
    ``memory``): ``p_i = (detections) / (frames spanned)`` summed over the tracks of
    species i.  Counts per bin are ``p_i`` times the true numbers, so only the
    ratio ``p_l / p_h`` corrects the concentration.  Without linker memory there
    are no gaps and both are 1 (no correction): then give the feed concentration
    to :func:`measure_segregation` (``c_feed``) for the inlet-flux calibration.

    Parameters
    ----------
    tracks : DataFrame
        ``particle, frame, species`` (+ ``species_conf``).

    Returns
    -------
    dict
        ``{"light": p_l, "heavy": p_h}``.
    """
    tracks = _check_tracks(tracks)
    sp = track_label(tracks)
    g = tracks.groupby("particle")["frame"]
    span = (g.max() - g.min() + 1).reindex(sp.index)
    obs = g.size().reindex(sp.index)
    out = {}
    for s in SPECIES:
        m = sp == s
        out[s] = float(obs[m].sum() / span[m].sum()) if m.any() else float("nan")
    return out


# --------------------------------------------------------------------------- samples

def _samples(tracks: pd.DataFrame, lag: int, bin_lag: int = 1, mid: bool = False):
    """Displacements over exactly ``lag`` frames and the position they are binned at.

    The displacement runs from frame ``t`` to ``t + lag``; it is binned at the
    track's position in frame ``t - bin_lag`` (``bin_lag = 0``: at its start), or with
    ``mid`` at its midpoint (the mean of its two positions).
    """
    t = tracks[["particle", "frame", "xs", "zs"]].dropna()
    t = t.sort_values(["particle", "frame"], kind="stable")
    pid = t["particle"].to_numpy()
    fr = t["frame"].to_numpy().astype(np.int64)
    x = t["xs"].to_numpy(float)
    z = t["zs"].to_numpy(float)
    # unique, sorted key per (particle, frame): particle codes are factorised to 0..T-1
    codes, uniq = pd.factorize(pid, sort=True)
    span = int(fr.max() - fr.min() + lag + bin_lag + 1)
    key = codes.astype(np.int64) * span + (fr - fr.min() + bin_lag)

    def find(target):
        j = np.minimum(np.searchsorted(key, target), len(key) - 1)
        return j, key[j] == target

    j, ok = find(key + lag)
    h, okh = find(key - bin_lag)
    ok &= okh
    i = np.nonzero(ok)[0]
    j, h = j[ok], h[ok]
    # normal position from frame t - bin_lag (independent of the displacement's errors and,
    # with bin_lag beyond the correlation time, of the velocity that brought the particle
    # there); streamwise position at the start t (the layer moves ~u bin_lag meanwhile)
    if mid:
        # the midpoint: its error (e_t + e_t+lag)/2 is uncorrelated with the displacement's
        # e_t+lag - e_t for equal, independent location errors, so no spurious drift
        return uniq, codes[i], 0.5 * (x[i] + x[j]), 0.5 * (z[i] + z[j]), (x[j] - x[i]), (z[j] - z[i])
    return uniq, codes[i], x[i], z[h], (x[j] - x[i]), (z[j] - z[i])


def _autocovariance(pid, fr, v, ok, max_lag: int):
    """``(C, se)`` for lags m = 2, 3, ...: the mean of ``v_t v_(t+m)`` over the pairs of rows m
    frames apart on one track (both ``ok``) and its standard error, up to ``max_lag`` or the
    last lag before one with fewer than 200 pairs.

    Rows sorted by track (``pid`` 0..T-1) and frame.  Each track is laid out on its own frame
    grid, ``max_lag`` empty slots after the one before, so the pairs m slots apart are the
    pairs m frames apart on one track: each lag is three dot products over that grid."""
    n = len(pid)
    new = np.r_[True, pid[1:] != pid[:-1]]
    starts = np.nonzero(new)[0]
    ends = np.r_[starts[1:], n] - 1
    f0 = fr[starts]
    span = fr[ends] - f0 + 1
    offset = np.r_[0, np.cumsum(span + max_lag)[:-1]]
    tix = np.cumsum(new) - 1
    pos = offset[tix] + (fr - f0[tix])
    size = int(offset[-1] + span[-1] + max_lag + 1)
    V = np.zeros(size)
    M = np.zeros(size)
    V[pos[ok]] = v[ok]
    M[pos[ok]] = 1.0
    V2 = V * V
    C, se = [], []
    for m in range(2, max_lag + 1):
        if m >= n:
            break
        cnt = float(np.dot(M[:-m], M[m:]))
        if cnt < 200:
            break
        mean = float(np.dot(V[:-m], V[m:])) / cnt
        var = max(float(np.dot(V2[:-m], V2[m:])) / cnt - mean * mean, 0.0)
        C.append(mean)
        se.append(math.sqrt(var) / math.sqrt(cnt))
    return C, se


def correlation_time(tracks: pd.DataFrame, max_lag: int = 80) -> float:
    """Correlation time of the normal fluctuation velocity, frames, from the tracks.

    One-frame normal velocities about the mean of their species and depth slab (a tenth of
    the tracks' depth range); their autocovariance ``C(m)`` along tracks for ``m >= 2``
    (location noise enters only ``m = 0, 1``), less its long-lag level (the slow spread of
    mean velocities within a slab), is fitted by ``C(2) e^{-(m-2)/τ}`` (an
    Ornstein-Uhlenbeck velocity) over the lags where it exceeds a fifth of ``C(2)``.
    0 when ``C(2)`` is not above its sampling error (fresh steps).

    Parameters
    ----------
    tracks : DataFrame
        ``particle, frame, zs`` (+ ``species``).
    max_lag : int
        Longest lag of the autocovariance, frames.

    Returns
    -------
    float
        τ in frames (0 for fresh steps).
    """
    cols = ["particle", "frame", "zs"] + (["species"] if "species" in tracks.columns else [])
    t = tracks[cols].dropna(subset=["particle", "frame", "zs"]).sort_values(["particle", "frame"], kind="stable")
    pid = pd.factorize(t["particle"].to_numpy(), sort=True)[0].astype(np.int64)
    fr = t["frame"].to_numpy().astype(np.int64)
    z = t["zs"].to_numpy(float)
    if len(z) < 200:
        return 0.0
    nxt = np.r_[(pid[1:] == pid[:-1]) & (fr[1:] == fr[:-1] + 1), False]
    v = np.where(nxt, np.r_[z[1:] - z[:-1], 0.0], np.nan)
    lo, hi = np.nanquantile(z, [0.05, 0.95])
    slab = np.clip(((z - lo) / max(hi - lo, 1e-9) * 10).astype(int), 0, 9)
    if "species" in t.columns:
        slab = slab + 10 * (t["species"].to_numpy() == "light")
    ok = np.isfinite(v)
    mean = np.bincount(slab[ok], weights=v[ok], minlength=20) / np.maximum(np.bincount(slab[ok], minlength=20), 1)
    v = v - mean[slab]
    ok = ok & np.isfinite(v)
    C, se = _autocovariance(pid, fr, np.where(ok, v, 0.0), ok, max_lag)
    if len(C) < 8:
        return 0.0
    C = np.asarray(C)
    tail = C[int(0.75 * len(C)):]
    c_inf = float(np.median(tail))
    Cc = C - c_inf
    if not Cc[0] > 3 * se[0]:
        return 0.0
    m = np.arange(2, 2 + len(C), dtype=float)
    use = np.nonzero(Cc > 0.2 * Cc[0])[0]
    use = use[use == np.arange(use.size)]             # the leading run only
    if use.size < 2:
        return 0.5
    slope = np.polyfit(m[use] - 2, np.log(Cc[use] / Cc[0]), 1)[0]
    return float(-1.0 / slope) if slope < 0 else float(max_lag)


# --------------------------------------------------------------------------- core

def _species_code(species):
    """0 for light, 1 for heavy, -1 for unlabelled."""
    species = np.asarray(species, dtype=object)
    return np.where(species == "light", 0, np.where(species == "heavy", 1, -1))


def _wls_origin(X, y, wt):
    den = np.sum(wt * X * X, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sum(wt * X * y, axis=-1) / den


@dataclass(frozen=True)
class _Layer:
    """The validated kinematics and binning of :func:`measure_segregation`."""

    delta: float
    k: float
    us0: float
    us1: float
    L: float
    lag: int
    dx: float
    dz: float


def _layer(tracks, kin, lag, dx, dz, conf, n_boot, shear) -> _Layer:
    """Check the kinematics and the options; the bins' sizes (default ``L/8``, ``delta/8``)."""
    for key in ("delta", "k", "us_inlet", "us_slope"):
        if kin.get(key) is None or not math.isfinite(float(kin[key])):
            raise InputError(f"kinematics: '{key}' missing or not finite")
    delta = check_positive(kin["delta"], "kinematics delta")
    kk = check_positive(kin["k"], "kinematics k")
    L = kin.get("L")
    if L is None or not math.isfinite(float(L)) or float(L) <= 0:
        L = float(tracks["xs"].max())
    L = float(L)
    if not 0.0 < float(conf) < 1.0:
        raise InputError(f"conf must be in (0, 1), got {conf}")
    if int(n_boot) < 0:
        raise InputError(f"n_boot must be >= 0, got {n_boot}")
    lag = int(lag)
    if lag < 1:
        raise InputError(f"lag must be >= 1, got {lag}")
    dx = L / 8 if dx is None else check_positive(dx, "dx")
    dz = delta / 8 if dz is None else check_positive(dz, "dz")
    if shear not in ("fit", "binned"):
        raise InputError(f"shear must be 'fit' or 'binned', got {shear!r}")
    return _Layer(delta, kk, float(kin["us_inlet"]), float(kin["us_slope"]), L, lag, dx, dz)


def _bin_lag_of(tracks, bin_lag):
    """``(bin_lag, tau)``: the bin lag in frames; with ``"auto"`` three correlation times.

    Correlated steps: the velocity of a particle binned where it is now still carries the
    velocity that brought it there -- in a concentration gradient the species' diffusive
    counter-flux, which cancels its segregation drift in steady state.  ``"auto"`` bins at
    a position three correlation times earlier, when that memory is gone (e^-3)."""
    tau_c = None
    if isinstance(bin_lag, str):
        if bin_lag != "auto":
            raise InputError(f"bin_lag must be a number of frames or 'auto', got {bin_lag!r}")
        tau_c = correlation_time(tracks)
        bin_lag = max(1, int(math.ceil(3.0 * tau_c)))
    bin_lag = int(bin_lag)
    if bin_lag < 0:
        raise InputError(f"bin_lag must be >= 0, got {bin_lag}")
    return bin_lag, tau_c


@dataclass
class _Design:
    """Per (track, bin) sums of the samples and of the detections, and per-track counts:
    everything a bootstrap replicate re-weights (by tracks)."""

    nxb: int
    nzb: int
    B: int
    T: int
    xe: np.ndarray
    ze: np.ndarray
    dz_eff: float
    e_t: np.ndarray     # samples: track and bin of each (track, bin) entry, sums E
    e_b: np.ndarray
    E: list
    d_t: np.ndarray     # detections: track and bin of each entry, counts E_det
    d_b: np.ndarray
    E_det: np.ndarray
    span_t: np.ndarray  # frames spanned and detections per track (detection probability)
    obs_t: np.ndarray
    q_t: np.ndarray     # P(light) per track (NaN unlabelled)
    n_samples: int
    D_bin: np.ndarray | None = None  # normal diffusivity per bin (the Fick drift), None: w_i - w
    f_t: np.ndarray | None = None    # detections in thin slices about the bins' z edges (Fick drift)
    f_s: np.ndarray | None = None
    F_det: np.ndarray | None = None
    h_edge: float = 0.0

    @property
    def q_soft(self):
        return np.nan_to_num(self.q_t)

    @property
    def q_hard(self):
        return (self.q_soft > 0.5).astype(float)

    @property
    def lab_t(self):
        return np.isfinite(self.q_t).astype(float)

    @property
    def logit_q(self):
        q = self.q_soft
        return np.log(np.clip(q, 1e-12, 1.0)) - np.log(np.clip(1.0 - q, 1e-12, 1.0))


def _design(tracks, lay: _Layer, bin_lag: int, sp_track, dt: float, mid: bool = False,
            d_of_z=None) -> _Design:
    """The samples (displacements over ``lag`` frames binned at ``bin_lag``, or at their
    midpoint) and detections of the flowing layer (0 < x < L, -delta < z < 0) summed per
    (track, bin); ``d_of_z``: D at the bins' depths (callable) for the Fick drift."""
    uniq, code, x, z, ddx, ddz = _samples(tracks, lay.lag, bin_lag, mid=mid)
    if len(code) == 0:
        raise InputError(f"tracks: no displacement over {lay.lag} frame(s); tracks too short")
    q_t = track_p_light(tracks, sp_track).reindex(uniq).to_numpy(float)  # P(light) per track
    s_idx = np.where(np.isfinite(q_t), 0, -1)[code]  # (-1: unlabelled, left out)
    u = ddx / (lay.lag * dt)
    w = ddz / (lay.lag * dt)
    nxb = max(1, int(round(lay.L / lay.dx)))
    nzb = max(1, int(round(lay.delta / lay.dz)))
    xe = np.linspace(0.0, lay.L, nxb + 1)
    ze = np.linspace(-lay.delta, 0.0, nzb + 1)
    ix = np.searchsorted(xe, x, side="right") - 1
    iz = np.searchsorted(ze, z, side="right") - 1
    inside = (ix >= 0) & (ix < nxb) & (iz >= 0) & (iz < nzb) & (s_idx >= 0)
    if not inside.any():
        raise InputError("tracks: no displacement inside the flowing layer (0<x<L, -delta<z<0)")
    b = ix * nzb + iz
    B = nxb * nzb
    # fitted shear rate gamma_dot = (k/delta) u_s(x) e^{k z/delta}   (eqs. 3.1, 3.3)
    us = np.clip(lay.us0 + lay.us1 * x[inside], 0.0, None)
    gam = lay.k / lay.delta * us * np.exp(lay.k * z[inside] / lay.delta)
    wi, ui = w[inside], u[inside]
    # per (track, bin) sums of the samples: count, w, w^2, gamma_dot, u
    e_t, e_b, E = _entries(code[inside], b[inside], B, [np.ones_like(wi), wi, wi * wi, gam, ui])
    # concentration from detections (positions), not from displacement pairs, whose
    # number goes as p_i**2 for a per-frame detection probability p_i
    tcode_d = pd.Index(uniq).get_indexer(tracks["particle"].to_numpy())
    xd, zd = tracks["xs"].to_numpy(float), tracks["zs"].to_numpy(float)
    ixd = np.searchsorted(xe, xd, side="right") - 1
    izd = np.searchsorted(ze, zd, side="right") - 1
    lab_d = np.isfinite(q_t[np.maximum(tcode_d, 0)])
    ok_d = (tcode_d >= 0) & (ixd >= 0) & (ixd < nxb) & (izd >= 0) & (izd < nzb) & lab_d
    d_t, d_b, (E_det,) = _entries(tcode_d[ok_d], (ixd * nzb + izd)[ok_d], B, [np.ones(int(ok_d.sum()))])
    # detection probability per track (gaps) as per-track sums, resampled with tracks
    g_fr = tracks.groupby("particle")["frame"]
    span_t = (g_fr.max() - g_fr.min() + 1).reindex(uniq).to_numpy(float)
    obs_t = g_fr.size().reindex(uniq).to_numpy(float)
    Dz = _Design(nxb, nzb, B, len(uniq), xe, ze, lay.delta / nzb, e_t, e_b, E, d_t, d_b, E_det,
                 span_t, obs_t, q_t, int(inside.sum()))
    if d_of_z is not None:
        zc = 0.5 * (ze[:-1] + ze[1:])
        Dz.D_bin = np.tile(np.asarray(d_of_z(zc), float), nxb)
        # thin slices (half a bin thick) centred on the z edges of the bins, per column: the
        # species' number densities at the edges (the Fick term of each bin, _fick_term)
        h = 0.5 * lay.delta / nzb
        j = np.rint((zd + lay.delta) / (lay.delta / nzb)).astype(np.int64)
        ok_f = ((tcode_d >= 0) & (ixd >= 0) & (ixd < nxb) & lab_d & (j >= 0) & (j <= nzb)
                & (np.abs(zd - (-lay.delta + j * lay.delta / nzb)) < 0.5 * h))
        Dz.f_t, Dz.f_s, (Dz.F_det,) = _entries(tcode_d[ok_f], (ixd * (nzb + 1) + j)[ok_f], nxb * (nzb + 1),
                                               [np.ones(int(ok_f.sum()))])
        Dz.h_edge = h
    return Dz


def _bin_q(D: _Design, r, soft):
    """q per entry of the samples and of the detections, moved to the bin's light fraction.

    Label uncertainty: which tracks are light is known only as a probability q (p_light).
    With ``soft``, q is read as the probability under equal priors (the references'
    balance) and moved to each bin's own light fraction of the detections (a few
    fixed-point steps)."""
    qt = D.q_soft if soft else D.q_hard
    qs, qd = qt[D.e_t], qt[D.d_t]
    if not soft:
        return qs, qd
    logit_q = D.logit_q
    rd = r[D.d_t] * D.E_det
    for _ in range(4):
        c = (np.bincount(D.d_b, rd * qd, minlength=D.B) + 0.5) / (np.bincount(D.d_b, rd, minlength=D.B) + 1.0)
        lc = np.log(c) - np.log1p(-c)
        sure_s, sure_d = (qt[D.e_t] == 0) | (qt[D.e_t] == 1), (qt[D.d_t] == 0) | (qt[D.d_t] == 1)
        qs = np.where(sure_s, qt[D.e_t], 1.0 / (1.0 + np.exp(-(logit_q[D.e_t] + lc[D.e_b]))))
        qd = np.where(sure_d, qt[D.d_t], 1.0 / (1.0 + np.exp(-(logit_q[D.d_t] + lc[D.d_b]))))
    return qs, qd


def _per_species(D: _Design, rs, qs, vals):
    """(B, 2) species means of ``vals`` (per-entry sums) given P(light) ``qs`` per entry: the
    least-squares solution of E[w] = q w_l + (1 - q) w_h over the bin's samples (unbiased
    for calibrated q), the counts the sums of q."""
    e_b, B = D.e_b, D.B
    cnt = rs * D.E[0]
    a = np.bincount(e_b, cnt * qs * qs, minlength=B)
    bb = np.bincount(e_b, cnt * qs * (1 - qs), minlength=B)
    c = np.bincount(e_b, cnt * (1 - qs) ** 2, minlength=B)
    n = np.stack([np.bincount(e_b, cnt * qs, minlength=B), np.bincount(e_b, cnt * (1 - qs), minlength=B)], 1)
    out = []
    det = a * c - bb * bb
    with np.errstate(invalid="ignore", divide="ignore"):
        # the samples' worth of each species' deconvolved mean: its variance is sigma^2 c/det
        # (light) and sigma^2 a/det (heavy), against sigma^2/n for sure labels
        n_eff = np.where((bb > 0)[:, None], np.stack([det / c, det / a], 1), n)
    for v in vals:
        m = np.stack([np.bincount(e_b, rs * v * qs, minlength=B),
                      np.bincount(e_b, rs * v * (1 - qs), minlength=B)], 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            hard = m / n
            dec = np.stack([(c * m[:, 0] - bb * m[:, 1]) / det, (a * m[:, 1] - bb * m[:, 0]) / det], 1)
        out.append(np.where((bb > 0)[:, None], dec, hard))
    return n, out, n_eff


def _evaluate(D: _Design, r, soft, efficiency, c_feed, shear) -> dict:
    """All bin quantities for track weights ``r`` (length T): counts, c_l (detections
    corrected for the detection probabilities), species mean w, w_s,i = w_i - w (eq. 3.3),
    the shear rate and X = γ̇ (1 - c_i); ``soft``: with the labels' probabilities."""
    qt = D.q_soft if soft else D.q_hard
    qs, qd = _bin_q(D, r, soft)
    rs = r[D.e_t]
    B, e_b, E = D.B, D.e_b, D.E
    n, (wm, m2, ui_b), n_eff = _per_species(D, rs, qs, [E[1], E[2], E[4]])
    n_all = np.bincount(e_b, rs * E[0], minlength=B)
    sg = np.bincount(e_b, rs * E[3], minlength=B)
    su = np.bincount(e_b, rs * E[4], minlength=B)
    rd = r[D.d_t] * D.E_det
    nd = np.stack([np.bincount(D.d_b, rd * qd, minlength=B), np.bincount(D.d_b, rd * (1 - qd), minlength=B)], 1)
    lab_t = D.lab_t
    if efficiency is not None:
        p = np.array([float(efficiency["light"]), float(efficiency["heavy"])])
    else:
        p = np.array([np.sum(r * D.obs_t * qs_) / max(np.sum(r * D.span_t * qs_), 1e-300)
                      for qs_ in (qt * lab_t, (1 - qt) * lab_t)])
    with np.errstate(invalid="ignore", divide="ignore"):
        nn = nd / p  # detections corrected for the detection probability
        if c_feed is not None and efficiency is None:
            # inlet column: light share of the flux sum(u) must be c_feed
            ubin = np.nan_to_num(ui_b)  # mean u per bin and species
            fl = (ubin * nd).reshape(D.nxb, D.nzb, 2)[0].sum(axis=0)  # (2,) flux of detections
            ratio = (fl[0] / fl[1]) * (1 - c_feed) / c_feed  # = p_l / p_h
            p = np.array([ratio, 1.0])
            nn = nd / p
        cl = nn[:, 0] / (nn[:, 0] + nn[:, 1])
        var = m2 - wm ** 2
        w_mix = cl * wm[:, 0] + (1 - cl) * wm[:, 1]
        if shear == "binned":
            # gamma_dot = du/dz of the binned mixture velocity, per streamwise column
            um = (su / n_all).reshape(D.nxb, D.nzb)
            gb = (np.gradient(um, D.dz_eff, axis=1) if D.nzb > 1 else np.full_like(um, np.nan)).ravel()
        else:
            gb = sg / n_all
        ws = wm - w_mix[:, None]
        fick = np.zeros(B)
        if D.D_bin is not None:
            # the bin-averaged velocity is the flux velocity w + w_s,i - D d(ln c_i)/dz; the drift
            # of eq. 3.3 adds the diffusive term back: w_s,l = c_h Δ, w_s,h = -c_l Δ with
            # Δ = (w_l - w_h) + D d ln(c_l/c_h)/dz (the detection probabilities cancel in the
            # gradient of the log ratio; +0.5 keeps empty bins finite)
            fick = D.D_bin * _fick_term(D, r, qt, nd)
            ws = ws + np.stack([(1 - cl) * fick, -cl * fick], axis=1)
        c_i = np.stack([cl, 1 - cl], axis=1)
        X = gb[:, None] * (1 - c_i)
    return dict(n=n, n_eff=n_eff, cl=cl, wm=wm, var=var, w_mix=w_mix, gb=gb, ws=ws, c_i=c_i, X=X, p=p,
                u=su / n_all, ui=ui_b, fick=fick)


def _fick_term(D: _Design, r, qt, nd) -> np.ndarray:
    """``G_l - G_h`` per bin, ``G_i`` the species-weighted bin mean of ``d ln c_i/dz``.

    ``<d ln rho_i/dz>_i = int d(rho_i)/dz dz / int rho_i dz = (rho_i(top) - rho_i(bottom)) / N_i``:
    the number densities at the bin's z edges (detections in slices half a bin thick about
    them) over the bin's count -- exact for any profile inside the bin, where the gradient of
    the log of bin-averaged counts flattens a profile steeper than a bin.  The detection
    probability and the total density (a term common to both species) cancel."""
    nz1 = D.nzb + 1
    rf = r[D.f_t] * D.F_det
    q = qt[D.f_t]
    M = D.nxb * nz1
    rho = np.stack([np.bincount(D.f_s, rf * q, minlength=M), np.bincount(D.f_s, rf * (1 - q), minlength=M)],
                   1).reshape(D.nxb, nz1, 2) / D.h_edge
    drho = (rho[:, 1:, :] - rho[:, :-1, :]).reshape(D.B, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        G = drho / nd
    return np.nan_to_num(G[:, 0] - G[:, 1])


def _used_and_weights(full, nzb, min_count, c_min, skip_top):
    """Bins used per species (enough of both species, c_min < c_i < 1 - c_min, X > 0, below
    the top ``skip_top`` rows) and their fixed weights: the inverse variance of
    w_s,i = c_j (w_i - w_j), the species means counted at their samples' worth ``n_eff``
    (the deconvolved means of uncertain labels are worth fewer samples than they hold)."""
    n, n_w = full["n"], full["n_eff"]
    B = len(n)
    used = ((n >= min_count).all(axis=1)[:, None] & (full["c_i"] > c_min) & (full["c_i"] < 1 - c_min)
            & (full["X"] > 0))
    used &= np.isfinite(full["ws"])
    if skip_top > 0:
        used &= (np.arange(B) % nzb < nzb - int(skip_top))[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        var = full["var"]

        def se_of(v):  # the standard error of w_s,i = c_j (w_i - w_j) at the variances v
            return full["c_i"][:, ::-1] * np.sqrt(v[:, 0] / n_w[:, 0] + v[:, 1] / n_w[:, 1])[:, None]

        se_ws = se_of(var)
        # the weights count each bin's samples at its depth row's pooled variance, not at the
        # bin's own: downstream near the bed, where the grains creep, the normal velocity hardly
        # fluctuates and its own variance would give those bins, whose w_s and shear are both
        # near zero, most of the weight (on the DEM front layer: S_D of the bottom rows 0.02 mm
        # against 0.2 with displacements over 3 memory times)
        nxb = len(var) // nzb
        nv = np.where(used.any(axis=1)[:, None], n_w, 0.0).reshape(nxb, nzb, 2)
        vv = np.nan_to_num(var).reshape(nxb, nzb, 2)
        v_row = (vv * nv).sum(axis=0) / np.maximum(nv.sum(axis=0), 1e-300)          # (nzb, 2)
        wt = np.where(used, 1.0 / np.maximum(se_of(np.tile(v_row, (nxb, 1))), 1e-300) ** 2, 0.0)
    return used, se_ws, np.nan_to_num(wt)


def _fits(ev, wt, nzb: int = 0) -> np.ndarray:
    """``[S_D,l, S_D,h, S_D, s0, s1]``: each species' WLS slope of w_s,i on γ̇ (1 - c_i)
    through the origin (eq. 3.3), their mean S_D = (S_D,l - S_D,h)/2, and S_D(c) = s0 +
    s1 (c - 1/2) from the stacked WLS w_s,l = S(c) γ̇ (1 - c), w_s,h = -S(c) γ̇ c."""
    ws = np.nan_to_num(ev["ws"])
    X = np.nan_to_num(ev["X"])
    s_l = _wls_origin(X[:, 0], ws[:, 0], wt[:, 0])
    s_h = _wls_origin(X[:, 1], ws[:, 1], wt[:, 1])
    c = np.nan_to_num(ev["cl"])
    sign = np.array([1.0, -1.0])
    A0 = (sign * X).ravel()
    A1 = (sign * X * (c[:, None] - 0.5)).ravel()
    y = ws.ravel()
    ww = wt.ravel()
    A = np.stack([A0, A1], axis=1)
    ATA = A.T @ (A * ww[:, None])
    try:
        coef = np.linalg.solve(ATA, A.T @ (ww * y))
    except np.linalg.LinAlgError:
        coef = np.array([np.nan, np.nan])
    base = np.array([s_l, s_h, (s_l - s_h) / 2, coef[0], coef[1]])
    if nzb <= 0:
        return base
    # S_D,i per row of bins (a check of eq. 3.3: S_D independent of depth)
    row = np.arange(len(ws)) % nzb
    num = np.stack([np.bincount(row, wt[:, j] * X[:, j] * ws[:, j], minlength=nzb) for j in (0, 1)], 1)
    den = np.stack([np.bincount(row, wt[:, j] * X[:, j] ** 2, minlength=nzb) for j in (0, 1)], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        per = np.where(den > 0, num / den, np.nan)
    return np.concatenate([base, per[:, 0], per[:, 1]])


def _bins_table(D: _Design, full, used, se_ws, lay: _Layer) -> pd.DataFrame:
    """The per-bin table of :attr:`SegregationResult.bins`."""
    bx = (D.xe[:-1] + D.xe[1:]) / 2
    bz = (D.ze[:-1] + D.ze[1:]) / 2
    XX, ZZ = np.meshgrid(bx, bz, indexing="ij")
    rows = []
    u_fit = np.clip(lay.us0 + lay.us1 * XX.ravel(), 0, None) * np.exp(lay.k * ZZ.ravel() / lay.delta)
    for k_s, s in enumerate(SPECIES):
        rows.append(pd.DataFrame({
            "x": XX.ravel(), "z": ZZ.ravel(), "species": s, "n": full["n"][:, k_s].astype(int),
            "c_light": full["cl"], "c": full["c_i"][:, k_s], "u": full["u"], "u_i": full["ui"][:, k_s],
            "u_fit": u_fit, "gamma_dot": full["gb"], "w_i": full["wm"][:, k_s], "w_mix": full["w_mix"],
            "w_s": full["ws"][:, k_s], "w_s_se": se_ws[:, k_s], "X": full["X"][:, k_s],
            "w_fick": full["fick"] * ((1 - full["cl"]) if k_s == 0 else -full["cl"]),
            "used": used[:, k_s]}))
    bins = pd.concat(rows, ignore_index=True)
    return bins[bins["n"] > 0].reset_index(drop=True)


def measure_segregation(tracks: pd.DataFrame, kin, *, dt: float = 1.0,
                        dx: float | None = None, dz: float | None = None,
                        drift: str = "auto", diffusion=None, memory_times: float = 3.0,
                        lag: int = 1, bin_lag: int | str = 1, c_feed: float | None = None,
                        efficiency: dict | None = None, c_min: float = 0.05,
                        min_count: int = 30, skip_top: int = 1, shear: str = "fit",
                        n_boot: int = 300, conf: float = 0.95,
                        seed: int = 0, warn: bool = True) -> SegregationResult:
    """Segregation velocities per bin and species, S_D with a bootstrap interval.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, particle, xs, zs, species[, species_conf]`` in the rising surface
        frame (docs/conventions.md); ``species`` is ``"light"``/``"heavy"``.
    kin : Kinematics or dict
        Kinematics (:class:`heapseg.kinematics.Kinematics`, or its summary as in
        ``kinematics.json``): ``delta``, ``k``, ``us_inlet``, ``us_slope``, ``L`` in the
        length unit of the tracks.
    dt : float
        Time per frame in the time unit of ``kin`` (1 for ``"px,frame"``, 1/fps for
        ``"m,s"``).
    drift : {"auto", "fick", "lag", "flux"}
        What the normal velocity of a bin is (docs/segregation.md, "Drift, not flux").
        ``"fick"``: displacements over ``lag`` frames binned at their midpoint -- the flux
        velocity ``w + w_s,i - D d(ln c_i)/dz`` whatever the velocity memory -- plus
        ``D d(ln c_i)/dz`` (D per depth from ``diffusion``, the concentration gradient from
        the binned detections): the drift of eq. 3.3.  ``"lag"``: displacements over
        ``max(lag, ceil(memory_times tau))`` frames (tau from :func:`correlation_time`)
        binned ``bin_lag`` frames before their start: the drift up to a remainder
        ``tau/lag`` of the diffusive term.  ``"flux"``: displacements over ``lag`` frames
        binned at ``bin_lag`` with no correction (the former estimator; the flux velocity
        when the velocity has memory).  ``"auto"`` (default): ``"fick"`` when a diffusivity
        is known (``diffusion`` or the kinematics' D), else ``"lag"``.
    diffusion : float or DataFrame, optional
        The normal diffusivity for ``"fick"`` (length unit^2 per time unit of ``kin``):
        a number, or a table with columns ``z, D`` (and ``plateau``) per depth slab, as
        :attr:`heapseg.kinematics.Kinematics.diffusion` / ``diffusion.csv``.  Default: the
        kinematics' slab table when ``kin`` is a Kinematics, else ``kin["D"]``.
    memory_times : float
        Lag of ``"lag"`` in correlation times of the normal velocity (default 3).
    dx, dz : float, optional
        Bin sizes (length unit of the tracks); default ``L/8`` and ``delta/8``
        (about one diameter, delta being 7-8.5 d).
    lag : int
        Frames between the two positions of a displacement (with ``"lag"``: the least).
    bin_lag : int or "auto"
        The displacement from frame t to t + lag is binned at the particle's
        normal position in frame ``t - bin_lag`` (streamwise: at t), default 1.
        ``"auto"``: ``ceil(3 tau)``, tau the correlation time of the normal
        fluctuation velocity measured on the tracks (:func:`correlation_time`; 1 for
        fresh steps).  With correlated steps a particle's velocity remembers how it
        reached its bin: in the concentration gradient of its species the binned
        velocity then includes part of the diffusive counter-flux ``-D d ln n_i/dz``.
        Measured, the longer bin lag does not remove that bias and adds its own (the
        particle leaves the bin meanwhile): S_D 0.38 of 0.6 with ``"auto"`` (51
        frames) against 0.51 with 1 on exact trajectories with the physical memory
        (docs/segregation.md), so 1 stays the default.  With ``bin_lag = 0`` (binning at the
        start point) a localisation noise sigma biases the drift of species i by
        ``+sigma**2 / (lag dt) * d ln(n_i)/dz`` (the start error enters both the
        bin and the displacement), which inflates S_D by 25 % for sigma = 0.05 d
        and doubles it for 0.1 d at 400 fps; an earlier, independent position
        removes that bias at no cost for a Markovian motion.
    c_feed : float, optional
        Light volume fraction fed at the inlet.  When given, the ratio of the
        species detection probabilities is calibrated on the inlet column so that
        the light share of the flux ``int u c dz`` equals ``c_feed``.
    efficiency : dict, optional
        Detection probabilities ``{"light": p_l, "heavy": p_h}`` to use as given.
        Default: :func:`detection_probability` (gaps inside tracks).
    c_min : float
        Bins with ``c_i <= c_min`` or ``>= 1 - c_min`` are left out for species i
        (the paper drops ``c_i <= 0.05``, Figure 13).
    min_count : int
        Minimum displacements of each species in a bin.
    skip_top : int
        Number of bin rows at the free surface left out of the fit (default 1,
        the top diameter): particle centres cannot rise above about half a
        diameter below the surface, and that boundary pushes the drift of the
        particles next to it down, more for the species crowded against it
        (the light one), which biases S_D low by 10-20 % when those bins are kept.
    shear : {"fit", "binned"}
        ``"fit"``: ``gamma_dot = (k/delta) u`` of the fitted exponential profile
        (eqs. 3.1, 3.3), averaged over the samples of each bin; ``"binned"``:
        ``du/dz`` of the binned mixture velocity by central differences (for
        profiles that are not exponential; noisier, and one-sided at the layer edges).
    n_boot : int
        Bootstrap replicates over tracks.
    conf : float
        Confidence level of the intervals.
    seed : int
        Seed of the bootstrap (the result is a pure function of the inputs).
    warn : bool
        Issue a :class:`SegregationWarning` when the interval of S_D contains 0 (not
        significant) or is wider than half of |S_D| (poorly determined).

    Returns
    -------
    SegregationResult
    """
    tracks = _check_tracks(tracks)
    dt = check_positive(dt, "dt")
    table = diffusion if diffusion is not None else getattr(kin, "diffusion", None)
    kin = kin.summary if hasattr(kin, "summary") else kin
    lay = _layer(tracks, kin, lag, dx, dz, conf, n_boot, shear)
    sp_track = track_label(tracks)
    for sp in SPECIES:
        if not (sp_track == sp).any():
            raise InputError(f"tracks: no track labelled '{sp}'; segregation needs both species "
                             "(column 'species' must hold 'light'/'heavy')")
    if c_feed is not None and not 0.0 < float(c_feed) < 1.0:
        raise InputError(f"c_feed must be in (0, 1), got {c_feed}")
    plan = _drift_plan(tracks, kin, table, drift, lay.lag, bin_lag, memory_times)
    lay = dataclasses.replace(lay, lag=plan["lag"])
    D = _design(tracks, lay, plan["bin_lag"], sp_track, dt, mid=plan["mid"], d_of_z=plan["d_of_z"])
    soft_any = bool(np.any((D.q_soft > 0) & (D.q_soft < 1)))
    eff_mode = "given" if efficiency is not None else ("inlet flux, c_feed=%g" % c_feed if c_feed is not None
                                                      else "gaps inside tracks")
    evaluate = functools.partial(_evaluate, D, efficiency=efficiency, c_feed=c_feed, shear=shear)
    full = evaluate(np.ones(D.T), soft=False)
    used, se_ws, wt = _used_and_weights(full, D.nzb, min_count, c_min, skip_top)
    est = _fits(full, wt, D.nzb)
    wt_soft = wt
    if soft_any:
        # the label-probability estimator on the same bins, weighted by its own variances: with
        # the hard labels' weights, bins where one species is rare and its deconvolved mean
        # poorly known outweigh the rest and its replicates scatter without bound
        full_soft = evaluate(np.ones(D.T), soft=True)
        wt_soft = np.where(used, _used_and_weights(full_soft, D.nzb, min_count, c_min, skip_top)[2], 0.0)
        est_soft = _fits(full_soft, wt_soft, D.nzb)
    else:
        est_soft = est
    lo, hi = bootstrap_interval(lambda r, soft: _fits(evaluate(r, soft=soft), wt_soft if soft else wt, D.nzb),
                                D.T, n_boot, conf, seed, soft_any)
    lab_ok = np.isfinite(D.q_t)
    label_error = float(np.mean(np.minimum(D.q_t[lab_ok], 1 - D.q_t[lab_ok]))) if lab_ok.any() else 0.0
    sd_ci = (float(lo[2]), float(hi[2]))
    # significant: the interval excludes zero; precise: its half-width is below half of |S_D|
    sig = bool(np.isfinite(est[2]) and (sd_ci[0] > 0 or sd_ci[1] < 0))
    precise = bool(sig and (sd_ci[1] - sd_ci[0]) / 2 < 0.5 * abs(est[2]))
    msg = None
    if not np.any(used):
        msg = ("no bin has enough particles of both species "
               f"(min_count={min_count}, {c_min} < c_i < {1 - c_min}); S_D not measured")
    elif not precise:
        shown = f"[{_bound(sd_ci[0], lay.L)}, {_bound(sd_ci[1], lay.L)}]"
        if not sig:
            msg = (f"S_D not significant: {est[2]:.3g} with {conf:.0%} interval {shown}, which contains "
                   f"zero, from {D.T} tracks; the video is too short or the layer too thin "
                   "(see docs/segregation.md)")
        else:
            half = 50.0 * (sd_ci[1] - sd_ci[0]) / abs(est[2])
            msg = (f"S_D poorly determined: {est[2]:.3g} with {conf:.0%} interval {shown} "
                   f"(±{half:.0f} %) from {D.T} tracks; a longer video narrows it (see docs/segregation.md)")
    no_refs = _labels_without_references(kin)
    if no_refs and np.any(used):
        note = (f"labels without references ({no_refs}): the {conf:.0%} interval holds the tracks' "
                "sampling only, not the labels' errors, which pull S_D towards zero (-3 to -40 % on "
                "rendered videos, docs/segregation.md); give pure heavy/light reference images "
                "(--heavy-ref/--light-ref)")
        msg = f"{msg}; {note}" if msg else f"S_D {est[2]:.3g}: {note}"
    if msg and warn:
        warnings.warn(msg, SegregationWarning, stacklevel=2)
    return SegregationResult(
        sd=float(est[2]), sd_light=float(est[0]), sd_heavy=float(est[1]),
        sd_ci=sd_ci, sd_light_ci=(float(lo[0]), float(hi[0])), sd_heavy_ci=(float(lo[1]), float(hi[1])),
        sd_c_coef=(float(est[3]), float(est[4])),
        sd_c_ci=((float(lo[3]), float(hi[3])), (float(lo[4]), float(hi[4]))),
        significant=sig, bins=_bins_table(D, full, used, se_ws, lay),
        efficiency={"light": float(full["p"][0]), "heavy": float(full["p"][1]), "method": eff_mode},
        n_tracks=int(D.T), n_samples=D.n_samples, n_boot=int(n_boot), conf=float(conf),
        warning=msg, delta=lay.delta, L=lay.L, bin_lag=plan["bin_lag"], tau=plan["tau"],
        sd_corrected=float(est_soft[2]) if ("p_light" in tracks.columns or soft_any) else float("nan"),
        label_error=label_error, drift=plan["mode"], lag=plan["lag"], precise=precise,
        by_depth=_depth_table(D, est, lo, hi, used), D_source=plan["D_source"])



def _labels_without_references(kin) -> str | None:
    """The kind of the species labels when they came without reference images, else None."""
    sm = kin.get("species_model")
    kind = sm.get("kind") if isinstance(sm, dict) else None
    return kind if kind in ("threshold", "unsupervised") else None


def _depth_table(D: _Design, est, lo, hi, used) -> pd.DataFrame:
    """S_D,l and S_D,h per row of bins with their intervals (a check of eq. 3.3)."""
    nzb = D.nzb
    zc = 0.5 * (D.ze[:-1] + D.ze[1:])
    n_used = used.reshape(D.nxb, nzb, 2).sum(axis=0)
    sl = slice(5, 5 + nzb)
    sh = slice(5 + nzb, 5 + 2 * nzb)
    return pd.DataFrame({"z": zc, "sd_light": est[sl], "sd_light_lo": lo[sl], "sd_light_hi": hi[sl],
                         "sd_heavy": est[sh], "sd_heavy_lo": lo[sh], "sd_heavy_hi": hi[sh],
                         "sd": (est[sl] - est[sh]) / 2, "bins_light": n_used[:, 0], "bins_heavy": n_used[:, 1]})


def _d_of_z(table, kin):
    """``(D(z) callable, source)`` for the Fick drift, or ``(None, None)`` without a diffusivity."""
    if isinstance(table, (int, float)) and not isinstance(table, bool):
        Dv = check_positive(table, "diffusion")
        return (lambda z: np.full(np.shape(z), Dv)), "given"
    if isinstance(table, pd.DataFrame) and {"z", "D"} <= set(table.columns):
        Dz = pd.to_numeric(table["D"], errors="coerce")  # JSON nulls of slabs without a D
        t = table.assign(D=Dz)[np.isfinite(Dz) & (Dz > 0)]
        if "plateau" in t.columns:
            t = t[t["plateau"].astype(bool)]
        t = t.sort_values("z")
        if len(t) >= 2:
            zz, dd = t["z"].to_numpy(float), t["D"].to_numpy(float)
            return (lambda z: np.interp(z, zz, dd)), f"per depth slab ({len(t)} converged slabs)"
    Dk = kin.get("D") if isinstance(kin, dict) else None
    if isinstance(Dk, (int, float)) and np.isfinite(float(Dk)) and float(Dk) > 0:
        Dv = float(Dk)
        return (lambda z: np.full(np.shape(z), Dv)), "layer D of the kinematics"
    return None, None


#: the estimators of a bin's drift velocity (:func:`measure_segregation`'s ``drift``)
DRIFTS = ("auto", "fick", "lag", "flux")


def _drift_plan(tracks, kin, table, drift, lag, bin_lag, memory_times) -> dict:
    """How the normal velocity of a bin is formed: mode, lag, bin lag, midpoint, D(z), tau."""
    if drift not in DRIFTS:
        raise InputError(f"drift must be 'auto', 'fick', 'lag' or 'flux', got {drift!r}")
    d_of_z, src = _d_of_z(table, kin)
    mode = ("fick" if d_of_z is not None else "lag") if drift == "auto" else drift
    if mode == "fick" and d_of_z is None:
        raise InputError("drift='fick' needs a diffusivity: give diffusion= or kinematics with D")
    if mode == "fick":
        return dict(mode=mode, lag=lag, bin_lag=0, mid=True, d_of_z=d_of_z, tau=None, D_source=src)
    if mode == "flux":
        b, tau = _bin_lag_of(tracks, bin_lag)
        return dict(mode=mode, lag=lag, bin_lag=b, mid=False, d_of_z=None, tau=tau, D_source=None)
    tau = correlation_time(tracks)
    b = 1 if isinstance(bin_lag, str) else int(bin_lag)
    if b < 0:
        raise InputError(f"bin_lag must be >= 0, got {bin_lag}")
    m = max(int(lag), int(math.ceil(check_positive(memory_times, "memory_times") * tau)))
    return dict(mode=mode, lag=m, bin_lag=b, mid=False, d_of_z=None, tau=tau, D_source=None)


def asymmetry_curve(result: SegregationResult, edges=(0.05, 0.25, 0.45, 0.65, 0.85, 0.95)) -> pd.DataFrame:
    """Local slope ``w_s,i / (gamma_dot (1 - c_i))`` in classes of ``1 - c_i`` (Figure 13).

    A heavy slope that grows in magnitude with ``1 - c_h`` (heavy among many light) faster
    than the light one is the asymmetry of §4c.

    Parameters
    ----------
    result : SegregationResult
        From :func:`measure_segregation`.
    edges : sequence of float
        Class edges of ``1 - c_i``.

    Returns
    -------
    DataFrame
        One row per species and class: ``species, one_minus_c`` (class centre), ``slope``
        (WLS through the origin of the bins in the class), ``slope_se`` and ``n_bins``.
    """
    b = result.bins[result.bins["used"]]
    edges = np.asarray(edges, float)
    out = []
    for s in SPECIES:
        bs = b[b["species"] == s]
        cls = np.digitize(1 - bs["c"], edges) - 1
        for k in range(len(edges) - 1):
            m = cls == k
            X, y, se = bs["X"][m].to_numpy(), bs["w_s"][m].to_numpy(), bs["w_s_se"][m].to_numpy()
            if len(X) == 0:
                continue
            ok = np.isfinite(se) & (se > 0)
            if not ok.any():
                continue
            X, y, se = X[ok], y[ok], se[ok]
            wt = 1 / se ** 2
            den = np.sum(wt * X * X)
            if not den > 0:
                continue
            out.append({"species": s, "one_minus_c": (edges[k] + edges[k + 1]) / 2,
                        "slope": float(np.sum(wt * X * y) / den), "slope_se": float(1 / np.sqrt(den)),
                        "n_bins": int(m.sum())})
    return pd.DataFrame(out, columns=["species", "one_minus_c", "slope", "slope_se", "n_bins"])


def density_constant(sd: float, diameter: float, density_ratio: float) -> float:
    """``C = S_D / (d ln R_D)`` (eq. 3.4); the paper finds 0.081.

    Parameters
    ----------
    sd : float
        Segregation length scale S_D.
    diameter : float
        Particle diameter, same unit.
    density_ratio : float
        R_D = ρ_heavy / ρ_light (> 1).

    Returns
    -------
    float
    """
    d = check_positive(diameter, "diameter")
    rd = check_positive(density_ratio, "density ratio")
    if rd == 1.0:
        raise InputError("density ratio must differ from 1 for C = S_D/(d ln R_D)")
    return float(sd) / (d * math.log(rd))


def _bound(v: float, L: float, scale: float = 1.0) -> str:
    """An interval bound for display: ``unbounded`` beyond the heap's length (a segregation
    length larger than the flowing layer is no bound at all), else the number."""
    if not np.isfinite(v) or (np.isfinite(L) and L > 0 and abs(v) > L):
        return "unbounded"
    return f"{v * scale:.4g}"


def summary_line(res: SegregationResult, units: str = "px,frame", C: float | None = None) -> str:
    """One printable line: S_D per species, the combined value and its interval.

    Parameters
    ----------
    res : SegregationResult
        From :func:`measure_segregation`.
    units : str
        ``"px,frame"`` or ``"m,s"``.
    C : float, optional
        The density constant of eq. 3.4, appended when given.

    Returns
    -------
    str
    """
    length = units.split(",")[0]
    scale, lu = (1e3, "mm") if length == "m" else (1.0, length)
    lo, hi = res.sd_ci
    ci = f"[{_bound(lo, res.L, scale)}, {_bound(hi, res.L, scale)}]"
    line = (f"S_D = {res.sd * scale:.4g} {lu} ({res.conf:.0%} CI {ci}), "
            f"S_D,l = {res.sd_light * scale:.4g}, S_D,h = {res.sd_heavy * scale:.4g} {lu}, "
            f"Lambda = {res.lam:.3g}")
    if C is not None:
        line += f", C = {C:.3g} (paper 0.081)"
    line += f"; {res.n_tracks} tracks, {res.n_samples} displacements"
    if not res.significant:
        line += "; NOT SIGNIFICANT"
    elif not getattr(res, "precise", True):
        line += f"; IMPRECISE (±{50.0 * (hi - lo) / abs(res.sd):.0f} %)"
    return line


# --------------------------------------------------------------------------- folder level


