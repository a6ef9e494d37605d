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

__all__ = ["Bins", "displacements", "bin_edges", "bin_fields", "u_model", "w_model", "surface_profiles",
           "fit_surface_velocity", "fit_k", "flow_rate", "MAX_LAG_FRAMES"]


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

    Parameters
    ----------
    tracks : pandas.DataFrame
        Columns ``frame, particle, xs, zs`` (the rising surface frame) and optionally
        those of ``extra``.
    lag : int
        Frames between the two detections of a pair.
    dt : float
        Time of one frame.
    extra : sequence of str
        Columns of ``tracks`` carried along (taken at the earlier detection).

    Returns
    -------
    pairs : pandas.DataFrame
        One row per pair of detections of a track exactly ``lag`` frames apart:
        ``particle, frame`` (the earlier), ``x, z`` (the mid-point), ``dx, dz``
        (displacements), ``u, w`` (``dx/(lag dt)``, ``dz/(lag dt)``) and the columns
        of ``extra`` present in ``tracks``.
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
    """Edges from ``lo`` to at least ``hi`` in steps of ``width``.

    Parameters
    ----------
    lo, hi : float
        Range to cover.
    width : float
        Bin width (> 0).

    Returns
    -------
    edges : ndarray
        ``lo, lo + width, ...``, the last one ``>= hi``.

    Examples
    --------
    >>> bin_edges(0.0, 1.0, 0.3).round(6).tolist()
    [0.0, 0.3, 0.6, 0.9, 1.2]
    """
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
    """Eq. 3.1 profile shape: ``u = u_s exp(k z / delta)``.

    Parameters
    ----------
    z : array_like
        Depth coordinate (z = 0 at the surface, negative below).
    us : float or array_like
        Surface velocity u_s.
    k : float
        Decay constant of eq. 3.1.
    delta : float
        Flowing-layer depth δ.

    Returns
    -------
    u : ndarray or float
        Streamwise velocity.

    Examples
    --------
    >>> float(u_model(0.0, 2.0, 2.3, 10.0))
    2.0
    """
    return us * np.exp(k * np.asarray(z) / delta)


def w_model(z, q, L, k, delta):
    """Eq. 3.2: ``w = q/(L(1 - e^-k)) (e^{kz/δ} - 1)`` in the rising frame.

    Parameters
    ----------
    z : array_like
        Depth coordinate (z = 0 at the surface).
    q : float
        Flow rate per unit width, ``∫ u dz``.
    L : float
        Heap length.
    k : float
        Decay constant of eq. 3.1.
    delta : float
        Flowing-layer depth δ.

    Returns
    -------
    w : ndarray or float
        Normal velocity (0 at the surface, ``-q/L`` deep in the bed as ``k -> ∞``).
    """
    return q / (L * (1 - math.exp(-k))) * (np.exp(k * np.asarray(z) / delta) - 1)


def surface_profiles(field: pd.DataFrame, d: float, min_n: int = 10, crit: float = 0.1) -> pd.DataFrame:
    """Surface velocity and layer depth per streamwise bin.

    ``u_s(x)``: a weighted least-squares fit of ``ln u = ln u_s + z/λ`` to the
    bins of the column with ``u > 0.25 max u`` (the upper layer, where eq. 3.1
    holds and the signal is strong), evaluated at z = 0 -- the surface, half a
    diameter above the top centres.  ``delta(x)``: the depth where the binned
    profile, read downward, first falls below ``crit * u_s`` (linear
    interpolation between bin centres; the paper's 10 % criterion).

    Parameters
    ----------
    field : pandas.DataFrame
        Binned fields (:func:`bin_fields`): ``x, z, u, n`` at least.
    d : float
        Bead diameter, length unit.
    min_n : int
        Bins with fewer displacements are ignored.
    crit : float
        Fraction of u_s that defines the bottom of the layer.

    Returns
    -------
    profiles : pandas.DataFrame
        ``x, u_s, u_s_err, delta, n`` (n: displacements in the column).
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

    Parameters
    ----------
    profiles : pandas.DataFrame
        :func:`surface_profiles` output.
    x_max : float, optional
        Only columns with ``x <= x_max``.

    Returns
    -------
    fit : dict
        ``us_inlet``, ``us_slope`` and ``L`` (x where the fit vanishes,
        ``-us_inlet/us_slope``; NaN unless the slope is negative).  With fewer than
        two columns ``us_slope`` and ``L`` are NaN and ``us_inlet`` is their mean.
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
    ``-δ̄ < z < 0`` and ``u > 0``, weighted by counts.

    Parameters
    ----------
    field : pandas.DataFrame
        Binned fields (:func:`bin_fields`).
    profiles : pandas.DataFrame
        :func:`surface_profiles` output (u_s per column).
    delta : float
        Mean flowing-layer depth δ̄.
    min_n : int
        Bins with fewer displacements are ignored.

    Returns
    -------
    k : float
        The decay constant of eq. 3.1 (NaN without usable bins).
    collapse : pandas.DataFrame
        ``x, zeta = z/δ̄, ratio = u/u_s, ratio_err, n`` of the bins used.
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
    """Flow rate per column, ``q(x) = ∫ u dz`` from the bottom of the layer to the surface.

    The integral runs from ``z = -delta`` (the bottom of the flowing layer; default
    the deepest bin edge) to z = 0.  Bins with fewer than ``min_n`` displacements
    (e.g. the gaps between rows of beads when the bins are finer than a diameter)
    take u interpolated between their neighbours, so the integral does not lose
    their height; above the top populated bin u is held at its value up to the
    surface.

    Parameters
    ----------
    field : pandas.DataFrame
        Binned fields (:func:`bin_fields`).
    d : float
        Bead diameter, length unit.
    bins : Bins
        The bin sizes the field was made with.
    min_n : int
        Bins with fewer displacements are interpolated.
    delta : float, optional
        Depth of the flowing layer, length unit.

    Returns
    -------
    q : pandas.DataFrame
        ``x, q``.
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


