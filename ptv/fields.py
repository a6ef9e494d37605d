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

from heapseg.errors import InputError, check_positive

__all__ = ["Bins", "displacements", "bin_edges", "bin_fields", "surface_profiles",
           "fit_surface_velocity", "fit_k", "flow_rate", "diffusion", "w_model", "u_model",
           "compute_kinematics", "Kinematics"]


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


def flow_rate(field: pd.DataFrame, d: float, bins: Bins = Bins(), min_n: int = 5) -> pd.DataFrame:
    """``q(x) = ∫ u dz`` over each column of bins (u = 0 where a bin is empty).

    Returns DataFrame ``x, q``.
    """
    dz = bins.dz * d
    f = field[field["n"] >= min_n]
    q = f.assign(uq=f["u"] * dz).groupby("x")["uq"].sum()
    return pd.DataFrame({"x": q.index.to_numpy(float), "q": q.to_numpy(float)})


def diffusion(tracks: pd.DataFrame, field_w: pd.DataFrame | None, d: float, delta: float, k: float,
              dt: float = 1.0, bins: Bins = Bins(), max_lag: int = 8, min_n: int = 30,
              x_range=None) -> tuple[dict, pd.DataFrame]:
    """Normal diffusivity from the non-affine mean-square displacement (§3d).

    For lags ``τ = 1 .. max_lag`` frames, the normal displacements ``ΔZ`` of
    particles starting in the flowing layer (``-δ̄ < z < 0``) have the local
    mean binned motion -- the mean ``ΔZ`` of their own (x, z) bin at that lag --
    subtracted; ``<ΔZ²>(τ)`` is then fitted by ``2 D τ dt + c`` (the intercept
    absorbs the location noise, ``c ≈ 2σ²``).  The same fit per depth bin gives
    D against the local ``γ̇ d²``, ``γ̇ = ∂u/∂z = (k/δ) u`` with the x-averaged binned u
    at that depth (Figure 9).

    Returns ``(summary, by_depth)``: summary has ``D``, ``D_err``, ``noise_var``
    (the intercept), ``msd`` (list of ``[τ dt, <ΔZ²>]``); ``by_depth`` has
    ``z, gamma_dot, gd2, D, D_err, n``.
    """
    lags = list(range(1, max_lag + 1))
    msd_all = []
    per_depth: dict[int, list] = {}
    ze = bin_edges(-bins.z_min * d, 0.5 * d, bins.dz * d)
    depth_edges = bin_edges(-delta, 0.0, max(bins.dz, 1.0) * d)
    for lag in lags:
        disp = displacements(tracks, lag=lag, dt=dt, extra=())
        if len(disp) == 0:
            continue
        # start position of the pair
        z0 = disp["z"].to_numpy() - 0.5 * disp["dz"].to_numpy()
        x0 = disp["x"].to_numpy() - 0.5 * disp["dx"].to_numpy()
        inl = (z0 > -delta) & (z0 < 0)
        if x_range is not None:
            inl &= (x0 >= x_range[0]) & (x0 <= x_range[1])
        dz = disp["dz"].to_numpy()[inl]
        x0, z0 = x0[inl], z0[inl]
        if dz.size < min_n:
            continue
        # local mean motion: mean dz in (x, z) bins of the start point at this lag
        xe = bin_edges(np.floor(x0.min() / (bins.dx * d)) * bins.dx * d, x0.max(), bins.dx * d)
        ix = np.clip(np.searchsorted(xe, x0, side="right") - 1, 0, len(xe) - 2)
        iz = np.clip(np.searchsorted(ze, z0, side="right") - 1, 0, len(ze) - 2)
        key = ix * (len(ze) + 1) + iz
        uk, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        mean = np.bincount(inv, weights=dz) / cnt
        good = cnt[inv] >= 3
        nonaff = (dz - mean[inv])[good]
        # unbiased: a bin mean from n samples removes a fraction 1/n of the variance
        corr = (cnt[inv] / np.maximum(cnt[inv] - 1, 1))[good]
        sq = nonaff ** 2 * corr
        # the overall D: interior of the layer (one diameter from the free surface and the bed,
        # where the reflecting top and the absorbing bed shorten the excursions)
        zg = z0[good]
        inner = (zg > -delta + d) & (zg < -d)
        si = sq[inner] if inner.sum() >= min_n else sq
        msd_all.append((lag * dt, float(np.mean(si)), float(np.std(si) / math.sqrt(si.size)), si.size))
        idp = np.searchsorted(depth_edges, z0[good], side="right") - 1
        for b in np.unique(idp):
            if 0 <= b < len(depth_edges) - 1:
                s = sq[idp == b]
                per_depth.setdefault(int(b), []).append((lag * dt, float(np.mean(s)),
                                                         float(np.std(s) / math.sqrt(max(s.size, 1))), s.size))

    def fit(pts):
        pts = [p for p in pts if p[3] >= min_n]
        if len(pts) < 2:
            return float("nan"), float("nan"), float("nan")
        t = np.array([p[0] for p in pts])
        y = np.array([p[1] for p in pts])
        e = np.array([max(p[2], 1e-30) for p in pts])
        A = np.c_[2 * t, np.ones(t.size)] / e[:, None]
        coef, res, rank, sv = np.linalg.lstsq(A, y / e, rcond=None)
        cov = np.linalg.pinv(A.T @ A)
        return float(coef[0]), float(math.sqrt(max(cov[0, 0], 0))), float(coef[1])

    D, D_err, c = fit(msd_all)
    rows = []
    for b, pts in sorted(per_depth.items()):
        zc = 0.5 * (depth_edges[b] + depth_edges[b + 1])
        Db, Db_err, _ = fit(pts)
        gamma = float("nan")
        if field_w is not None and len(field_w):
            prof = field_w.groupby("z").apply(lambda g: np.average(g["u"], weights=g["n"]),
                                              include_groups=False).sort_index()
            zz, uu = prof.index.to_numpy(float), prof.to_numpy(float)
            if zz.size >= 2 and math.isfinite(k):
                # gamma_dot = du/dz = (k/delta) u for the exponential profile (eq. 3.1)
                gamma = float(k / delta * np.interp(zc, zz, uu))
        rows.append({"z": zc, "gamma_dot": gamma, "gd2": gamma * d * d, "D": Db, "D_err": Db_err,
                     "n": int(sum(p[3] for p in pts))})
    summary = {"D": D, "D_err": D_err, "noise_var": c, "msd": [[p[0], p[1]] for p in msd_all]}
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


def compute_kinematics(tracks: pd.DataFrame, d: float, dt: float = 1.0, bins: Bins = Bins(),
                       L_surface: float | None = None, max_lag: int = 8) -> Kinematics:
    """All of §3 from tracks in the rising surface frame.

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
        Length of the analysed surface; bins are restricted to ``0 <= x <= L_surface``.
    """
    if len(tracks) == 0:
        raise InputError("no tracks: nothing was linked")
    disp = displacements(tracks, 1, dt)
    if L_surface is not None and math.isfinite(L_surface):
        disp = disp[(disp["x"] >= 0) & (disp["x"] <= L_surface)]
        x_range = (0.0, float(L_surface))
    else:
        x_range = None
    field = bin_fields(disp, d, bins, x_range=x_range)
    profiles = surface_profiles(field, d)
    if len(profiles) == 0:
        raise InputError("no flowing layer found in the tracks (no column with a velocity profile)")
    fit = fit_surface_velocity(profiles)
    delta = float(np.nanmean(profiles["delta"])) if profiles["delta"].notna().any() else float("nan")
    k, collapse = fit_k(field, profiles, delta)
    flow = flow_rate(field, d, bins)
    qfit = float("nan")
    if len(flow) >= 2:
        (b, a) = np.polyfit(flow["x"], flow["q"], 1)
        qfit = float(a)  # q at x = 0 (the inlet): eq. 3.1 with q(x) = q (1 - x/L)
    dsum, ddepth = diffusion(tracks, field, d, delta if math.isfinite(delta) else 8 * d, k, dt, bins,
                             max_lag=max_lag, x_range=x_range)
    summary = {"delta": delta, "delta_x_std": float(np.nanstd(profiles["delta"])), "k": k,
               "us_inlet": fit["us_inlet"], "us_slope": fit["us_slope"], "L": fit["L"], "q": qfit,
               "q_from_us": (fit["us_inlet"] * delta * (1 - math.exp(-k)) / k
                             if math.isfinite(k) and k > 0 else float("nan")),
               "D": dsum["D"], "D_err": dsum["D_err"], "D_noise_var": dsum["noise_var"], "msd": dsum["msd"],
               "n_displacements": int(len(disp))}
    return Kinematics(summary, field, profiles, collapse, ddepth, flow)
