"""The normal diffusivity D of the flowing layer from the non-affine mean-square path (paper §3d, Figure 9).

:func:`layer_diffusion` reads a filled :class:`~heapseg.kinematics.accumulate.FieldAccumulator`:
per start bin and lag, the spread of the residual path (the grain's normal steps minus
its species' mean step where it is); D is the slope of ``<ΔZ²>`` against the lag where it
has levelled off (:func:`plateau_window`), per 1 d slab and for the layer.
:func:`diffusion` is the same from an in-memory tracks table.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd

from heapseg.errors import HeapsegWarning
from heapseg.kinematics.accumulate import FieldAccumulator
from heapseg.kinematics.fields import Bins, bin_edges

__all__ = ["DiffusionWarning", "diffusion", "layer_diffusion", "plateau_window"]


class DiffusionWarning(HeapsegWarning):
    """The mean-square displacement never became diffusive within the video."""



def diffusion(tracks: pd.DataFrame, field_w: pd.DataFrame | None, d: float, delta: float, k: float,
              dt: float = 1.0, bins: Bins = Bins(), max_lag: int | None = None, min_n: int = 30,
              x_range=None) -> tuple[dict, pd.DataFrame]:
    """Normal diffusivity from the non-affine mean-square displacement where it is diffusive (§3d).

    ``<ΔZ²>(Δt)`` is accumulated at lags from one frame to ``max_lag`` frames (default
    :data:`MAX_LAG_FRAMES`, ~1.19x apart, :func:`lag_grid`).  Non-affine: the mean motion of
    the particle's own start bin and species is subtracted, with a linear regression on the
    start position inside the bin (the mean normal velocity varies across a bin, eq. 3.2,
    which at long lags would otherwise add ``(w' Δz Δt)²/12``); start bins whose mean path
    reaches the bottom of the layer within the lag (deposited particles stop) are left out.
    With velocity memory the motion is ballistic (``∝ Δt²``) for ``Δt`` below the correlation
    time and only then ``2 D Δt``: the local slope ``d<ΔZ²>/dΔt / 2`` is followed up the lags
    and D is the fit ``2 D Δt + c`` over the window where it has levelled off (``c``: location
    noise ``2σ²`` minus the ballistic deficit).  When the slope still rises at the longest lag
    with enough pairs, the plateau was not reached: the value is a lower bound and a
    one-line warning says so (see :func:`layer_diffusion`).

    Parameters
    ----------
    tracks : DataFrame
        ``frame, particle, xs, zs`` (+ ``species``) in the rising surface frame.
    field_w : DataFrame, optional
        The binned velocity field, for the shear rate of each slab.
    d : float
        Particle diameter, length unit of the tracks.
    delta, k : float
        Layer depth and the exponential profile's k (eq. 3.1).
    dt : float
        Time of one frame.
    bins : Bins
        Bin sizes, diameters.
    max_lag : int, optional
        Longest lag, frames.
    min_n : int
        Fewest pairs a start group needs.
    x_range : (float, float), optional
        Streamwise range of the bins (default: the tracks' extent).

    Returns
    -------
    summary : dict
    by_depth : DataFrame
        As :func:`layer_diffusion`.
    """
    if x_range is None:
        xs = tracks["xs"].to_numpy(float)
        x_range = (float(np.floor(xs.min() / (bins.dx * d)) * bins.dx * d), float(xs.max()))
    acc = FieldAccumulator(d, bins, x_range, dt, max_lag)
    acc.add(tracks)
    acc.add_residual(tracks)
    return layer_diffusion(acc, delta, k, field_w, min_n=min_n)



def _local_slopes(t, y, h):
    """Slope of ``y`` against ``h`` by least squares over the lags ``t`` within a factor 1.5 of each lag."""
    out = np.full(t.size, np.nan)
    for i in range(t.size):
        m = (t >= t[i] / 1.5) & (t <= t[i] * 1.5)
        if m.sum() >= 2:
            out[i] = np.polyfit(h[m], y[m], 1)[0]
    return out



def plateau_window(t, msd, tol: float = 0.1, H=None):
    """Where ``<ΔZ²>(Δt)`` is diffusive: the lags around the largest local slope.

    The local slope ``s(Δt)`` (over lags within a factor 1.5) rises through the ballistic
    crossover (velocity memory), levels off where the motion is diffusive and, at long
    lags, may fall again (excursions confined by the free surface, the bed or a species'
    drift; tracks that leave the view).  The curve is cut where ``s`` falls more than
    ``tol`` below its running maximum; the window is the run of lags around the largest
    slope of what is left on which ``s`` stays within ``tol/2`` of it.  The plateau is
    *reached* when that window spans a factor >= 2 in lag and does not end at the last lag
    while the slope is still rising (``s`` at the end of the curve more than ``tol/2``
    above its value a factor two earlier).

    ``H`` (default ``2 t``) is the time the MSD is linear in when diffusive; slopes are
    ``d<ΔZ²>/dH``.

    Parameters
    ----------
    t : ndarray
        Lags.
    msd : ndarray
        ``<ΔZ²>`` at each lag.
    tol : float
        Relative fall of the local slope that ends the curve.
    H : ndarray, optional
        The time the MSD is linear in (default ``2 t``).

    Returns
    -------
    i0, i1 : int
        The window is ``t[i0:i1]``.
    reached : bool
        Whether the plateau was reached.
    local_slopes : ndarray
        ``d<ΔZ²>/dH`` per lag.
    """
    t = np.asarray(t, float)
    msd = np.asarray(msd, float)
    h = 2.0 * t if H is None else np.asarray(H, float)
    s = _local_slopes(t, msd, h)
    if t.size < 4 or not np.isfinite(s).any():
        return 0, t.size, False, s
    run = np.fmax.accumulate(np.nan_to_num(s, nan=-np.inf))
    drop = np.nonzero(np.isfinite(s) & (s < (1 - tol) * run) & (t > 4 * t[0]))[0]
    n_keep = max(int(drop[0]), 2) if drop.size else t.size
    sk = np.where(np.isfinite(s[:n_keep]), s[:n_keep], -np.inf)
    im = int(np.argmax(sk))
    ok = sk >= (1 - 0.5 * tol) * sk[im]
    i0, i1 = im, im + 1
    while i0 > 0 and ok[i0 - 1]:
        i0 -= 1
    while i1 < n_keep and ok[i1]:
        i1 += 1
    if i1 - i0 < 2:  # at least two lags to fit
        i1 = min(n_keep, i0 + 2)
        i0 = max(0, i1 - 2)
    rising = False
    if i1 == t.size:  # the window runs to the end of the curve: still rising there?
        back = int(np.searchsorted(t, t[-1] / 2))
        rising = bool(np.isfinite(s[back]) and sk[-1] > (1 + 0.5 * tol) * s[back])
    reached = bool(sk[im] > 0 and t[i1 - 1] / t[i0] >= 2 and not rising)
    return i0, i1, reached, s


@dataclass(frozen=True)
class _Sums:
    """What every estimate of :func:`layer_diffusion` reads: per (lag, species, x, z) start
    group the residual sum of squares ``ss`` and its degrees of freedom ``dof``, the
    stretching regression sums ``sxx, sxy``, the lags ``taus`` and the pair thresholds."""

    ss: np.ndarray
    dof: np.ndarray
    sxx: np.ndarray
    sxy: np.ndarray
    taus: np.ndarray
    min_pairs: int
    min_n: int
    min_share: float


def _residual_sums(acc):
    """``(ss, dof, mean, var, sxx, sxy, lagrangian)`` of the accumulator: the path residual of
    the second pass (:meth:`FieldAccumulator.add_residual`) where it was summed, else the
    start-bin regression residual."""
    ss, dof, mean, var, sxx, sxy = acc._residual()
    # with the second pass (add_residual) the spread is that of the path about the
    # species' mean motion where the grain is: already non-affine, no stretching correction
    lagrangian = bool(acc.r[:, 0].sum() > 0)
    if lagrangian:
        rn, r1, r2 = (acc.r[:, i] for i in range(3))
        ok_r = rn >= 4
        ss = np.where(ok_r, np.maximum(r2 - r1 * r1 / np.maximum(rn, 1), 0.0), 0.0)
        dof = np.where(ok_r, rn - 1, 0)
        sxy = np.zeros_like(sxy)
    return ss, dof, mean, var, sxx, sxy, lagrangian


def _alive(acc, delta: float, k: float, mean, var, taus, zc, xc) -> np.ndarray:
    """Start groups whose mean path (plus and minus two rms) stays inside the layer and short
    of the end of the analysed range at each lag."""
    d = acc.d
    # the mean path (plus two rms) of a start bin stays a diameter above the layer bottom
    rms = np.sqrt(np.maximum(var, 0.0))
    alive = zc[None, None, None, :] + mean - 2.0 * rms > -delta + d
    # and (two rms) below the top row, where the free surface reflects excursions
    alive &= zc[None, None, None, :] + mean + 2.0 * rms < -0.5 * d
    # ... and its streamwise path stays short of the end of the analysed range (the wall or
    # the edge of the view): a track that leaves ends, and the ones that stay would be
    # those that went down (slower, u ~ exp(kz/delta)), a selection on the very excursion
    # measured.  Margin: 2 d plus the streamwise spread of two rms of depth, (k/delta) u
    # 2 rms t.
    nf, su = acc.f[0], acc.f[1]
    u_bin = np.maximum(np.where(nf > 0, su / np.maximum(nf, 1), 0.0), 0.0)[None, None]
    kk = k if math.isfinite(k) else 2.3
    tt4 = taus[:, None, None, None]
    alive &= (xc[None, None, :, None] + u_bin * tt4 * (1.0 + kk / delta * 2.0 * rms)
              < acc.xe[-1] - 2 * d)
    return alive


def _shear_of_z(field, k: float, delta: float):
    """``(z, γ̇(z))`` with γ̇ = (k/δ) u (eq. 3.1) from the row-averaged u of ``field``; None without it."""
    if field is None or not len(field) or not math.isfinite(k):
        return None
    prof = field.groupby("z").apply(lambda g: np.average(g["u"], weights=g["n"]),
                                    include_groups=False).sort_index()
    return prof.index.to_numpy(float), k / delta * prof.to_numpy(float)


def _candidates(S: _Sums, g0):
    """Longest-lag indices (+1) whose start-bin set (of the valid bins ``g0``) holds enough
    pairs, longest first, and the share of the one-frame pairs each set keeps."""
    dof = S.dof
    cnt0 = np.where(g0, dof, 0).sum(axis=(1, 2, 3))
    need = max(S.min_pairs, S.min_n, 0.02 * cnt0[0])
    # the set valid at lag e keeps this share of the interior's one-frame pairs
    share = np.array([np.where(g0[e][None] & (dof[:1] > 0), dof[:1], 0).sum() for e in range(S.taus.size)])
    share = share / max(float(cnt0[0]), 1.0)
    return [e + 1 for e in range(S.taus.size - 1, -1, -1) if cnt0[e] >= need], share


def _curve(S: _Sums, g0, last):
    """``(Δt, <ΔZ²>, pairs, H)`` up to lag index ``last`` over one set of start bins -- those
    still valid at its longest lag -- so that the curve's composition does not change with
    the lag (a D that varies in the layer would otherwise bend it); H is the stretched time."""
    g = g0[last - 1][None] & (S.dof > 0)
    cnt_g = np.where(g, S.dof, 0)
    cnt = cnt_g.sum(axis=(1, 2, 3))
    tot = np.where(g, S.ss, 0.0).sum(axis=(1, 2, 3))
    # the mean flow stretches the layer normal to the surface (dw/dz > 0, eq. 3.2, and the
    # species' segregation drift varies with depth too): neighbours that start dz0 apart
    # end (1 + beta) dz0 apart, beta from the regression of dZ on the start height in the
    # bins.  A diffusive spread grows as 2 D H(t) (linearised flow
    # map), so the MSD is fitted against that "stretched time" H instead of 2 t.
    # (the segregation drift, strong where the species' concentration changes fastest,
    # converges each species towards its side of the layer: beta < 0 there).  beta per
    # species and depth row (pooled along x), H averaged with the rows' pair counts.
    bxy = np.where(g, S.sxy, 0.0).sum(axis=3)[:last]                  # (lag, species, z)
    bxx = np.where(g, S.sxx, 0.0).sum(axis=3)[:last]
    beta = np.where(bxx > 0, bxy / np.maximum(bxx, 1e-300), 0.0)
    tt = np.r_[0.0, S.taus[:last]]
    # noise injected at s is stretched by J(t, s) = J(t, 0)/J(s, 0) (a 1-D flow map), so
    # <dZ^2> = 2 D J(t)^2 int_0^t ds / J(s)^2 with J = 1 + beta
    J = np.maximum(1.0 + np.concatenate([np.zeros((1,) + beta.shape[1:]), beta]), 0.05)
    inv = J ** -2
    Hr = 2.0 * J[1:] ** 2 * np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(tt)[:, None, None], axis=0)
    wr = cnt_g.sum(axis=3)[:last].astype(float)
    H = (Hr * wr).sum(axis=(1, 2)) / np.maximum(wr.sum(axis=(1, 2)), 1e-300)
    return S.taus[:last], tot[:last] / cnt[:last], cnt[:last], H


def _fit_line(t, y, c):
    """``y = D t + c`` (t: the stretched time H, which is 2 Δt without stretching): ``(D, D_err, c)``."""
    if t.size < 2:
        return float("nan"), float("nan"), float("nan")
    e = y * np.sqrt(2.0 / np.maximum(c, 1)) + 1e-30
    A = np.c_[t, np.ones(t.size)] / e[:, None]
    coef, *_ = np.linalg.lstsq(A, y / e, rcond=None)
    cov = np.linalg.pinv(A.T @ A)
    # the lags share tracks: scale the formal error by the scatter of the residuals
    chi = float(np.sum(((A @ coef) - y / e) ** 2) / max(t.size - 2, 1))
    return float(coef[0]), float(math.sqrt(max(cov[0, 0], 0) * max(chi, 1.0))), float(coef[1])


def _estimate(S: _Sums, g0) -> dict:
    """D of the start groups ``g0``: the curve's longest lag is the longest whose set of start
    bins still stands for the layer (keeps ``min_share`` of its one-frame pairs: the sets
    valid at the longest lags shrink to the slowest bins, against the bed and near the
    inlet, where the spread is confined) and on which the MSD reached its diffusive plateau;
    failing that, the longest representative one (reported as not reached)."""
    lasts, share = _candidates(S, g0)
    best = None
    # representative sets first, then (if none gives a curve) any
    order = ([e for e in lasts if share[e - 1] >= S.min_share]
             + [e for e in lasts if share[e - 1] < S.min_share])
    for last in order:
        if best is not None and share[last - 1] < S.min_share:
            break
        t, y, c, H = _curve(S, g0, last)
        if t.size < 2:
            continue
        i0, i1, reached, slopes = plateau_window(t, y, H=H)
        e = dict(t=t, y=y, cnt=c, H=H, i0=i0, i1=i1, reached=reached, slopes=slopes)
        if best is None:
            best = e
        if reached:
            best = e
            break
    if best is None:
        t = np.zeros(0)
        return dict(D=float("nan"), D_err=float("nan"), c=float("nan"), t=t, y=t, cnt=t, H=t,
                    i0=0, i1=0, reached=False, slopes=t)
    D, D_err, c0 = _fit_line(best["H"][best["i0"]:best["i1"]], best["y"][best["i0"]:best["i1"]],
                             best["cnt"][best["i0"]:best["i1"]])
    return dict(best, D=D, D_err=D_err, c=c0)


def _by_depth(S: _Sums, base, acc, delta: float, zc, gam_of_z) -> pd.DataFrame:
    """The same estimator per 1 d slab of the layer against the local shear rate (Figure 9):
    ``z, gamma_dot, gd2, D, D_err, n, plateau``."""
    d = acc.d
    depth_edges = bin_edges(-delta, 0.0, max(acc.bins.dz, 1.0) * d)
    rows = []
    for b in range(len(depth_edges) - 1):
        zm = (zc >= depth_edges[b]) & (zc < depth_edges[b + 1])
        e_b = _estimate(S, base & zm[None, None, None, :])
        if not math.isfinite(e_b["D"]):
            continue
        zmid = 0.5 * (depth_edges[b] + depth_edges[b + 1])
        gamma = float("nan")
        if gam_of_z is not None and gam_of_z[0].size >= 2:
            # gamma_dot = du/dz = (k/delta) u for the exponential profile (eq. 3.1)
            gamma = float(np.interp(zmid, *gam_of_z))
        rows.append({"z": zmid, "gamma_dot": gamma, "gd2": gamma * d * d, "D": e_b["D"], "D_err": e_b["D_err"],
                     "n": int(e_b["cnt"][0]) if e_b["cnt"].size else 0, "plateau": e_b["reached"]})
    return pd.DataFrame(rows, columns=["z", "gamma_dot", "gd2", "D", "D_err", "n", "plateau"])


def _layer_average(by_depth: pd.DataFrame, est: dict, delta: float, d: float):
    """The layer's D: the average over its depth (§3d: "the spatial average of the diffusion
    coefficient over the entire flowing layer"), each interior 1 d slab weighted by its
    depth, not by how many grains were tracked there (detection and track length vary with
    depth; D grows with the shear rate, Figure 9).  Slabs whose MSD levelled off count; the
    plateau is reached when they are at least half the interior slabs.  Returns ``(D, D_err,
    reached, how, n_good, n_slab)``."""
    slab_in = by_depth[(by_depth["z"] > -delta + d) & (by_depth["z"] < -d)]
    good = slab_in[slab_in["plateau"].astype(bool)]
    n_slab = int(len(slab_in))
    reached = bool(n_slab > 0 and len(good) >= 0.5 * n_slab)
    if reached:
        D_layer = float(good["D"].mean())
        D_layer_err = float(np.sqrt(np.sum(good["D_err"].to_numpy() ** 2)) / len(good))
        how = "depth average of the interior 1 d slabs"
    elif est["reached"] or not n_slab:
        # too few pairs per slab (a short clip): the pooled interior curve, which has more
        D_layer, D_layer_err, reached = est["D"], est["D_err"], bool(est["reached"])
        how = "pooled interior start bins (too few slabs levelled off)"
    else:
        D_layer = float(slab_in["D"].mean())
        D_layer_err = float(np.sqrt(np.sum(slab_in["D_err"].to_numpy() ** 2)) / n_slab)
        how = "depth average of the interior 1 d slabs (not levelled off)"
    return D_layer, D_layer_err, reached, how, int(len(good)), n_slab


def layer_diffusion(acc, delta: float, k: float, field: pd.DataFrame | None = None,
                    min_n: int = 30, min_pairs: int = 400, x_max: float = 0.75,
                    warn: bool = True, min_share: float = 0.25) -> tuple[dict, pd.DataFrame]:
    """D where ``<ΔZ²>(Δt)`` of a filled accumulator is diffusive (see :func:`diffusion`).

    The global D uses start bins in the interior of the layer (more than a diameter below
    the surface; at each lag the mean path plus and minus two rms staying below the top
    row, ``-d/2``, and a diameter above ``-δ``: the free surface reflects and the bed
    absorbs excursions) in the first ``x_max`` of the streamwise range (downstream the
    shear rate, and so the fluctuations' decorrelation, vanish at the wall).  Lags count
    when they hold at least ``min_pairs`` pairs.

    Parameters
    ----------
    acc : FieldAccumulator
        Filled with :meth:`~FieldAccumulator.add` (and :meth:`~FieldAccumulator.add_residual`).
    delta, k : float
        Layer depth and the exponential profile's k (eq. 3.1).
    field : DataFrame, optional
        The binned velocity field, for the shear rate of each slab.

    Returns
    -------
    summary : dict
        ``D``, ``D_err``, ``noise_var`` (the intercept), ``msd`` (``[Δt, <ΔZ²>, pairs]``
        rows), ``D_window`` (``[Δt_0, Δt_1]``), ``D_window_strain`` (the same times the
        mean shear rate of the bins used), ``D_plateau`` (bool), ``D_warning`` (one line
        or None), ``D_local`` (the local ``d<ΔZ²>/dΔt / 2`` per lag).
    by_depth : DataFrame
        ``z, gamma_dot, gd2, D, D_err, n, plateau`` (Figure 9, the same estimator per 1 d slab).
    """
    d = acc.d
    zc = 0.5 * (acc.ze[:-1] + acc.ze[1:])
    xc = 0.5 * (acc.xe[:-1] + acc.xe[1:])
    ss, dof, mean, var, sxx, sxy, lagrangian = _residual_sums(acc)
    taus = acc.dt * acc.lags.astype(float)
    S = _Sums(ss, dof, sxx, sxy, taus, min_pairs, min_n, min_share)
    x_ok = xc <= acc.xe[0] + x_max * (acc.xe[-1] - acc.xe[0])
    base = _alive(acc, delta, k, mean, var, taus, zc, xc) & x_ok[None, None, :, None] & (dof > 0)
    gam_of_z = _shear_of_z(field, k, delta)
    inner = (zc > -delta + d) & (zc < -d)
    sel = inner if inner.any() else (zc > -delta) & (zc < 0)
    est = _estimate(S, base & sel[None, None, None, :])
    t, y = est["t"], est["y"]
    gmean = float(np.mean(np.interp(zc[sel], *gam_of_z))) if gam_of_z is not None else float("nan")
    window = ([float(t[est["i0"]]), float(t[est["i1"] - 1])] if t.size and est["i1"] > est["i0"]
              else [float("nan"), float("nan")])
    by_depth = _by_depth(S, base, acc, delta, zc, gam_of_z)
    D_layer, D_layer_err, reached, how, n_good, n_slab = _layer_average(by_depth, est, delta, d)
    msg = None
    if not reached:
        tl = window[1]
        msg = (f"D not measured where the motion is diffusive: <dZ^2>/(2 dt) still rising at the longest "
               f"lag with enough pairs in {n_slab - n_good} of {n_slab} depth slabs ({tl:.3g} time units"
               f"{'' if not math.isfinite(gmean) else f', strain {gmean * tl:.2g}'}); the reported D is a lower "
               "bound while the MSD is still ballistic -- use a longer video (or a longer maximum lag)")
        if warn:
            warnings.warn(msg, DiffusionWarning, stacklevel=3)
    summary = {"D": D_layer, "D_err": D_layer_err, "noise_var": est["c"],
               "D_pooled": est["D"], "D_slabs": [n_good, n_slab],
               "msd": [[float(a), float(b), int(c)] for a, b, c in zip(t, y, est["cnt"])],
               "D_local": [float(v) for v in est["slopes"]],
               "msd_stretched_time": [float(v) for v in est["H"]],
               "D_window": window,
               "D_window_strain": [gmean * w for w in window] if math.isfinite(gmean) else None,
               "D_plateau": reached, "D_warning": msg,
               "D_method": (how + "; path residual about the species' mean w(x, z) where the grain is"
                            if lagrangian else how + "; start-bin regression with the stretched time (one pass)")}
    return summary, by_depth
