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
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numba import njit

from heapseg.errors import InputError, check_positive

__all__ = ["Bins", "displacements", "bin_edges", "bin_fields", "surface_profiles",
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


def diffusion(tracks: pd.DataFrame, field_w: pd.DataFrame | None, d: float, delta: float, k: float,
              dt: float = 1.0, bins: Bins = Bins(), max_lag: int = 8, min_n: int = 30,
              x_range=None) -> tuple[dict, pd.DataFrame]:
    """Normal diffusivity from the non-affine mean-square displacement (§3d).

    For lags ``τ = 1 .. max_lag`` frames, the normal displacements ``ΔZ`` of particles
    have the local mean binned motion -- the mean ``ΔZ`` of their own (x, z) start bin
    at that lag -- subtracted; ``<ΔZ²>(τ)`` over the interior of the layer (one
    diameter from the free surface and from the bed, where the reflecting top and the
    absorbing bed shorten excursions) is fitted by ``2 D τ dt + c`` (the intercept
    absorbs the location noise, ``c ≈ 2σ²``).  The same fit per 1-d slab of the layer
    gives D against the local ``γ̇ d²``, ``γ̇ = ∂u/∂z = (k/δ) u`` with the x-averaged
    binned u at that depth (Figure 9).

    Returns ``(summary, by_depth)``: summary has ``D``, ``D_err``, ``noise_var``
    (the intercept), ``msd`` (list of ``[τ dt, <ΔZ²>]``); ``by_depth`` has
    ``z, gamma_dot, gd2, D, D_err, n``.
    """
    if x_range is None:
        xs = tracks["xs"].to_numpy(float)
        x_range = (float(np.floor(xs.min() / (bins.dx * d)) * bins.dx * d), float(xs.max()))
    acc = FieldAccumulator(d, bins, x_range, dt, max_lag)
    acc.add(tracks)
    return acc.diffusion(delta, k, field_w, min_n=min_n)


class FieldAccumulator:
    """Streaming sums for the binned fields and the non-affine MSD (memory flat in frames).

    Feed consecutive windows of tracks with :meth:`add`; every pair of detections of a
    track ``lag`` frames apart whose earlier frame lies in the window's own range is
    counted once.  Bins are fixed: ``x`` from ``x_range`` in steps of ``bins.dx d``,
    ``z`` from ``-bins.z_min d`` to ``d/2`` in steps of ``bins.dz d``.

    Sums kept: for lag 1, per (x, z) bin of the mid-point, ``n, Σu, Σu², Σw, Σw²``
    (eq. 3.1-3.2 fields); for lags ``1 .. max_lag``, per (x, z) bin of the start point,
    ``n, ΣΔZ, ΣΔZ²`` (§3d).  The non-affine MSD of a bin is its variance of ΔZ about the
    bin's own mean -- the local mean binned motion subtracted.
    """

    def __init__(self, d: float, bins: Bins, x_range, dt: float = 1.0, max_lag: int = 8):
        self.d, self.bins, self.dt, self.max_lag = float(d), bins, float(dt), int(max_lag)
        self.xe = bin_edges(float(x_range[0]), float(x_range[1]), bins.dx * d)
        self.ze = bin_edges(-bins.z_min * d, 0.5 * d, bins.dz * d)
        nx, nz = len(self.xe) - 1, len(self.ze) - 1
        self.f = np.zeros((5, nx, nz))                  # n, Su, Su2, Sw, Sw2
        self.m = np.zeros((self.max_lag, 3, nx, nz))    # n, S, S2 per lag
        self.n_disp = 0

    def _bin(self, x, z):
        ix = np.searchsorted(self.xe, x, side="right") - 1
        iz = np.searchsorted(self.ze, z, side="right") - 1
        ok = (ix >= 0) & (ix < len(self.xe) - 1) & (iz >= 0) & (iz < len(self.ze) - 1)
        return ix, iz, ok

    def add(self, tracks: pd.DataFrame, first: int | None = None, stop: int | None = None) -> None:
        """Count the pairs whose earlier frame is in ``[first, stop)`` (default: all)."""
        if len(tracks) < 2:
            return
        p = tracks["particle"].to_numpy(np.int64)
        f = tracks["frame"].to_numpy(np.int64)
        f0 = int(f.min())
        span = int(f.max()) - f0 + self.max_lag + 1
        key = p * span + (f - f0)
        o = np.argsort(key, kind="stable")
        key = key[o]
        fs = f[o]
        x = tracks["xs"].to_numpy(float)[o]
        z = tracks["zs"].to_numpy(float)[o]
        start = np.ones(len(key), bool)
        if first is not None:
            start &= fs >= first
        if stop is not None:
            start &= fs < stop
        xe, ze = np.asarray(self.xe, float), np.asarray(self.ze, float)
        f_add = np.zeros_like(self.f)
        m_add = np.zeros_like(self.m)
        self.n_disp += _pair_sums(key, np.ascontiguousarray(x, float), np.ascontiguousarray(z, float),
                                  start, xe, ze, self.dt, self.max_lag, f_add, m_add)
        self.f += f_add
        self.m += m_add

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

    def diffusion(self, delta: float, k: float, field: pd.DataFrame | None = None,
                  min_n: int = 30) -> tuple[dict, pd.DataFrame]:
        """D from ``<ΔZ²>(τ) = 2 D τ dt + c`` (see :func:`diffusion`)."""
        d = self.d
        zc = 0.5 * (self.ze[:-1] + self.ze[1:])
        n, s1, s2 = self.m[:, 0], self.m[:, 1], self.m[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            # per-bin sum of squared deviations about the bin mean, unbiased (n/(n-1))
            ssd = np.where(n >= 3, (s2 - s1 * s1 / np.maximum(n, 1)) * n / np.maximum(n - 1, 1), 0.0)
        good = n >= 3
        layer = (zc > -delta) & (zc < 0)
        inner = (zc > -delta + d) & (zc < -d)
        taus = self.dt * np.arange(1, self.max_lag + 1)

        def msd_of(zmask):
            pts = []
            for li in range(self.max_lag):
                g = good[li] & zmask[None, :]
                cnt = float(n[li][g].sum())
                if cnt < min_n:
                    continue
                msd = float(ssd[li][g].sum() / cnt)
                pts.append((taus[li], msd, msd * math.sqrt(2.0 / cnt), int(cnt)))
            return pts

        def fit(pts):
            if len(pts) < 2:
                return float("nan"), float("nan"), float("nan")
            t = np.array([p[0] for p in pts])
            y = np.array([p[1] for p in pts])
            e = np.array([max(p[2], 1e-30) for p in pts])
            A = np.c_[2 * t, np.ones(t.size)] / e[:, None]
            coef, *_ = np.linalg.lstsq(A, y / e, rcond=None)
            cov = np.linalg.pinv(A.T @ A)
            return float(coef[0]), float(math.sqrt(max(cov[0, 0], 0))), float(coef[1])

        pts = msd_of(inner if (good[0] & inner[None, :]).any() else layer)
        D, D_err, c = fit(pts)
        # per depth (1 d slabs of the layer) against the local shear rate
        u_of_z = None
        if field is not None and len(field):
            prof = field.groupby("z").apply(lambda g: np.average(g["u"], weights=g["n"]),
                                            include_groups=False).sort_index()
            u_of_z = (prof.index.to_numpy(float), prof.to_numpy(float))
        depth_edges = bin_edges(-delta, 0.0, max(self.bins.dz, 1.0) * d)
        rows = []
        for b in range(len(depth_edges) - 1):
            zm = (zc >= depth_edges[b]) & (zc < depth_edges[b + 1])
            p_b = msd_of(zm)
            if len(p_b) < 2:
                continue
            Db, Db_err, _ = fit(p_b)
            zmid = 0.5 * (depth_edges[b] + depth_edges[b + 1])
            gamma = float("nan")
            if u_of_z is not None and u_of_z[0].size >= 2 and math.isfinite(k):
                # gamma_dot = du/dz = (k/delta) u for the exponential profile (eq. 3.1)
                gamma = float(k / delta * np.interp(zmid, *u_of_z))
            rows.append({"z": zmid, "gamma_dot": gamma, "gd2": gamma * d * d, "D": Db, "D_err": Db_err,
                         "n": int(sum(p[3] for p in p_b))})
        summary = {"D": D, "D_err": D_err, "noise_var": c, "msd": [[p[0], p[1]] for p in pts]}
        return summary, pd.DataFrame(rows, columns=["z", "gamma_dot", "gd2", "D", "D_err", "n"])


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
    profiles = surface_profiles(field, d)
    if len(profiles) == 0:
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
    summary = {"delta": delta, "delta_x_std": float(np.nanstd(profiles["delta"])), "k": k,
               "us_inlet": fit["us_inlet"], "us_slope": fit["us_slope"], "L": fit["L"], "q": qfit,
               "q_from_us": (fit["us_inlet"] * delta * (1 - math.exp(-k)) / k
                             if math.isfinite(k) and k > 0 else float("nan")),
               # continuity (eq. 3.2): w(-delta) = -q/L = -v_r', a check on the measured rise
               "rise_velocity_from_q": (qfit / fit["L"] if math.isfinite(fit["L"]) and fit["L"] > 0
                                        else float("nan")),
               "D": dsum["D"], "D_err": dsum["D_err"], "D_noise_var": dsum["noise_var"], "msd": dsum["msd"],
               "n_displacements": int(acc.n_disp)}
    return Kinematics(summary, field, profiles, collapse, ddepth, flow)


def compute_kinematics(tracks: pd.DataFrame, d: float, dt: float = 1.0, bins: Bins = Bins(),
                       L_surface: float | None = None, max_lag: int = 8) -> Kinematics:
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
    """
    if len(tracks) == 0:
        raise InputError("no tracks: nothing was linked")
    if L_surface is not None and math.isfinite(L_surface):
        x_range = (0.0, float(L_surface))
    else:
        xs = tracks["xs"].to_numpy(float)
        x_range = (float(np.floor(xs.min() / (bins.dx * d)) * bins.dx * d), float(xs.max()))
    acc = FieldAccumulator(d, bins, x_range, dt, max_lag)
    acc.add(tracks)
    return kinematics_from(acc, bins)


@njit(cache=True, nogil=True)
def _bin_of(edges, v):
    """``searchsorted(edges, v, side="right") - 1`` (-1 or len(edges) - 1 when outside)."""
    return np.searchsorted(edges, v, side="right") - 1


@njit(cache=True, nogil=True)
def _pair_sums(key, x, z, start, xe, ze, dt, max_lag, f, m):
    """Sums of :meth:`FieldAccumulator.add` over the pairs of one window (compiled).

    ``key`` is sorted, particle-major and frame-minor, with a particle's keys at most
    ``max_lag`` apart never reaching the next particle's.  For every row ``i`` with
    ``start[i]`` and every lag, the row ``j`` with ``key[j] == key[i] + lag`` (if the track
    has it) lies within the next ``lag`` rows.  Lag 1 adds ``n, Su, Su2, Sw, Sw2`` to ``f``
    at the bin of the pair's midpoint; every lag adds ``n, SdZ, SdZ2`` to ``m[lag - 1]`` at
    the bin of the start point.  Returns the number of lag-1 pairs binned.
    """
    n = key.shape[0]
    nx, nz = xe.shape[0] - 1, ze.shape[0] - 1
    n_disp = 0
    for i in range(n):
        if not start[i]:
            continue
        ix0 = _bin_of(xe, x[i])
        iz0 = _bin_of(ze, z[i])
        inside0 = ix0 >= 0 and ix0 < nx and iz0 >= 0 and iz0 < nz
        j = i + 1
        for lag in range(1, max_lag + 1):
            target = key[i] + lag
            while j < n and key[j] < target:
                j += 1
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
                    u = dx / dt
                    w = dzv / dt
                    f[0, ix, iz] += 1.0
                    f[1, ix, iz] += u
                    f[2, ix, iz] += u * u
                    f[3, ix, iz] += w
                    f[4, ix, iz] += w * w
                    n_disp += 1
            if inside0:
                m[lag - 1, 0, ix0, iz0] += 1.0
                m[lag - 1, 1, ix0, iz0] += dzv
                m[lag - 1, 2, ix0, iz0] += dzv * dzv
    return n_disp
