"""Kinematics from tracks in the rising surface frame (paper §3).

All functions are unit-agnostic: tracks carry ``frame, particle, xs, zs`` in
some length unit (pixels or metres), ``dt`` is the time of one frame (1 for
frames, ``1/fps`` for seconds) and ``d`` the particle diameter in the same
length unit.  Bins are given in diameters.

Building blocks (also used by the species-resolved analysis):

* :func:`displacements` -- finite-difference velocities between detections
  ``lag`` frames apart of the same track, at the mid-point;
* :func:`bin_fields` -- binned ``u(x, z)``, ``w(x, z)`` with counts and
  standard errors (optionally per group, e.g. species);
* :func:`surface_profiles` -- ``u_s(x)`` (extrapolated to z = 0 by an
  exponential fit of the top of each column) and ``delta(x)`` from
  ``u(x, -delta) = 0.1 u_s(x)``;
* :func:`fit_surface_velocity` -- linear fit of ``u_s(x)``: intercept, slope, L;
* :func:`fit_k` -- k from the collapse of ``u/u_s`` against ``z/delta`` (eq. 3.1);
* :func:`flow_rate` -- ``q(x) = ∫ u dz``;
* :func:`diffusion` -- D from the mean-square non-affine normal displacement,
  ``<ΔZ²> = 2 D Δt`` (§3d), overall and per depth against ``γ̇ d²`` (Figure 9).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numba import njit

from heapseg.errors import HeapsegWarning, InputError, check_positive

__all__ = ["Bins", "DiffusionWarning", "surface_level", "MAX_LAG_FRAMES", "lag_grid", "plateau_window", "displacements", "bin_edges", "bin_fields", "surface_profiles",
           "fit_surface_velocity", "fit_k", "flow_rate", "diffusion", "w_model", "u_model",
           "compute_kinematics", "Kinematics", "FieldAccumulator", "kinematics_from"]


@dataclass(frozen=True)
class Bins:
    """Bin sizes in particle diameters.

    Parameters
    ----------
    dx : float
        Streamwise bin width, diameters.
    dz : float
        Normal bin height, diameters.
    z_min : float
        Deepest bin edge, diameters below the surface (positive number).
    """

    dx: float = 5.0
    dz: float = 0.5
    z_min: float = 14.0

    def __post_init__(self):
        check_positive(self.dx, "--bin-x")
        check_positive(self.dz, "--bin-z")
        check_positive(self.z_min, "--depth")


def displacements(tracks: pd.DataFrame, lag: int = 1, dt: float = 1.0, extra=("species",)) -> pd.DataFrame:
    """Finite-difference velocities of every track over ``lag`` frames.

    Returns one row per pair of detections of a track exactly ``lag`` frames
    apart: ``particle, frame`` (the earlier), ``x, z`` (the mid-point), ``dx, dz``
    (displacements), ``u, w`` (``dx/(lag dt)``, ``dz/(lag dt)``) and the columns
    of ``extra`` present in ``tracks`` (taken at the earlier detection).
    """
    need = {"frame", "particle", "xs", "zs"}
    if not need <= set(tracks.columns):
        raise InputError(f"tracks need columns {sorted(need)}")
    t = tracks.sort_values(["particle", "frame"], kind="stable")
    p = t["particle"].to_numpy()
    f = t["frame"].to_numpy()
    x = t["xs"].to_numpy(float)
    z = t["zs"].to_numpy(float)
    n = len(t)
    if n <= lag:
        return pd.DataFrame(columns=["particle", "frame", "x", "z", "dx", "dz", "u", "w"])
    # the detection `lag` frames later of the same particle, if present: search forward
    i = np.arange(n - 1)
    j = np.searchsorted(p * (f.max() + lag + 1) + f, p[:-1] * (f.max() + lag + 1) + f[:-1] + lag)
    j = np.minimum(j, n - 1)
    ok = (p[j] == p[i]) & (f[j] - f[i] == lag)
    i, j = i[ok], j[ok]
    step = lag * dt
    out = pd.DataFrame({
        "particle": p[i], "frame": f[i],
        "x": 0.5 * (x[i] + x[j]), "z": 0.5 * (z[i] + z[j]),
        "dx": x[j] - x[i], "dz": z[j] - z[i],
    })
    out["u"] = out["dx"] / step
    out["w"] = out["dz"] / step
    for c in extra:
        if c in t.columns:
            out[c] = t[c].to_numpy()[i]
    return out


def bin_edges(lo: float, hi: float, width: float) -> np.ndarray:
    """Edges from ``lo`` to at least ``hi`` in steps of ``width``."""
    n = max(1, int(math.ceil((hi - lo) / width - 1e-9)))
    return lo + width * np.arange(n + 1)


def bin_fields(disp: pd.DataFrame, d: float, bins: Bins = Bins(), x_range=None, by: str | None = None,
               values=("u", "w")) -> pd.DataFrame:
    """Binned means with standard errors and counts.

    Parameters
    ----------
    disp : DataFrame
        From :func:`displacements` (columns ``x, z`` and the ``values``).
    d : float
        Particle diameter (length unit of ``disp``).
    bins : Bins
    x_range : (float, float), optional
        Streamwise range (default: the data's).
    by : str, optional
        A column to group by as well (e.g. ``"species"``).

    Returns
    -------
    DataFrame with ``x, z`` (bin centres), ``[by]``, for each value ``v``: ``v``,
    ``v_err`` (standard error of the mean), and ``n``; ``ix, iz`` bin indices.
    """
    if len(disp) == 0:
        raise InputError("no linked displacements to bin (no particles tracked?)")
    x = disp["x"].to_numpy(float)
    z = disp["z"].to_numpy(float)
    if x_range is None:
        x_range = (float(np.floor(x.min() / (bins.dx * d)) * bins.dx * d), float(x.max()))
    xe = bin_edges(x_range[0], x_range[1], bins.dx * d)
    ze = bin_edges(-bins.z_min * d, 0.5 * d, bins.dz * d)
    ix = np.searchsorted(xe, x, side="right") - 1
    iz = np.searchsorted(ze, z, side="right") - 1
    ok = (ix >= 0) & (ix < len(xe) - 1) & (iz >= 0) & (iz < len(ze) - 1)
    df = pd.DataFrame({"ix": ix[ok], "iz": iz[ok]})
    keys = ["ix", "iz"]
    if by is not None:
        df[by] = disp[by].to_numpy()[ok]
        keys = [by] + keys
    for v in values:
        df[v] = disp[v].to_numpy(float)[ok]
    g = df.groupby(keys, sort=True)
    res = g[list(values)].mean()
    cnt = g.size().rename("n")
    sd = g[list(values)].std(ddof=1)
    res = res.join(cnt)
    for v in values:
        res[f"{v}_err"] = sd[v] / np.sqrt(res["n"])
    res = res.reset_index()
    res["x"] = 0.5 * (xe[res["ix"]] + xe[res["ix"] + 1])
    res["z"] = 0.5 * (ze[res["iz"]] + ze[res["iz"] + 1])
    cols = (["x", "z"] + ([by] if by else []) + [c for v in values for c in (v, f"{v}_err")]
            + ["n", "ix", "iz"])
    return res[cols]


def u_model(z, us, k, delta):
    """Eq. 3.1 profile shape: ``u_s exp(k z / delta)``."""
    return us * np.exp(k * np.asarray(z) / delta)


def w_model(z, q, L, k, delta):
    """Eq. 3.2: ``w = q/(L(1 - e^-k)) (e^{kz/δ} - 1)`` in the rising frame."""
    return q / (L * (1 - math.exp(-k))) * (np.exp(k * np.asarray(z) / delta) - 1)


def surface_profiles(field: pd.DataFrame, d: float, min_n: int = 10, crit: float = 0.1) -> pd.DataFrame:
    """Surface velocity and layer depth per streamwise bin.

    ``u_s(x)``: a weighted least-squares fit of ``ln u = ln u_s + z/λ`` to the
    bins of the column with ``u > 0.25 max u`` (the upper layer, where eq. 3.1
    holds and the signal is strong), evaluated at z = 0 -- the surface, half a
    diameter above the top centres.  ``delta(x)``: the depth where the binned
    profile, read downward, first falls below ``crit * u_s`` (linear
    interpolation between bin centres; the paper's 10 % criterion).

    Returns DataFrame ``x, u_s, u_s_err, delta, n`` (n: displacements in the column).
    """
    rows = []
    for x, col in field.groupby("x", sort=True):
        col = col[col["n"] >= min_n].sort_values("z", ascending=False)
        n = int(col["n"].sum())
        if len(col) < 3:
            continue
        u = col["u"].to_numpy(float)
        z = col["z"].to_numpy(float)
        umax = np.max(u)
        if not umax > 0:
            continue
        top = (u > 0.25 * umax) & (z > z[np.argmax(u)] - 6 * d)
        if top.sum() < 2:
            continue
        wts = col["n"].to_numpy(float)[top]
        A = np.c_[np.ones(top.sum()), z[top]]
        W = np.sqrt(wts)
        coef, *_ = np.linalg.lstsq(A * W[:, None], np.log(u[top]) * W, rcond=None)
        us = float(math.exp(coef[0]))
        # uncertainty: propagate the top bin's relative error
        rel = float(np.nanmedian(col["u_err"].to_numpy(float)[top] / u[top]))
        # delta: first crossing below crit*us going down from the top bin
        thr = crit * us
        delta = float("nan")
        start = int(np.argmax(u))
        for i in range(start, len(u) - 1):
            if u[i] >= thr > u[i + 1]:
                delta = -(z[i] + (u[i] - thr) / (u[i] - u[i + 1]) * (z[i + 1] - z[i]))
                break
        rows.append({"x": float(x), "u_s": us, "u_s_err": us * rel, "delta": delta, "n": n})
    return pd.DataFrame(rows, columns=["x", "u_s", "u_s_err", "delta", "n"])


def fit_surface_velocity(profiles: pd.DataFrame, x_max: float | None = None) -> dict:
    """Linear fit ``u_s(x) = us_inlet + us_slope x`` (weighted by counts).

    Returns ``us_inlet``, ``us_slope``, ``L`` (x where the fit vanishes, ``-us_inlet/us_slope``).
    """
    p = profiles.dropna(subset=["u_s"])
    if x_max is not None:
        p = p[p["x"] <= x_max]
    if len(p) < 2:
        return {"us_inlet": float(p["u_s"].mean()) if len(p) else float("nan"),
                "us_slope": float("nan"), "L": float("nan")}
    w = np.sqrt(p["n"].to_numpy(float))
    A = np.c_[np.ones(len(p)), p["x"].to_numpy(float)]
    (a, b), *_ = np.linalg.lstsq(A * w[:, None], p["u_s"].to_numpy(float) * w, rcond=None)
    L = -a / b if b < 0 else float("nan")
    return {"us_inlet": float(a), "us_slope": float(b), "L": float(L)}


def fit_k(field: pd.DataFrame, profiles: pd.DataFrame, delta: float, min_n: int = 10) -> tuple[float, pd.DataFrame]:
    """k from the collapse of ``u/u_s(x)`` against ``z/δ̄`` (eq. 3.1).

    Fits ``ln(u/u_s) = k z/δ̄`` through the origin over bins with
    ``-δ̄ < z < 0`` and ``u > 0``, weighted by counts.  Returns ``(k, collapse)``
    where ``collapse`` has ``x, zeta = z/δ̄, ratio = u/u_s, ratio_err, n``.
    """
    m = field.merge(profiles[["x", "u_s"]], on="x")
    m = m[(m["n"] >= min_n) & (m["u_s"] > 0)]
    m = m.assign(zeta=m["z"] / delta, ratio=m["u"] / m["u_s"], ratio_err=m["u_err"] / m["u_s"])
    sel = m[(m["zeta"] > -1) & (m["zeta"] < 0) & (m["ratio"] > 0)]
    if len(sel) < 3:
        return float("nan"), m[["x", "zeta", "ratio", "ratio_err", "n"]]
    w = sel["n"].to_numpy(float)
    zz = sel["zeta"].to_numpy(float)
    y = np.log(sel["ratio"].to_numpy(float))
    k = float(np.sum(w * zz * y) / np.sum(w * zz * zz))
    return k, m[["x", "zeta", "ratio", "ratio_err", "n"]].reset_index(drop=True)


def flow_rate(field: pd.DataFrame, d: float, bins: Bins = Bins(), min_n: int = 5,
              delta: float | None = None) -> pd.DataFrame:
    """``q(x) = ∫ u dz`` over each column of bins, from ``z = -delta`` (the bottom of the
    flowing layer; default the deepest bin edge) to the surface z = 0.

    Bins with fewer than ``min_n`` displacements (e.g. the gaps between rows of beads
    when the bins are finer than a diameter) take u interpolated between their
    neighbours, so the integral does not lose their height; above the top populated
    bin u is held at its value up to the surface.

    Returns DataFrame ``x, q``.
    """
    dz = bins.dz * d
    zc = -bins.z_min * d + dz * (np.arange(int(math.ceil(bins.z_min / bins.dz))) + 0.5)
    rows = []
    for x, col in field.groupby("x", sort=True):
        col = col[col["n"] >= min_n].sort_values("z")
        if len(col) < 2:
            continue
        zz, uu = col["z"].to_numpy(float), col["u"].to_numpy(float)
        u_all = np.interp(zc, zz, uu, left=0.0, right=uu[-1])
        w = np.ones_like(zc)
        if delta is not None and math.isfinite(delta):
            # fraction of each bin above -delta
            w = np.clip((zc + 0.5 * dz + delta) / dz, 0.0, 1.0)
        rows.append({"x": float(x), "q": float(np.sum(u_all * w) * dz)})
    return pd.DataFrame(rows, columns=["x", "q"])


#: default longest lag of the MSD, frames (``--max-lag`` overrides, in seconds)
MAX_LAG_FRAMES = 256


def lag_grid(max_lag: int) -> np.ndarray:
    """Lags (frames) at which the MSD is accumulated: 1..8, then ~1.19x apart up to ``max_lag``."""
    max_lag = max(1, int(max_lag))
    lags = set(range(1, min(8, max_lag) + 1))
    v = 8.0
    while v < max_lag:
        v *= 2 ** 0.25
        lags.add(min(int(round(v)), max_lag))
    return np.array(sorted(lags), dtype=np.int64)


class DiffusionWarning(HeapsegWarning):
    """The mean-square displacement never became diffusive within the video."""


class GeometryWarning(HeapsegWarning):
    """The measured flow runs against the surface line (a misplaced or reversed line)."""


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
    one-line warning says so (see :meth:`FieldAccumulator.diffusion`).

    Returns ``(summary, by_depth)`` as :meth:`FieldAccumulator.diffusion`.
    """
    if x_range is None:
        xs = tracks["xs"].to_numpy(float)
        x_range = (float(np.floor(xs.min() / (bins.dx * d)) * bins.dx * d), float(xs.max()))
    acc = FieldAccumulator(d, bins, x_range, dt, max_lag)
    acc.add(tracks)
    acc.add_residual(tracks)
    return acc.diffusion(delta, k, field_w, min_n=min_n)


def _species_codes(values, table: dict) -> np.ndarray:
    """Small integer code per species label (0 or 1), stable across calls through ``table``."""
    if values is None:
        return None
    if isinstance(getattr(values, "dtype", None), pd.CategoricalDtype):  # (per category, not per row)
        cat = pd.Categorical(values)
        names = [str(c) for c in cat.categories] + [""]  # (code -1: missing)
        lut = np.zeros(len(names), np.int64)
        for c in pd.unique(cat.codes):
            table.setdefault(names[c], min(len(table), 1))
            lut[c] = table[names[c]]
        return lut[cat.codes]
    out = np.zeros(len(values), np.int64)
    lab = pd.Series(values).fillna("").astype(str).to_numpy()
    for name in pd.unique(lab):
        if name not in table:
            table[name] = min(len(table), 1)
        out[lab == name] = table[name]
    return out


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

    Returns ``(i0, i1, reached, local_slopes)``: the window is ``t[i0:i1]``.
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


class FieldAccumulator:
    """Streaming sums for the binned fields and the non-affine MSD (memory flat in frames).

    Feed consecutive windows of tracks with :meth:`add`; every pair of detections of a
    track ``lag`` frames apart whose earlier frame lies in the window's own range is
    counted once.  Bins are fixed: ``x`` from ``x_range`` in steps of ``bins.dx d``,
    ``z`` from ``-bins.z_min d`` to ``d/2`` in steps of ``bins.dz d``.

    Sums kept: for lag 1, per (x, z) bin of the mid-point, ``n, Σu, Σu², Σw, Σw²``
    (eq. 3.1-3.2 fields; ``u = Δxs/Δt - x_drift``: xs is measured from the feed-zone edge,
    which slides along the surface at ``x_drift = v_r sin α`` as the surface rises
    vertically, while u is the material's velocity, zero in the bed); for the lags of
    :func:`lag_grid` up to ``max_lag`` frames, per species (column ``species`` when
    present) and (x, z) bin of the start point, ``n, ΣΔZ, ΣΔZ², Σζ, Σζ², ΣζΔZ`` with ζ the
    start position relative to the bin centre (§3d).  The non-affine MSD of a bin is the
    residual variance of ΔZ about its regression on ζ.  Also a histogram of the detections'
    ``zs`` per species near the surface (0.05 d bins, ``-3 d .. +1.5 d``, ``x`` in the first
    three quarters of the range) for locating z = 0 (:func:`surface_level`).
    """

    def __init__(self, d: float, bins: Bins, x_range, dt: float = 1.0, max_lag: int | None = None,
                 x_drift: float = 0.0):
        self.d, self.bins, self.dt = float(d), bins, float(dt)
        self.max_lag = int(MAX_LAG_FRAMES if max_lag is None else max(1, int(max_lag)))
        self.lags = lag_grid(self.max_lag)
        self.x_drift = float(x_drift) if x_drift is not None and math.isfinite(x_drift) else 0.0
        self.xe = bin_edges(float(x_range[0]), float(x_range[1]), bins.dx * d)
        self.ze = bin_edges(-bins.z_min * d, 0.5 * d, bins.dz * d)
        nx, nz = len(self.xe) - 1, len(self.ze) - 1
        self.f = np.zeros((5, nx, nz))                          # n, Su, Su2, Sw, Sw2
        self.m = np.zeros((self.lags.size, 6, 2, nx, nz))       # n, S, S2, Sz, Szz, SzS per lag, species
        self.fw = np.zeros((2, 2, nx, nz))                      # n, Sw of lag-1 pairs per species
        self.r = np.zeros((self.lags.size, 3, 2, nx, nz))       # n, Sr, Sr2 of the residual path (add_residual)
        self._wbar = None
        self.he = np.arange(-3.0, 1.5 + 1e-9, 0.05) * d         # detection-height histogram edges
        self.h = np.zeros((2, self.he.size - 1))
        self.x_hist = (float(x_range[0]), float(x_range[0]) + 0.75 * (float(x_range[1]) - float(x_range[0])))
        self._species = {}
        #: locate z = 0 on the tracked grains' top layer (surface_level); on for tracked
        #: videos (from_meta), off by default for in-memory tracks of point particles
        self.z0_from_grains = False
        self.n_disp = 0
        self.frames = [None, None]

    @classmethod
    def from_meta(cls, meta: dict, bins: Bins) -> "FieldAccumulator":
        """The accumulator of a ``heap-ptv track`` folder's ``kinematics.json`` metadata.

        Uses ``diameter, surface_L, fps, frame_step``, ``max_lag_s`` (seconds, the
        ``--max-lag`` option) and ``xs_drift`` (length per time unit, the feed-zone edge's
        slide along the surface).
        """
        step = int(meta.get("frame_step", 1) or 1)
        dt = step * (1.0 / meta["fps"] if meta.get("fps") else 1.0)
        ml = meta.get("max_lag_s")
        max_lag = None
        if ml is not None:
            if not meta.get("fps"):
                raise InputError("--max-lag is in seconds: give --fps (and --px-size) too")
            max_lag = max(2, int(round(float(ml) * float(meta["fps"]) / step)))
        acc = cls(meta["diameter"], bins, (0.0, meta["surface_L"]), dt, max_lag,
                  x_drift=float(meta.get("xs_drift") or 0.0))
        acc.z0_from_grains = True
        return acc

    def _bin(self, x, z):
        ix = np.searchsorted(self.xe, x, side="right") - 1
        iz = np.searchsorted(self.ze, z, side="right") - 1
        ok = (ix >= 0) & (ix < len(self.xe) - 1) & (iz >= 0) & (iz < len(self.ze) - 1)
        return ix, iz, ok

    def _sorted(self, tracks: pd.DataFrame):
        """Rows sorted particle-major, frame-minor: ``key, frame, xs, zs, species code, particle``
        (a particle's keys at most ``max_lag`` apart never reach the next particle's)."""
        p = tracks["particle"].to_numpy(np.int64)
        f = tracks["frame"].to_numpy(np.int64)
        f0 = int(f.min())
        span = int(f.max()) - f0 + self.max_lag + 1
        key = p * span + (f - f0)
        o = np.argsort(key, kind="stable")
        sp = _species_codes(tracks["species"] if "species" in tracks.columns else None,
                            self._species)
        sp = np.zeros(len(key), np.int64) if sp is None else sp[o]
        return (key[o], f[o], tracks["xs"].to_numpy(float)[o], tracks["zs"].to_numpy(float)[o], sp, p[o])

    def add(self, tracks: pd.DataFrame, first: int | None = None, stop: int | None = None) -> None:
        """Count the pairs whose earlier frame is in ``[first, stop)`` (default: all)."""
        if len(tracks) < 2:
            return
        key, fs, x, z, sp, _ = self._sorted(tracks)
        start = np.ones(len(key), bool)
        if first is not None:
            start &= fs >= first
        if stop is not None:
            start &= fs < stop
        if start.any():
            lo, hi = int(fs[start].min()), int(fs[start].max())
            self.frames = [lo if self.frames[0] is None else min(self.frames[0], lo),
                           hi if self.frames[1] is None else max(self.frames[1], hi)]
        # detection heights near the surface (each detection once: those of this window's range)
        hx = start & (x >= self.x_hist[0]) & (x <= self.x_hist[1])
        for c in (0, 1):
            self.h[c] += np.histogram(z[hx & (sp == c)], self.he)[0]
        xe, ze = np.asarray(self.xe, float), np.asarray(self.ze, float)
        f_add = np.zeros_like(self.f)
        m_add = np.zeros_like(self.m)
        fw_add = np.zeros_like(self.fw)
        self.n_disp += _pair_sums(key, np.ascontiguousarray(x, float), np.ascontiguousarray(z, float), sp,
                                  start, xe, ze, self.dt, self.x_drift, self.lags, f_add, m_add, fw_add)
        self.f += f_add
        self.m += m_add
        self.fw += fw_add

    def species_mean_w(self, min_n: int = 10) -> np.ndarray:
        """Mean normal velocity ``w_i(x, z)`` of each species' lag-1 pairs, ``(2, nx, nz)``
        (eq. 3.2 plus the species' segregation velocity, eq. 3.3); the mixture's where a
        species has fewer than ``min_n`` pairs in a bin, 0 where the bin is empty.  Fixed
        at the first call (after the :meth:`add` pass)."""
        if self._wbar is None:
            n, sw = self.f[0], self.f[3]
            mix = np.where(n > 0, sw / np.maximum(n, 1), 0.0)
            ns, sws = self.fw
            self._wbar = np.where(ns >= min_n, sws / np.maximum(ns, 1), mix[None])
        return self._wbar

    def _flowing_bins(self, crit: float = 0.1) -> np.ndarray:
        """``(nx, nz)``: bins whose mean ``u`` is at least ``crit`` times the largest of their
        column (the flowing layer, as delta is defined, §3b)."""
        n, su = self.f[0], self.f[1]
        u = np.where(n >= 5, su / np.maximum(n, 1), 0.0)
        top = u.max(axis=1, keepdims=True)
        return (u >= crit * top) & (top > 0)

    def add_residual(self, tracks: pd.DataFrame, first: int | None = None, stop: int | None = None) -> None:
        """Second pass for D: sums of the non-affine normal path, pairs starting in ``[first, stop)``.

        Every step between consecutive detections of a track has its species' mean
        normal velocity at the step's mid-point subtracted (:meth:`species_mean_w`,
        the bin clipped into the grid), ``r = ΔZ - w_i(x, z) Δt``; the non-affine
        displacement over a lag is the sum of ``r`` along the path (§3d: the mean
        motion -- the flow of eq. 3.2 and the segregation of eq. 3.3 -- removed where
        the grain *is*, not where it started, so that the mean flow's stretching and
        the species' drift towards their side of the layer do not enter the spread).
        Sums ``n, Σ, Σ²`` per lag, species and start bin.  Call after every :meth:`add`.
        """
        if len(tracks) < 2:
            return
        wbar = self.species_mean_w()
        key, fs, x, z, sp, ps = self._sorted(tracks)
        same = np.r_[ps[1:] == ps[:-1], False]
        gap = np.r_[np.diff(fs), 0]
        nx, nz = len(self.xe) - 1, len(self.ze) - 1
        ixm = np.clip(np.searchsorted(self.xe, x + 0.5 * np.r_[np.diff(x), 0.0], side="right") - 1, 0, nx - 1)
        izm = np.clip(np.searchsorted(self.ze, z + 0.5 * np.r_[np.diff(z), 0.0], side="right") - 1, 0, nz - 1)
        resid = np.where(same, np.r_[np.diff(z), 0.0] - wbar[sp, ixm, izm] * gap * self.dt, 0.0)
        cum = np.r_[0.0, np.cumsum(resid)[:-1]]     # path before each row (differences within a track)
        # a path ends where the grain leaves the flowing layer (a step whose bin is not
        # flowing: deposited grains stop, and the bottom would otherwise absorb the spread)
        brk = same & ~self._flowing_bins()[ixm, izm]
        nbrk = np.r_[0, np.cumsum(brk)[:-1]]
        start = np.ones(len(key), bool)
        if first is not None:
            start &= fs >= first
        if stop is not None:
            start &= fs < stop
        r_add = np.zeros_like(self.r)
        _residual_sums(key, x, z, sp, start, cum, nbrk, np.asarray(self.xe, float), np.asarray(self.ze, float),
                       self.lags, r_add)
        self.r += r_add

    def field(self) -> pd.DataFrame:
        """Binned ``u, w`` with standard errors and counts (the :func:`bin_fields` columns)."""
        n, su, su2, sw, sw2 = self.f
        ix, iz = np.nonzero(n > 0)
        nn = n[ix, iz]
        out = {"x": 0.5 * (self.xe[ix] + self.xe[ix + 1]), "z": 0.5 * (self.ze[iz] + self.ze[iz + 1])}
        for name, s1, s2 in (("u", su, su2), ("w", sw, sw2)):
            mean = s1[ix, iz] / nn
            with np.errstate(invalid="ignore", divide="ignore"):
                var = np.where(nn > 1, (s2[ix, iz] - nn * mean ** 2) / (nn - 1), np.nan)
            out[name] = mean
            out[f"{name}_err"] = np.sqrt(np.maximum(var, 0) / nn)
        out["n"] = nn.astype(int)
        out["ix"], out["iz"] = ix, iz
        df = pd.DataFrame(out)
        return df[["x", "z", "u", "u_err", "w", "w_err", "n", "ix", "iz"]].sort_values(["ix", "iz"]).reset_index(drop=True)

    def _residual(self):
        """Per (lag, species, x, z) group: residual sum of squares of ΔZ about its regression
        on the start position in the bin, its degrees of freedom and the mean ΔZ."""
        n, s1, s2, sz, szz, szs = (self.m[:, i] for i in range(6))
        with np.errstate(invalid="ignore", divide="ignore"):
            nn = np.maximum(n, 1)
            sxx = szz - sz * sz / nn
            sxy = szs - sz * s1 / nn
            syy = s2 - s1 * s1 / nn
            reg = np.where(sxx > 1e-12 * self.d ** 2, sxy * sxy / np.maximum(sxx, 1e-300), 0.0)
            ss = np.maximum(syy - reg, 0.0)
            mean = s1 / nn
            var = syy / np.maximum(n - 1, 1)
        dof = np.where(n >= 4, n - 2, 0)
        return np.where(n >= 4, ss, 0.0), dof, mean, var, np.where(n >= 4, sxx, 0.0), np.where(n >= 4, sxy, 0.0)

    def diffusion(self, delta: float, k: float, field: pd.DataFrame | None = None,
                  min_n: int = 30, min_pairs: int = 400, x_max: float = 0.75,
                  warn: bool = True, min_share: float = 0.25) -> tuple[dict, pd.DataFrame]:
        """D where ``<ΔZ²>(Δt)`` is diffusive (see :func:`diffusion`).

        The global D uses start bins in the interior of the layer (more than a diameter
        below the surface; at each lag the mean path plus and minus two rms staying below
        the top row, ``-d/2``, and a diameter above ``-δ``: the free surface reflects and
        the bed absorbs excursions) in the first
        ``x_max`` of the streamwise range (downstream the shear rate, and so the
        fluctuations' decorrelation, vanish at the wall).  Lags count when they hold at
        least ``min_pairs`` pairs.

        Returns ``(summary, by_depth)``.  ``summary``: ``D``, ``D_err``, ``noise_var``
        (the intercept), ``msd`` (``[Δt, <ΔZ²>, pairs]`` rows), ``D_window`` (``[Δt_0,
        Δt_1]``), ``D_window_strain`` (the same times the mean shear rate of the bins used),
        ``D_plateau`` (bool), ``D_warning`` (one line or None), ``D_local`` (the local
        ``d<ΔZ²>/dΔt / 2`` per lag).  ``by_depth``: ``z, gamma_dot, gd2, D, D_err, n,
        plateau`` (Figure 9, the same estimator per 1-d slab).
        """
        d = self.d
        zc = 0.5 * (self.ze[:-1] + self.ze[1:])
        xc = 0.5 * (self.xe[:-1] + self.xe[1:])
        ss, dof, mean, var, sxx, sxy = self._residual()
        # with the second pass (add_residual) the spread is that of the path about the
        # species' mean motion where the grain is: already non-affine, no stretching correction
        lagrangian = bool(self.r[:, 0].sum() > 0)
        if lagrangian:
            rn, r1, r2 = (self.r[:, i] for i in range(3))
            ok_r = rn >= 4
            ss = np.where(ok_r, np.maximum(r2 - r1 * r1 / np.maximum(rn, 1), 0.0), 0.0)
            dof = np.where(ok_r, rn - 1, 0)
            sxy = np.zeros_like(sxy)
        taus = self.dt * self.lags.astype(float)
        x_ok = xc <= self.xe[0] + x_max * (self.xe[-1] - self.xe[0])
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
        nf, su = self.f[0], self.f[1]
        u_bin = np.maximum(np.where(nf > 0, su / np.maximum(nf, 1), 0.0), 0.0)[None, None]
        kk = k if math.isfinite(k) else 2.3
        tt4 = taus[:, None, None, None]
        alive &= (xc[None, None, :, None] + u_bin * tt4 * (1.0 + kk / delta * 2.0 * rms)
                  < self.xe[-1] - 2 * d)
        gam_of_z = None
        if field is not None and len(field) and math.isfinite(k):
            prof = field.groupby("z").apply(lambda g: np.average(g["u"], weights=g["n"]),
                                            include_groups=False).sort_index()
            gam_of_z = (prof.index.to_numpy(float), k / delta * prof.to_numpy(float))

        def candidates(g0):
            """Longest-lag indices (+1) whose start-bin set (of the valid bins ``g0``) holds enough
            pairs, longest first, and the share of the one-frame pairs each set keeps."""
            cnt0 = np.where(g0, dof, 0).sum(axis=(1, 2, 3))
            need = max(min_pairs, min_n, 0.02 * cnt0[0])
            # the set valid at lag e keeps this share of the interior's one-frame pairs
            share = np.array([np.where(g0[e][None] & (dof[:1] > 0), dof[:1], 0).sum() for e in range(taus.size)])
            share = share / max(float(cnt0[0]), 1.0)
            return [e + 1 for e in range(taus.size - 1, -1, -1) if cnt0[e] >= need], share

        def curve(g0, last):
            # one set of start bins for every lag of the curve -- those still valid at its
            # longest lag -- so that the curve's composition does not change with the lag
            # (a D that varies in the layer would otherwise bend it)
            g = g0[last - 1][None] & (dof > 0)
            cnt_g = np.where(g, dof, 0)
            cnt = cnt_g.sum(axis=(1, 2, 3))
            tot = np.where(g, ss, 0.0).sum(axis=(1, 2, 3))
            # the mean flow stretches the layer normal to the surface (dw/dz > 0, eq. 3.2, and the
            # species' segregation drift varies with depth too): neighbours that start dz0 apart
            # end (1 + beta) dz0 apart, beta from the regression of dZ on the start height in the
            # bins.  A diffusive spread grows as 2 D H(t) (linearised flow
            # map), so the MSD is fitted against that "stretched time" H instead of 2 t.
            # (the segregation drift, strong where the species' concentration changes fastest,
            # converges each species towards its side of the layer: beta < 0 there).  beta per
            # species and depth row (pooled along x), H averaged with the rows' pair counts.
            bxy = np.where(g, sxy, 0.0).sum(axis=3)[:last]                  # (lag, species, z)
            bxx = np.where(g, sxx, 0.0).sum(axis=3)[:last]
            beta = np.where(bxx > 0, bxy / np.maximum(bxx, 1e-300), 0.0)
            tt = np.r_[0.0, taus[:last]]
            # noise injected at s is stretched by J(t, s) = J(t, 0)/J(s, 0) (a 1-D flow map), so
            # <dZ^2> = 2 D J(t)^2 int_0^t ds / J(s)^2 with J = 1 + beta
            J = np.maximum(1.0 + np.concatenate([np.zeros((1,) + beta.shape[1:]), beta]), 0.05)
            inv = J ** -2
            Hr = 2.0 * J[1:] ** 2 * np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(tt)[:, None, None], axis=0)
            wr = cnt_g.sum(axis=3)[:last].astype(float)
            H = (Hr * wr).sum(axis=(1, 2)) / np.maximum(wr.sum(axis=(1, 2)), 1e-300)
            return taus[:last], tot[:last] / cnt[:last], cnt[:last], H

        def fit(t, y, c):
            """``y = D t + c`` (t: the stretched time H, which is 2 Δt without stretching)."""
            if t.size < 2:
                return float("nan"), float("nan"), float("nan")
            e = y * np.sqrt(2.0 / np.maximum(c, 1)) + 1e-30
            A = np.c_[t, np.ones(t.size)] / e[:, None]
            coef, *_ = np.linalg.lstsq(A, y / e, rcond=None)
            cov = np.linalg.pinv(A.T @ A)
            # the lags share tracks: scale the formal error by the scatter of the residuals
            chi = float(np.sum(((A @ coef) - y / e) ** 2) / max(t.size - 2, 1))
            return float(coef[0]), float(math.sqrt(max(cov[0, 0], 0) * max(chi, 1.0))), float(coef[1])

        def estimate(zmask):
            # the curve's longest lag: the longest whose set of start bins still stands for the
            # layer (keeps min_share of its one-frame pairs: the sets valid at the longest lags
            # shrink to the slowest bins, against the bed and near the inlet, where the spread
            # is confined) and on which the MSD reached its diffusive plateau; failing that, the
            # longest representative one (reported as not reached)
            g0 = alive & x_ok[None, None, :, None] & zmask[None, None, None, :] & (dof > 0)
            lasts, share = candidates(g0)
            best = None
            # representative sets first, then (if none gives a curve) any
            order = [e for e in lasts if share[e - 1] >= min_share] + [e for e in lasts if share[e - 1] < min_share]
            for last in order:
                if best is not None and share[last - 1] < min_share:
                    break
                t, y, c, H = curve(g0, last)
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
            D, D_err, c0 = fit(best["H"][best["i0"]:best["i1"]], best["y"][best["i0"]:best["i1"]],
                               best["cnt"][best["i0"]:best["i1"]])
            return dict(best, D=D, D_err=D_err, c=c0)

        inner = (zc > -delta + d) & (zc < -d)
        est = estimate(inner if inner.any() else (zc > -delta) & (zc < 0))
        t, y = est["t"], est["y"]
        gmean = float("nan")
        if gam_of_z is not None:
            sel = inner if inner.any() else (zc > -delta) & (zc < 0)
            gmean = float(np.mean(np.interp(zc[sel], *gam_of_z)))
        window = ([float(t[est["i0"]]), float(t[est["i1"] - 1])] if t.size and est["i1"] > est["i0"]
                  else [float("nan"), float("nan")])
        # per depth (1 d slabs of the layer) against the local shear rate (Figure 9)
        depth_edges = bin_edges(-delta, 0.0, max(self.bins.dz, 1.0) * d)
        rows = []
        for b in range(len(depth_edges) - 1):
            zm = (zc >= depth_edges[b]) & (zc < depth_edges[b + 1])
            e_b = estimate(zm)
            if not math.isfinite(e_b["D"]):
                continue
            zmid = 0.5 * (depth_edges[b] + depth_edges[b + 1])
            gamma = float("nan")
            if gam_of_z is not None and gam_of_z[0].size >= 2:
                # gamma_dot = du/dz = (k/delta) u for the exponential profile (eq. 3.1)
                gamma = float(np.interp(zmid, *gam_of_z))
            rows.append({"z": zmid, "gamma_dot": gamma, "gd2": gamma * d * d, "D": e_b["D"], "D_err": e_b["D_err"],
                         "n": int(e_b["cnt"][0]) if e_b["cnt"].size else 0, "plateau": e_b["reached"]})
        by_depth = pd.DataFrame(rows, columns=["z", "gamma_dot", "gd2", "D", "D_err", "n", "plateau"])
        # the layer's D: the average over its depth (§3d: "the spatial average of the diffusion
        # coefficient over the entire flowing layer"), each interior 1 d slab weighted by its
        # depth, not by how many grains were tracked there (detection and track length vary
        # with depth; D grows with the shear rate, Figure 9).  Slabs whose MSD levelled off count;
        # the plateau is reached when they are at least half the interior slabs.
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
        msg = None
        if not reached:
            tl = window[1]
            msg = (f"D not measured where the motion is diffusive: <dZ^2>/(2 dt) still rising at the longest "
                   f"lag with enough pairs in {n_slab - len(good)} of {n_slab} depth slabs ({tl:.3g} time units"
                   f"{'' if not math.isfinite(gmean) else f', strain {gmean * tl:.2g}'}); the reported D is a lower "
                   "bound while the MSD is still ballistic -- use a longer video (or a longer maximum lag)")
            if warn:
                warnings.warn(msg, DiffusionWarning, stacklevel=3)
        summary = {"D": D_layer, "D_err": D_layer_err, "noise_var": est["c"],
                   "D_pooled": est["D"], "D_slabs": [int(len(good)), n_slab],
                   "msd": [[float(a), float(b), int(c)] for a, b, c in zip(t, y, est["cnt"])],
                   "D_local": [float(v) for v in est["slopes"]],
                   "msd_stretched_time": [float(v) for v in est["H"]],
                   "D_window": window,
                   "D_window_strain": [gmean * w for w in window] if math.isfinite(gmean) else None,
                   "D_plateau": reached, "D_warning": msg,
                   "D_method": (how + "; path residual about the species' mean w(x, z) where the grain is"
                                if lagrangian else how + "; start-bin regression with the stretched time (one pass)")}
        return summary, by_depth


def surface_level(acc: "FieldAccumulator") -> dict:
    """Where z = 0 is, from the tracked grains themselves (issue 11, item 5).

    The paper's z = 0 is the free surface, the top of the top layer of grains.  The
    centres of the top layer sit half a diameter below it; the detected ones are moved by
    the species' centroid offset under oblique light (a steel highlight pulls the
    intensity centroid towards the light, matte beads shift less).  Per species, the
    histogram of detected heights ``zs`` (first three quarters of the streamwise range,
    0.05 d bins, lightly smoothed by [1, 2, 1]): its main body (walked up from the maximum
    while above a tenth of it), the top layer's peak (the largest value within 1.5 d below
    the body's top) and the height where the density falls to half that peak above it --
    the top-layer centres (location noise sigma puts it ~1.2 sigma high).  The species'
    offset is ``edge + d/2`` (zero when its detected top layer sits where it should).  Both species' top layers lie at the same height, so this calibrates each
    species' centroid offset normal to the surface on the flowing layer itself.

    Returns ``{"offset": count-weighted mean offset, "by_species": {code: offset},
    "counts": {code: n}}`` in the length unit of the tracks (offsets NaN without data).
    """
    d = acc.d
    zc = 0.5 * (acc.he[:-1] + acc.he[1:])
    step = zc[1] - zc[0]
    out, cnt = {}, {}
    for c in (0, 1):
        h = acc.h[c]
        n = float(h.sum())
        if n < 200:
            continue
        hs = np.convolve(h, [0.25, 0.5, 0.25], mode="same")
        m = int(np.argmax(hs))
        # the main body of the distribution, walked up from its maximum until it falls below
        # a tenth (spurious features above the surface, e.g. dark gaps between the top
        # beads, are separated from it by such a gap)
        e = m
        while e + 1 < hs.size and hs[e + 1] >= 0.1 * hs[m]:
            e += 1
        # the top layer: the largest value within 1.5 d below that top; its upper half-height
        lo = max(0, e - int(round(1.5 * d / step)))
        i = lo + int(np.argmax(hs[lo:e + 1]))
        half = 0.5 * hs[i]
        j = i
        while j + 1 < hs.size and hs[j + 1] >= half:
            j += 1
        if j + 1 >= hs.size:
            continue
        edge = zc[j] + (hs[j] - half) / max(hs[j] - hs[j + 1], 1e-30) * step
        out[c] = float(edge + 0.5 * d)
        cnt[c] = n
    names = {v: k for k, v in acc._species.items()}
    if not out:
        return {"offset": float("nan"), "by_species": {}, "counts": {}}
    tot = sum(cnt.values())
    mean = sum(out[c] * cnt[c] for c in out) / tot
    return {"offset": float(mean), "by_species": {str(names.get(c, c)): v for c, v in out.items()},
            "counts": {str(names.get(c, c)): int(v) for c, v in cnt.items()}}


@dataclass(frozen=True)
class Kinematics:
    """Everything :func:`compute_kinematics` measures (lengths/times in ``units``)."""

    summary: dict
    field: pd.DataFrame
    profiles: pd.DataFrame
    collapse: pd.DataFrame
    diffusion: pd.DataFrame
    flow: pd.DataFrame


def kinematics_from(acc: FieldAccumulator, bins: Bins | None = None) -> Kinematics:
    """All of §3 from filled accumulators."""
    d = acc.d
    bins = bins or acc.bins
    if acc.n_disp == 0:
        raise InputError("no linked displacements in the flowing layer (nothing was tracked?)")
    field = acc.field()
    # z = 0 on the top of the top layer of grains, located from the grains tracked: the
    # bins' heights are moved by the detected top layer's offset (species centroid offsets)
    level = surface_level(acc) if acc.z0_from_grains else {"offset": float("nan"), "by_species": {}, "counts": {}}
    z0 = level["offset"] if math.isfinite(level["offset"]) else 0.0
    if z0:
        field = field.assign(z=field["z"] - z0)
    profiles = surface_profiles(field, d)
    if len(profiles) == 0:
        ok = field["n"] >= 10 if "n" in field.columns else slice(None)
        if len(field) and np.nanmedian(field.loc[ok, "u"]) < 0:
            raise InputError("no flowing layer found: the tracked grains move towards x = 0, against the "
                             "surface line; give the surface upstream (feed-zone) point first")
        raise InputError("no flowing layer found in the tracks (no column with a velocity profile)")
    fit = fit_surface_velocity(profiles)
    delta = float(np.nanmean(profiles["delta"])) if profiles["delta"].notna().any() else float("nan")
    k, collapse = fit_k(field, profiles, delta)
    flow = flow_rate(field, d, bins, delta=delta)
    qfit = float("nan")
    if len(flow) >= 2:
        (b, a) = np.polyfit(flow["x"], flow["q"], 1)
        qfit = float(a)  # q at x = 0 (the inlet): q(x) = q (1 - x/L) under uniform deposition
    dsum, ddepth = acc.diffusion(delta if math.isfinite(delta) else 8 * d, k, field)
    geometry_warning = None
    if (math.isfinite(qfit) and qfit <= 0) or (math.isfinite(fit["us_inlet"]) and fit["us_inlet"] <= 0):
        # eq. 3.1: u > 0 down the slope from the feed-zone edge; q <= 0 means the surface line
        # is reversed or not on the free surface, and every number below is in the wrong frame
        geometry_warning = (f"the measured flow runs against the surface line (q = {qfit:.3g}, u_s(0) = "
                            f"{fit['us_inlet']:.3g}): check that the surface is given upstream (feed-zone) "
                            "point first and lies on the free surface")
        warnings.warn(geometry_warning, GeometryWarning, stacklevel=2)
    summary = {"delta": delta, "delta_x_std": float(np.nanstd(profiles["delta"])), "k": k,
               "us_inlet": fit["us_inlet"], "us_slope": fit["us_slope"], "L": fit["L"], "q": qfit,
               "q_from_us": (fit["us_inlet"] * delta * (1 - math.exp(-k)) / k
                             if math.isfinite(k) and k > 0 else float("nan")),
               # continuity (eq. 3.2): w(-delta) = -q/L = -v_r', a check on the measured rise
               "rise_velocity_from_q": (qfit / fit["L"] if math.isfinite(fit["L"]) and fit["L"] > 0
                                        else float("nan")),
               "D": dsum["D"], "D_err": dsum["D_err"], "D_noise_var": dsum["noise_var"], "msd": dsum["msd"],
               "D_local": dsum["D_local"], "D_window": dsum["D_window"], "D_window_strain": dsum["D_window_strain"],
               "D_plateau": dsum["D_plateau"], "D_warning": dsum["D_warning"], "D_max_lag": acc.max_lag * acc.dt,
               "D_method": dsum["D_method"], "D_pooled": dsum["D_pooled"], "D_slabs": dsum["D_slabs"],
               "n_displacements": int(acc.n_disp), "geometry_warning": geometry_warning,
               "z0_offset": z0, "z0_offset_species": level["by_species"],
               "z0_method": ("top layer of the tracked grains (centre peak + d/2), per species"
                             if acc.z0_from_grains else "the given or detected surface line")}
    return Kinematics(summary, field, profiles, collapse, ddepth, flow)


def compute_kinematics(tracks: pd.DataFrame, d: float, dt: float = 1.0, bins: Bins = Bins(),
                       L_surface: float | None = None, max_lag: int | None = None,
                       x_drift: float = 0.0, z0_from_grains: bool = False) -> Kinematics:
    """All of §3 from an in-memory tracks table in the rising surface frame.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, particle, xs, zs`` (+ ``species``).
    d : float
        Particle diameter, length unit of the tracks.
    dt : float
        Time of one frame.
    bins : Bins
    L_surface : float, optional
        Length of the analysed surface; bins cover ``0 <= x <= L_surface`` (default:
        the streamwise extent of the tracks).
    max_lag : int, optional
        Longest lag of the MSD, frames (default :data:`MAX_LAG_FRAMES`).
    x_drift : float
        Slide of the feed-zone edge along the surface per time unit (``v_r sin α``),
        subtracted from ``Δxs/Δt`` (see :class:`FieldAccumulator`).
    z0_from_grains : bool
        Locate z = 0 on the top layer of the tracked grains (:func:`surface_level`; what
        ``heap-ptv track`` does); off for point particles without a packed top layer.
    """
    if len(tracks) == 0:
        raise InputError("no tracks: nothing was linked")
    if L_surface is not None and math.isfinite(L_surface):
        x_range = (0.0, float(L_surface))
    else:
        xs = tracks["xs"].to_numpy(float)
        x_range = (float(np.floor(xs.min() / (bins.dx * d)) * bins.dx * d), float(xs.max()))
    acc = FieldAccumulator(d, bins, x_range, dt, max_lag, x_drift=x_drift)
    acc.z0_from_grains = bool(z0_from_grains)
    acc.add(tracks)
    acc.add_residual(tracks)
    return kinematics_from(acc, bins)


@njit(cache=True, nogil=True)
def _bin_of(edges, v):
    """``searchsorted(edges, v, side="right") - 1`` (-1 or len(edges) - 1 when outside)."""
    return np.searchsorted(edges, v, side="right") - 1


@njit(cache=True, nogil=True)
def _seek(key, j, target):
    """The first row from ``j`` on whose key is not below ``target`` (``key`` sorted)."""
    n = key.shape[0]
    while j < n and key[j] < target:
        j += 1
    return j


@njit(cache=True, nogil=True)
def _pair_sums(key, x, z, sp, start, xe, ze, dt, x_drift, lags, f, m, fw):
    """Sums of :meth:`FieldAccumulator.add` over the pairs of one window (compiled).

    ``key`` is sorted, particle-major and frame-minor, with a particle's keys at most
    ``lags[-1]`` apart never reaching the next particle's.  For every row ``i`` with
    ``start[i]`` and every lag, the row ``j`` with ``key[j] == key[i] + lag`` (if the track
    has it) lies within the next ``lag`` rows.  Lag 1 adds ``n, Su, Su2, Sw, Sw2`` to ``f``
    at the bin of the pair's midpoint (``u = dx/dt - x_drift``); every lag adds ``n, SdZ,
    SdZ2, Sζ, Sζ², SζdZ`` to ``m[lag index, :, species]`` at the bin of the start point (ζ:
    start height above the bin centre).  Returns the number of lag-1 pairs binned.
    """
    n = key.shape[0]
    nx, nz = xe.shape[0] - 1, ze.shape[0] - 1
    nl = lags.shape[0]
    n_disp = 0
    for i in range(n):
        if not start[i]:
            continue
        ix0 = _bin_of(xe, x[i])
        iz0 = _bin_of(ze, z[i])
        inside0 = ix0 >= 0 and ix0 < nx and iz0 >= 0 and iz0 < nz
        zeta = 0.0
        if inside0:
            zeta = z[i] - 0.5 * (ze[iz0] + ze[iz0 + 1])
        s = sp[i]
        j = i + 1
        for li in range(nl):
            lag = lags[li]
            target = key[i] + lag
            j = _seek(key, j, target)
            if j >= n:
                break
            if key[j] != target:
                continue
            dx = x[j] - x[i]
            dzv = z[j] - z[i]
            if lag == 1:
                ix = _bin_of(xe, 0.5 * (x[i] + x[j]))
                iz = _bin_of(ze, 0.5 * (z[i] + z[j]))
                if ix >= 0 and ix < nx and iz >= 0 and iz < nz:
                    u = dx / dt - x_drift
                    w = dzv / dt
                    f[0, ix, iz] += 1.0
                    f[1, ix, iz] += u
                    f[2, ix, iz] += u * u
                    f[3, ix, iz] += w
                    f[4, ix, iz] += w * w
                    fw[0, s, ix, iz] += 1.0
                    fw[1, s, ix, iz] += w
                    n_disp += 1
            if inside0:
                m[li, 0, s, ix0, iz0] += 1.0
                m[li, 1, s, ix0, iz0] += dzv
                m[li, 2, s, ix0, iz0] += dzv * dzv
                m[li, 3, s, ix0, iz0] += zeta
                m[li, 4, s, ix0, iz0] += zeta * zeta
                m[li, 5, s, ix0, iz0] += zeta * dzv
    return n_disp


@njit(cache=True, nogil=True)
def _residual_sums(key, x, z, sp, start, cum, nbrk, xe, ze, lags, r):
    """Sums of :meth:`FieldAccumulator.add_residual` (compiled; ``key`` sorted as in
    :func:`_pair_sums`): for every start row and lag, the path ``cum[j] - cum[i]`` added to
    ``r[lag index, :, species, start bin]`` as ``n, Σ, Σ²`` unless the path left the
    flowing layer in between (``nbrk`` changed)."""
    n = key.shape[0]
    nx, nz = xe.shape[0] - 1, ze.shape[0] - 1
    nl = lags.shape[0]
    for i in range(n):
        if not start[i]:
            continue
        ix0 = _bin_of(xe, x[i])
        iz0 = _bin_of(ze, z[i])
        if not (ix0 >= 0 and ix0 < nx and iz0 >= 0 and iz0 < nz):
            continue
        s = sp[i]
        j = i + 1
        for li in range(nl):
            target = key[i] + lags[li]
            j = _seek(key, j, target)
            if j >= n:
                break
            if key[j] != target:
                continue
            if nbrk[j] != nbrk[i]:
                break
            v = cum[j] - cum[i]
            r[li, 0, s, ix0, iz0] += 1.0
            r[li, 1, s, ix0, iz0] += v
            r[li, 2, s, ix0, iz0] += v * v
