"""The normal diffusivity D of the flowing layer from the non-affine mean-square path (paper §3d, Figure 9).

:func:`layer_diffusion` reads a filled :class:`~heapseg.kinematics.accumulate.FieldAccumulator`:
per start bin and lag, the spread of the residual path (the grain's normal steps minus
its species' mean step where it is); D is the long-time slope of ``<ΔZ²>`` against the lag,
taken where its running slope has converged (:func:`converged_window`: flat within its
jackknife error over a factor 4 in lag and agreeing with every later window), per 1 d slab
and for the layer, with a bootstrap interval over groups of tracks.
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

__all__ = ["DiffusionWarning", "diffusion", "layer_diffusion", "converged_window", "WINDOW_RATIO", "MEMORY_TIMES"]


class DiffusionWarning(HeapsegWarning):
    """The running slope of the mean-square path did not converge within the video."""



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
    time and only then ``2 D Δt``; with caging the local slope overshoots D first.  D is the
    fit ``2 D Δt + c`` on the first window where the running slope converged
    (:func:`converged_window`; ``c``: location noise ``2σ²`` minus the ballistic deficit).
    When no window converges, a one-line warning names the longest lag and the strain
    reached (see :func:`layer_diffusion`).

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


#: the converged window spans this factor in lag ("flat over at least a factor 4")
WINDOW_RATIO = 4.0
#: and starts at least this many velocity memory times in (the fit's own intercept, see
#: :func:`_memory_time`): an AR(1) velocity's line fit on [3 tau, 12 tau] is 1 % low, on
#: [2 tau, 8 tau] 3-4 %, which the flatness test cannot tell from noise on a few hundred frames
MEMORY_TIMES = 3.0


def _jack_se(f_full, f_rep):
    """Jackknife standard error of an estimate from its leave-one-group-out replicates (rows)."""
    f_rep = np.asarray(f_rep, float)
    g = f_rep.shape[0]
    return np.sqrt((g - 1.0) / g * np.sum((f_rep - f_rep.mean(axis=0)) ** 2, axis=0))


def _window_nodes(t, i0, i1):
    """Indices of the lags nearest ``t0 2^{j/2}``, j = 0..4, inside ``[i0, i1)`` (distinct)."""
    t0 = t[i0]
    nodes = []
    for j in range(5):
        target = t0 * 2.0 ** (0.5 * j)
        k = i0 + int(np.argmin(np.abs(np.log(t[i0:i1] / target))))
        if not nodes or k > nodes[-1]:
            nodes.append(k)
    return np.asarray(nodes)


def _chords(y, h, nodes):
    """Chord slopes of ``y`` against ``h`` between consecutive nodes (``y`` may have replicate rows)."""
    y = np.atleast_2d(y)
    return (y[:, nodes[1:]] - y[:, nodes[:-1]]) / (h[nodes[1:]] - h[nodes[:-1]])


def _line_slope(h, y):
    """OLS slope of ``y`` (rows: replicates) against ``h``: ``y = D h + c``."""
    y = np.atleast_2d(y)
    hc = h - h.mean()
    return (y - y.mean(axis=1, keepdims=True)) @ hc / np.sum(hc * hc)


def converged_window(t, msd, H=None, reps=None, pairs=None, ratio: float = WINDOW_RATIO,
                     z_crit: float = 2.5, rel_tol: float = 0.01, rel_prec: float = 0.05,
                     memory_times: float = MEMORY_TIMES):
    """Where the running slope of ``<ΔZ²>(Δt)`` has converged to its long-time value.

    The long-time diffusivity is the limit of the running Green-Kubo integral, the local
    slope ``d<ΔZ²>/dH`` (``H = 2 Δt``): with velocity memory it rises through the ballistic
    crossover, with caging it overshoots (the negative lobe of the velocity autocorrelation)
    and falls back; neither its maximum nor its value at one lag is the limit.  A window
    ``[Δt_0, ratio Δt_0]`` is *flat* when the four chord slopes between lags ``Δt_0 2^{j/2}``
    (j = 0..4) differ from their mean by less than ``rel_tol``, or show no trend (regression
    on j within ``z_crit`` standard errors, and the trend across the window below
    ``rel_prec`` of the slope, so that a slope known too poorly to tell does not pass) and
    no scatter beyond their errors (chi-square below its 99 % point).  It is *converged*
    when it is flat and the line fit ``D H + c`` on it agrees within ``z_crit`` standard
    errors with the fit on every later window (a broad maximum of the overshoot is flat,
    but not the limit), and it starts ``memory_times`` velocity memory times in (read from
    the window's own intercept, :func:`_memory_time`).  The window is the first converged
    one from the shortest lag up;
    D is the fit on it (``c``: location noise ``2σ²`` minus the ballistic deficit).

    Parameters
    ----------
    t, msd : array
        Lags and the mean-square non-affine path.
    H : array, optional
        Time the MSD is linear in when diffusive (default ``2 t``).
    reps : array, optional
        ``(G, lags)`` leave-one-group-out MSD curves (groups of tracks) for the errors;
        without them the errors of a chord over ``[a, b]`` are taken as ``sqrt(6 b / pairs_b)``
        of it (independent segments of a Markovian path).
    pairs : array, optional
        Pairs per lag (for the errors without ``reps``).
    ratio : float
        The window spans ``[Δt_0, ratio Δt_0]`` (default :data:`WINDOW_RATIO`).
    z_crit, rel_tol, rel_prec : float
        Standard errors, relative spread and relative trend that count as flat.
    memory_times : float
        Least start of the window in velocity memory times (default :data:`MEMORY_TIMES`).

    Returns
    -------
    (i0, i1, converged, local_slopes) : the window is ``t[i0:i1]``; when no window converged
    it is the last one that fits (the longest lags), ``converged`` False.
    """
    t = np.asarray(t, float)
    y = np.asarray(msd, float)
    h = 2.0 * t if H is None else np.asarray(H, float)
    s = _local_slopes(t, y, h)
    n = t.size
    wins = []
    for i0 in range(n):
        i1 = int(np.searchsorted(t, ratio * t[i0] * (1 - 1e-9)))
        if i1 >= n:
            break
        nodes = _window_nodes(t, i0, i1 + 1)
        if nodes.size >= 3:
            wins.append((i0, i1 + 1, nodes))
    if not wins:
        return 0, n, False, s
    # the line fit on every window, and its leave-one-group-out replicates
    fits = np.array([_line_slope(h[a:b], y[a:b])[0] for a, b, _ in wins])
    fit_reps = (np.stack([_line_slope(h[a:b], reps[:, a:b]) for a, b, _ in wins], axis=1)
                if reps is not None and len(reps) >= 4 else None)
    for k, (i0, i1, nodes) in enumerate(wins):
        if not _flat(y, h, nodes, reps, pairs, t, z_crit, rel_tol, rel_prec):
            continue
        if not _agrees_later(fits, fit_reps, k, wins, pairs, t, z_crit, rel_tol):
            continue
        if t[i0] >= memory_times * _memory_time(h[i0:i1], y[i0:i1], t[i0:i1], fits[k]):
            return i0, i1, True, s
    return wins[-1][0], wins[-1][1], False, s


def _memory_time(h, y, t, D) -> float:
    """The velocity memory time the line ``D H + c`` on a window implies (0 when none shows).

    For a velocity whose autocorrelation has the first moment ``tau_1`` (the Green-Kubo
    integral's approach to D), the long-time mean-square path is ``2 D (Δt - tau_1)`` (an
    AR(1) velocity: ``tau_1`` its correlation time), so the window's intercept, read at the
    window's own stretched-time scale, is ``-2 D tau_1``.  Localisation noise adds ``+2σ²`` and
    a cage ``+2σ_y²`` (both make the estimate shorter, never longer)."""
    if not (D > 0) or h.size < 2:
        return 0.0
    c = float(np.mean(y) - D * np.mean(h))
    return max(0.0, -c / D) * float(np.mean(t) / np.mean(h))


def _agrees_later(fits, fit_reps, k, wins, pairs, t, z_crit, rel_tol) -> bool:
    """The window fit ``k`` agrees with the fits of all later windows within their error."""
    later = fits[k + 1:]
    if later.size == 0:
        return True
    diff = later - fits[k]
    if fit_reps is not None:
        se = _jack_se(diff, fit_reps[:, k + 1:] - fit_reps[:, [k]])
    else:
        ends = np.array([b - 1 for _, b, _ in wins[k + 1:]])
        pp = np.maximum(np.asarray(pairs, float)[ends], 1.0) if pairs is not None else np.ones(ends.size)
        se = np.abs(later) * np.sqrt(6.0 * (t[ends] / t[0]) / pp)
    ok = (np.abs(diff) <= z_crit * se) | (np.abs(diff) <= rel_tol * abs(fits[k]))
    return bool(np.all(ok))


def _flat(y, h, nodes, reps, pairs, t, z_crit, rel_tol, rel_prec) -> bool:
    """The chord slopes on ``nodes`` are flat within their errors (see :func:`converged_window`)."""
    c = _chords(y, h, nodes)[0]
    mean = float(np.mean(c))
    if not mean > 0:
        return False
    if np.max(np.abs(c - mean)) <= rel_tol * mean:
        return True
    j = np.arange(c.size, dtype=float)
    jc = j - j.mean()
    trend = float(np.sum(jc * c) / np.sum(jc * jc))
    if abs(trend) * (c.size - 1) > rel_prec * mean:
        return False
    if reps is not None and len(reps) >= 4:
        cr = _chords(reps, h, nodes)
        se = _jack_se(c, cr)
        tr_rep = (cr - cr.mean(axis=1, keepdims=True)) @ jc / np.sum(jc * jc)
        se_trend = float(_jack_se(trend, tr_rep))
    else:
        tf = t / t[0] if t[0] > 0 else t
        pp = np.maximum(np.asarray(pairs, float)[nodes[1:]], 1.0) if pairs is not None else np.ones(c.size)
        se = np.abs(c) * np.sqrt(6.0 * tf[nodes[1:]] / pp)
        se_trend = float(np.sqrt(np.sum((jc * se) ** 2)) / np.sum(jc * jc))
    se = np.maximum(se, 1e-12 * abs(mean))
    chi2 = float(np.sum(((c - mean) / se) ** 2))
    chi2_99 = {1: 6.63, 2: 9.21, 3: 11.34}.get(c.size - 1, 11.34)
    return bool(abs(trend) <= z_crit * max(se_trend, 1e-300) and chi2 <= chi2_99)


@dataclass(frozen=True)
class _Sums:
    """What every estimate of :func:`layer_diffusion` reads: per (lag, species, x, z) start
    group the residual sum of squares ``ss`` and its degrees of freedom ``dof`` (and the same
    per group of tracks, ``ss_g``, ``n_g``, or None), the stretching regression sums
    ``sxx, sxy``, the lags ``taus`` and the pair thresholds."""

    ss: np.ndarray
    dof: np.ndarray
    sxx: np.ndarray
    sxy: np.ndarray
    taus: np.ndarray
    min_pairs: int
    min_n: int
    min_share: float
    ss_g: np.ndarray | None = None
    n_g: np.ndarray | None = None


def _residual_sums(acc):
    """``(ss, dof, mean, var, sxx, sxy, lagrangian, ss_g, n_g)`` of the accumulator: the path
    residual of the second pass (:meth:`FieldAccumulator.add_residual`) where it was summed,
    else the start-bin regression residual; ``ss_g, n_g`` per group of tracks (second pass)."""
    ss, dof, mean, var, sxx, sxy = acc._residual()
    # with the second pass (add_residual) the spread is that of the path about the
    # species' mean motion where the grain is: already non-affine, no stretching correction
    rg = getattr(acc, "r_groups", None)
    lagrangian = bool(rg is not None and rg[:, :, 0].sum() > 0)
    ss_g = n_g = None
    if lagrangian:
        rn_g, r1_g, r2_g = (rg[:, :, i] for i in range(3))
        rn, r1 = rn_g.sum(axis=0), r1_g.sum(axis=0)
        ok_r = rn >= 4
        # the mean path left per species and depth row, pooled along x: a bin's own mean
        # rests on few independent paths at long lags (a track's pairs overlap) and
        # subtracting it would take their spread with it (-10 % at 10 correlation times)
        rn_row, r1_row = rn.sum(axis=-2, keepdims=True), r1.sum(axis=-2, keepdims=True)
        m = np.broadcast_to(np.where(rn_row > 0, r1_row / np.maximum(rn_row, 1), 0.0), rn.shape)
        # each group's squares about the bin's mean path (they sum to the bin's residual)
        ss_g = np.where(ok_r[None], np.maximum(r2_g - 2.0 * m[None] * r1_g + m[None] ** 2 * rn_g, 0.0), 0.0)
        n_g = np.where(ok_r[None], rn_g, 0.0)
        ss = ss_g.sum(axis=0)
        dof = np.where(ok_r, rn - 1, 0)
        sxy = np.zeros_like(sxy)
    return ss, dof, mean, var, sxx, sxy, lagrangian, ss_g, n_g


def _alive(acc, delta: float, k: float, mean, var, dof, taus, zc, xc) -> np.ndarray:
    """Start groups whose mean path (plus and minus two rms) stays inside the layer and short
    of the end of the analysed range at each lag."""
    d = acc.d
    # the mean path (minus two rms) of a start bin stays a diameter above the layer bottom.
    # There the rms is the depth row's, pooled along x (the bins' variances weighted by
    # their pairs): a bin's own variance would select the start bins on the very spread
    # measured -- near the bed the bins whose excursions happened to be small passed, and
    # the bottom slab's D read 20-25 % low on exact walks with velocity memory
    rms_row = np.sqrt(np.maximum(_row_pooled(var, dof), 0.0))
    alive = zc[None, None, None, :] + mean - 2.0 * rms_row > -delta + d
    # and (two rms) below the top row, where the free surface reflects excursions.  Here
    # the bin's own rms, as before: with the row's, the top slabs of the rendered test
    # videos (tracked, and their exact paths in the same view) read 50-80 % high, for a
    # cause not pinned down; on exact walks either choice reads within 1 %
    rms = np.sqrt(np.maximum(var, 0.0))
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


def _row_pooled(var, dof):
    """``var`` (lag, species, x, z) replaced by its depth row's mean over x, weighted by ``dof``
    (each bin keeps its own value where its row has no pairs)."""
    w = np.maximum(np.asarray(dof, float), 0.0)
    num = (np.nan_to_num(var) * w).sum(axis=2, keepdims=True)
    den = w.sum(axis=2, keepdims=True)
    return np.where(den > 0, num / np.maximum(den, 1e-300), var)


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
    """``(Δt, <ΔZ²>, pairs, H, groups)`` up to lag index ``last`` over one set of start bins --
    those still valid at its longest lag -- so that the curve's composition does not change
    with the lag (a D that varies in the layer would otherwise bend it); H is the stretched
    time; ``groups`` the per-group ``(sums of squares, pairs)``, ``(G, last)`` each, or None."""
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
    groups = None
    if S.ss_g is not None:
        gl = g[:last]
        groups = (np.where(gl[None], S.ss_g[:, :last], 0.0).sum(axis=(2, 3, 4)),
                  np.where(gl[None], S.n_g[:, :last], 0.0).sum(axis=(2, 3, 4)))
    return S.taus[:last], tot[:last] / cnt[:last], cnt[:last], H, groups


def _leave_one_out(groups):
    """``(G, lags)`` MSD curves with one group of tracks left out each."""
    tot_g, cnt_g = groups
    tot, cnt = tot_g.sum(axis=0), cnt_g.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (tot[None] - tot_g) / np.maximum(cnt[None] - cnt_g, 1.0)


def _fit_window(e):
    """D and its error of the line ``D H + c`` on the window of an estimate ``e`` (jackknife
    over groups of tracks when there are groups, else the formal least-squares error)."""
    i0, i1 = e["i0"], e["i1"]
    h, y = e["H"][i0:i1], e["y"][i0:i1]
    if h.size < 2:
        return float("nan"), float("nan"), float("nan")
    D = float(_line_slope(h, y)[0])
    c0 = float(np.mean(y) - D * np.mean(h))
    if e["reps"] is not None:
        D_err = float(_jack_se(D, _line_slope(h, e["reps"][:, i0:i1])))
    else:
        D_err = _fit_line(h, y, e["cnt"][i0:i1])[1]
    return D, D_err, c0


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
    inlet, where the spread is confined) and on which the running slope converged
    (:func:`converged_window`); failing that, the longest representative one (reported as
    not converged)."""
    lasts, share = _candidates(S, g0)
    best = None
    # the longest representative set, else (if none gives a curve) the longest of any: only
    # that curve is judged (a shorter one would "converge" where the later lags disagree)
    order = ([e for e in lasts if share[e - 1] >= S.min_share]
             + [e for e in lasts if share[e - 1] < S.min_share])
    for last in order:
        t, y, c, H, groups = _curve(S, g0, last)
        if t.size < 2:
            continue
        reps = _leave_one_out(groups) if groups is not None else None
        i0, i1, reached, slopes = converged_window(t, y, H=H, reps=reps, pairs=c)
        best = dict(t=t, y=y, cnt=c, H=H, i0=i0, i1=i1, reached=reached, slopes=slopes, reps=reps, groups=groups)
        break
    if best is None:
        t = np.zeros(0)
        return dict(D=float("nan"), D_err=float("nan"), c=float("nan"), t=t, y=t, cnt=t, H=t,
                    i0=0, i1=0, reached=False, slopes=t, reps=None, groups=None)
    D, D_err, c0 = _fit_window(best)
    return dict(best, D=D, D_err=D_err, c=c0)


def _by_depth(S: _Sums, base, acc, delta: float, zc, gam_of_z):
    """The same estimator per 1 d slab of the layer against the local shear rate (Figure 9):
    ``z, gamma_dot, gd2, D, D_err, n, plateau`` (the running slope converged), ``t0, t1``
    (the window) and ``strain0, strain1`` (the window times the slab's shear rate); and the
    slabs' estimates (for the bootstrap)."""
    d = acc.d
    depth_edges = bin_edges(-delta, 0.0, max(acc.bins.dz, 1.0) * d)
    rows, ests = [], []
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
        t0, t1 = float(e_b["t"][e_b["i0"]]), float(e_b["t"][e_b["i1"] - 1])
        rows.append({"z": zmid, "gamma_dot": gamma, "gd2": gamma * d * d, "D": e_b["D"], "D_err": e_b["D_err"],
                     "n": int(e_b["cnt"][0]) if e_b["cnt"].size else 0, "plateau": e_b["reached"],
                     "t0": t0, "t1": t1, "strain0": gamma * t0, "strain1": gamma * t1})
        ests.append(e_b)
    cols = ["z", "gamma_dot", "gd2", "D", "D_err", "n", "plateau", "t0", "t1", "strain0", "strain1"]
    return pd.DataFrame(rows, columns=cols), ests


def _interior(by_depth: pd.DataFrame, delta: float, d: float):
    """Boolean mask of the interior slabs (more than a diameter from the surface and from -δ)."""
    return ((by_depth["z"] > -delta + d) & (by_depth["z"] < -d)).to_numpy(bool)


def _layer_average(by_depth: pd.DataFrame, est: dict, delta: float, d: float):
    """The layer's D: the average over its depth (§3d: "the spatial average of the diffusion
    coefficient over the entire flowing layer"), each interior 1 d slab weighted by its
    depth, not by how many grains were tracked there (detection and track length vary with
    depth; D grows with the shear rate, Figure 9).  Slabs whose running slope converged
    count; the layer's D is converged when they are at least half the interior slabs.
    Returns ``(D, D_err, reached, how, n_good, n_slab, used)`` (``used``: mask of the slabs
    averaged, or None for the pooled curve)."""
    inner = _interior(by_depth, delta, d)
    slab_in = by_depth[inner]
    conv = by_depth["plateau"].astype(bool).to_numpy()
    good = by_depth[inner & conv]
    n_slab = int(len(slab_in))
    reached = bool(n_slab > 0 and len(good) >= 0.5 * n_slab)
    if reached:
        D_layer = float(good["D"].mean())
        D_layer_err = float(np.sqrt(np.sum(good["D_err"].to_numpy() ** 2)) / len(good))
        how, used = "depth average of the interior 1 d slabs (converged)", inner & conv
    elif est["reached"] or not n_slab:
        # too few pairs per slab (a short clip): the pooled interior curve, which has more
        D_layer, D_layer_err, reached = est["D"], est["D_err"], bool(est["reached"])
        how, used = "pooled interior start bins (too few slabs converged)", None
    else:
        D_layer = float(slab_in["D"].mean())
        D_layer_err = float(np.sqrt(np.sum(slab_in["D_err"].to_numpy() ** 2)) / n_slab)
        how, used = "depth average of the interior 1 d slabs (not converged)", inner
    return D_layer, D_layer_err, reached, how, int(len(good)), n_slab, used


def _bootstrap_layer(ests, est, used, n_boot: int = 200, conf: float = 0.95, seed: int = 0):
    """Percentile interval of the layer's D over groups of tracks resampled with replacement
    (each slab's window held; the layer's D their depth average, as :func:`_layer_average`)."""
    chosen = [est] if used is None else [e for e, u in zip(ests, used) if u]
    if not chosen or any(e["groups"] is None for e in chosen):
        return [float("nan"), float("nan")]
    G = chosen[0]["groups"][0].shape[0]
    rng = np.random.default_rng(seed)
    W = np.stack([np.bincount(rng.integers(0, G, G), minlength=G) for _ in range(n_boot)]).astype(float)
    Ds = []
    for e in chosen:
        i0, i1 = e["i0"], e["i1"]
        tot_g, cnt_g = (a[:, i0:i1] for a in e["groups"])
        with np.errstate(invalid="ignore", divide="ignore"):
            y = (W @ tot_g) / np.maximum(W @ cnt_g, 1.0)
        Ds.append(_line_slope(e["H"][i0:i1], y))
    Dl = np.mean(np.stack(Ds), axis=0)
    a = (1 - conf) / 2
    lo, hi = np.nanquantile(Dl, [a, 1 - a])
    return [float(lo), float(hi)]


def _warning(reached, window, gmean, n_good, n_slab, unit):
    """The one-line message when D did not converge (None when it did)."""
    if reached:
        return None
    tl = window[1]
    if not n_slab:
        return (f"D not measured: no interior depth slab of the layer holds {WINDOW_RATIO:g}x in lag of "
                f"pairs (longest lag {tl:.3g} {unit}); use a longer video")
    strain = f"strain {gmean * tl:.2g} reached" if math.isfinite(gmean) else "strain unknown (no shear rate)"
    return (f"D not converged: the running slope of <dZ^2> is not flat within its error over a factor "
            f"{WINDOW_RATIO:g} in lag from {MEMORY_TIMES:g} memory times on in {n_slab - n_good} of {n_slab} depth slabs (longest lag {tl:.3g} {unit}, "
            f"{strain}); the reported D is a lower bound while the slope still rises "
            "(velocity memory) and too high while it still falls (caging) -- use a longer video "
            "(or a longer maximum lag)")


def layer_diffusion(acc, delta: float, k: float, field: pd.DataFrame | None = None,
                    min_n: int = 30, min_pairs: int = 400, x_max: float = 0.75,
                    warn: bool = True, min_share: float = 0.25, n_boot: int = 200) -> tuple[dict, pd.DataFrame]:
    """The long-time D of a filled accumulator where its running slope converged (see :func:`diffusion`).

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
    n_boot : int
        Replicates of the bootstrap over groups of tracks for the layer's interval.

    Returns
    -------
    summary : dict
        ``D``, ``D_err``, ``D_ci`` (bootstrap interval over groups of tracks, 95 %),
        ``noise_var`` (the intercept), ``msd`` (``[Δt, <ΔZ²>, pairs]`` rows), ``D_window``
        (``[Δt_0, Δt_1]`` of the pooled curve), ``D_window_strain`` (the same times the
        mean shear rate of the bins used), ``D_plateau`` (bool: converged), ``D_warning``
        (one line or None), ``D_local`` (the local ``d<ΔZ²>/dΔt / 2`` per lag).
    by_depth : DataFrame
        ``z, gamma_dot, gd2, D, D_err, n, plateau, t0, t1, strain0, strain1`` (Figure 9,
        the same estimator per 1 d slab, with its window in time and in strain).
    """
    d = acc.d
    zc = 0.5 * (acc.ze[:-1] + acc.ze[1:])
    xc = 0.5 * (acc.xe[:-1] + acc.xe[1:])
    ss, dof, mean, var, sxx, sxy, lagrangian, ss_g, n_g = _residual_sums(acc)
    taus = acc.dt * acc.lags.astype(float)
    S = _Sums(ss, dof, sxx, sxy, taus, min_pairs, min_n, min_share, ss_g, n_g)
    x_ok = xc <= acc.xe[0] + x_max * (acc.xe[-1] - acc.xe[0])
    base = _alive(acc, delta, k, mean, var, dof, taus, zc, xc) & x_ok[None, None, :, None] & (dof > 0)
    gam_of_z = _shear_of_z(field, k, delta)
    inner = (zc > -delta + d) & (zc < -d)
    sel = inner if inner.any() else (zc > -delta) & (zc < 0)
    est = _estimate(S, base & sel[None, None, None, :])
    t, y = est["t"], est["y"]
    gmean = float(np.mean(np.interp(zc[sel], *gam_of_z))) if gam_of_z is not None else float("nan")
    window = ([float(t[est["i0"]]), float(t[est["i1"] - 1])] if t.size and est["i1"] > est["i0"]
              else [float("nan"), float("nan")])
    by_depth, ests = _by_depth(S, base, acc, delta, zc, gam_of_z)
    D_layer, D_layer_err, reached, how, n_good, n_slab, used = _layer_average(by_depth, est, delta, d)
    D_ci = _bootstrap_layer(ests, est, used, n_boot=n_boot) if n_boot >= 20 else [float("nan")] * 2
    if not reached and len(by_depth):
        # the longest lag any slab reached, for the message
        window = [window[0], max(window[1], float(by_depth["t1"].max()))]
    msg = _warning(reached, window, gmean, n_good, n_slab, getattr(acc, "time_unit", "frame"))
    if msg and warn:
        warnings.warn(msg, DiffusionWarning, stacklevel=3)
    summary = {"D": D_layer, "D_err": D_layer_err, "D_ci": D_ci, "noise_var": est["c"],
               "D_pooled": est["D"], "D_slabs": [n_good, n_slab],
               "msd": [[float(a), float(b), int(c)] for a, b, c in zip(t, y, est["cnt"])],
               "D_local": [float(v) for v in est["slopes"]],
               "msd_stretched_time": [float(v) for v in est["H"]],
               "D_window": window,
               "D_window_strain": [gmean * w for w in window] if math.isfinite(gmean) else None,
               "D_plateau": reached, "D_warning": msg,
               "D_method": (how + "; converged running slope over a factor 4 in lag; path residual about "
                            "the species' mean w(x, z) where the grain is" if lagrangian
                            else how + "; start-bin regression with the stretched time (one pass)")}
    return summary, by_depth
