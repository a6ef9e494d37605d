"""Plain reference estimators on exact trajectories (issue 17: truth never from ``heapseg.ptv``).

Each is a few lines of numpy/pandas, written independently of the estimator it checks
(different binning, different way of removing the mean motion).
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def plain_long_time_D(tracks: pd.DataFrame, delta: float, d: float, lags=(120, 200), x_max: float | None = None):
    """Long-time normal diffusivity of the flowing grains: per-frame residuals about the mean
    normal velocity of their species and depth slab (d/2 slabs), summed along each track; the
    slope of the residual MSD between two long lags, ``(M(n2) - M(n1)) / (2 (n2 - n1))``.
    Only starts in the interior (two diameters from the surface and from -delta) of particles
    that stay flowing over the whole lag."""
    t = tracks.sort_values(["particle", "frame"])
    p = t["particle"].to_numpy()
    f = t["frame"].to_numpy()
    z = t["zs"].to_numpy(float)
    x = t["xs"].to_numpy(float)
    fl = t["flowing"].to_numpy(bool)
    sp = (t["species"].to_numpy() == "light").astype(int)
    nxt = np.r_[(p[1:] == p[:-1]) & (f[1:] == f[:-1] + 1), False]
    dz = np.where(nxt, np.r_[z[1:] - z[:-1], 0.0], np.nan)
    slab = np.floor(z / (0.5 * d)).astype(int)
    key = slab * 2 + sp
    ok = nxt & fl
    df = pd.DataFrame({"key": key[ok], "dz": dz[ok]})
    wbar = df.groupby("key")["dz"].mean()
    r = np.where(ok, dz - wbar.reindex(key).fillna(0).to_numpy(), np.nan)
    out = {}
    # cumulative residual per track (NaN where the step is not flowing: breaks)
    cum = np.zeros(len(t))
    for_breaks = ~np.isfinite(r)
    rr = np.where(for_breaks, 0.0, r)
    cs = np.cumsum(rr)
    bad_cum = np.cumsum(for_breaks.astype(int))
    cum = np.r_[0.0, cs[:-1]]            # residual sum before row i (track-local via differences)
    bc = np.r_[0, bad_cum[:-1]]
    keyf = p.astype(np.int64) * (f.max() + 10) + f
    for n in lags:
        j = np.searchsorted(keyf, keyf + n)
        j = np.minimum(j, len(keyf) - 1)
        good = (keyf[j] == keyf + n) & fl & (z < -2 * d) & (z > -delta + 2 * d)
        if x_max is not None:
            good &= x < x_max
        good &= (bc[j] - bc) == 0         # no non-flowing step in between
        disp = cum[j][good] - cum[good]
        out[n] = (float(np.mean(disp ** 2)), int(good.sum()))
    (n1, (m1, _)), (n2, (m2, c2)) = list(out.items())[:2]
    return (m2 - m1) / (2.0 * (n2 - n1)), out


def plain_sd(tracks: pd.DataFrame, kin: dict, nx: int = 6, nz: int = 10, skip_top: int = 1):
    """S_D from exact trajectories, written plainly (paper §1, eq. 3.3): per bin of an own
    ``nx x nz`` grid over ``0 < x < L_view`` and ``-delta < z < 0`` (bins by the start of each
    one-frame step), the light fraction ``c`` of the steps, the species' mean normal velocity
    ``w_i`` and the mixture's ``w = c w_l + (1 - c) w_h``; ``w_s,i = w_i - w`` regressed through
    the origin on ``gamma (1 - c_i)``, ``gamma = (k/delta) u_s(x) e^{kz/delta}`` of the true
    kinematics.  The top ``skip_top`` rows of bins are left out (the reflecting top).
    Returns ``(S_D, S_D_light, S_D_heavy)``."""
    t = tracks.sort_values(["particle", "frame"])
    p, f = t["particle"].to_numpy(), t["frame"].to_numpy()
    x, z = t["xs"].to_numpy(float), t["zs"].to_numpy(float)
    light = t["species"].to_numpy() == "light"
    nxt = np.r_[(p[1:] == p[:-1]) & (f[1:] == f[:-1] + 1), False]
    w = np.r_[z[1:] - z[:-1], 0.0]
    delta, k = kin["delta"], kin["k"]
    L = kin.get("L_view", kin["L"])
    ix = np.floor(x / L * nx).astype(int)
    iz = np.floor((z + delta) / delta * nz).astype(int)
    ok = nxt & (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz - skip_top)
    df = pd.DataFrame({"b": ix[ok] * nz + iz[ok], "light": light[ok], "w": w[ok], "x": x[ok], "z": z[ok]})
    num, den = {True: 0.0, False: 0.0}, {True: 0.0, False: 0.0}
    for _, g in df.groupby("b"):
        gl, gh = g[g.light], g[~g.light]
        if len(gl) < 50 or len(gh) < 50:
            continue
        c = len(gl) / len(g)
        wm = c * gl.w.mean() + (1 - c) * gh.w.mean()
        us = max(kin["us_inlet"] + kin["us_slope"] * g.x.mean(), 0.0)
        gam = k / delta * us * np.exp(k * g.z.mean() / delta)
        for is_l, gi, ci in ((True, gl, c), (False, gh, 1 - c)):
            X = gam * (1 - ci)
            num[is_l] += len(gi) * X * (gi.w.mean() - wm)
            den[is_l] += len(gi) * X * X
    sl, sh = num[True] / den[True], num[False] / den[False]
    return 0.5 * (sl - sh), sl, sh


def plain_diffusive_D(tracks: pd.DataFrame, delta: float, d: float, lags=(2, 5, 10, 20, 40, 80, 160),
                      dx_d: float = 4.0, dz_d: float = 0.4, x_max: float | None = None, min_pairs: int = 500):
    """D where the non-affine normal path is diffusive, written plainly (§3d, eq. 4.2's D).

    Each one-frame step of a track has the mean step of its species in its ``dx_d d x dz_d d``
    bin (of the step's start) subtracted; the residuals are summed along the track (a path
    ends at a step that is not ``flowing``, when that column exists).  ``M(n)`` is the mean
    square of that path over ``n`` frames for starts inside the layer (``-delta + d < z <
    -d``, ``x < x_max``); D is the largest slope ``(M(n2) - M(n1)) / (2 (n2 - n1))`` between
    consecutive lags with at least ``min_pairs`` pairs: the diffusive regime lies between the
    ballistic crossover of the velocity memory (slope still rising) and the confinement of
    the layer's top, bottom and the species' drift at long lags (slope falling).
    Returns ``(D, curve)`` with ``curve`` a list of ``(n, M(n), pairs)``."""
    t = tracks.sort_values(["particle", "frame"])
    p, f = t["particle"].to_numpy(), t["frame"].to_numpy()
    x, z = t["xs"].to_numpy(float), t["zs"].to_numpy(float)
    sp = (t["species"].astype(str).to_numpy() == "light").astype(np.int64)
    fl = t["flowing"].to_numpy(bool) if "flowing" in t.columns else np.ones(len(t), bool)
    step = np.r_[(p[1:] == p[:-1]) & (f[1:] == f[:-1] + 1), False]
    dz = np.r_[z[1:] - z[:-1], 0.0]
    key = (np.floor(x / (dx_d * d)).astype(np.int64) * 100_000 + np.floor(z / (dz_d * d)).astype(np.int64)) * 2 + sp
    ok = step & fl
    mean = pd.Series(dz[ok]).groupby(key[ok]).mean()
    r = np.where(ok, dz - mean.reindex(key).fillna(0.0).to_numpy(), 0.0)
    cum = np.r_[0.0, np.cumsum(r)[:-1]]
    ends = np.r_[0, np.cumsum(~ok)[:-1]]          # paths end at a missing or non-flowing step
    kf = p.astype(np.int64) * (int(f.max()) + 10) + f
    inside = (z > -delta + d) & (z < -d) & fl
    if x_max is not None:
        inside &= x < x_max
    curve = []
    for n in lags:
        j = np.minimum(np.searchsorted(kf, kf + n), len(kf) - 1)
        good = inside & (kf[j] == kf + n) & (ends[j] == ends)
        if good.sum() >= min_pairs:
            curve.append((n, float(np.mean((cum[j][good] - cum[good]) ** 2)), int(good.sum())))
    slopes = [(b[1] - a[1]) / (2.0 * (b[0] - a[0])) for a, b in zip(curve[:-1], curve[1:])]
    return (max(slopes) if slopes else float("nan")), curve
