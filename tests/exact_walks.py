"""Exact grain trajectories with a known long-time normal diffusivity and drift (no rendering).

Pure numpy, written independently of heapseg.kinematics / heapseg.segregation: the truth
of every number is the generator's own parameter, analytic, never an estimate.

Motion normal to the surface, per frame (the rising frame of eq. 3.2)::

    centre  c <- c + w(z) + w_s,i + v,        v <- a v + sqrt(1 - a^2) s xi
    cage    y <- b y + sqrt(1 - b^2) sigma_y eta
    z = c + y

``v`` is an AR(1) fluctuation velocity (correlation time ``tau`` frames, ``a = e^{-1/tau}``)
with stationary std ``s`` chosen so that the long-time diffusivity is exactly ``D``:
``D = s^2 (1 + a) / (2 (1 - a))`` (the sum of the velocity autocorrelation, discrete
Green-Kubo).  ``y`` is a stationary rattle in a harmonic cage (std ``sigma_y``, relaxation
``tau_y`` frames): bounded, so it changes the mean-square path at short lags only -- the
local slope overshoots D, dips while the centre is still ballistic, then settles -- and the
long-time D stays exactly ``D``.  ``w_s,i = S_D gamma_dot (1 - c_i)`` (eq. 3.3, light
up) with ``c_i`` counted each frame on the generator's own grid among the grain's cell mates
(the grain itself left out, so that a cell's species-mean drifts differ by exactly
``S_D gamma_dot``); the drift is imposed, so S_D is exact.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

D_PX = 10.0


def ar1_std(D: float, tau: float) -> float:
    """Stationary std of an AR(1) velocity with correlation time ``tau`` frames whose long-time
    diffusivity is ``D`` (``tau = 0``: fresh steps, ``s^2 = 2 D``)."""
    a = math.exp(-1.0 / tau) if tau > 0 else 0.0
    return math.sqrt(2.0 * D * (1.0 - a) / (1.0 + a))


def msd_exact(n, D: float, tau: float, sigma_y: float = 0.0, tau_y: float = 1.0):
    """The exact mean-square normal path over ``n`` frames of the walk above (no mean motion)."""
    n = np.asarray(n, float)
    a = math.exp(-1.0 / tau) if tau > 0 else 0.0
    s2 = ar1_std(D, tau) ** 2
    m = 2.0 * D * n - (2.0 * s2 * a * (1.0 - a ** n) / (1.0 - a) ** 2 if a > 0 else 0.0)
    b = math.exp(-1.0 / tau_y) if tau_y > 0 else 0.0
    return m + 2.0 * sigma_y ** 2 * (1.0 - b ** n)


def heap_walks(n: int = 3000, frames: int = 400, D: float = 0.05, tau: float = 0.0, *,
               sigma_y: float = 0.0, tau_y: float = 2.0, sd: float = 0.0, noise: float = 0.0,
               us0: float = 1.0, L: float = 1200.0, delta: float = 80.0, k: float = 2.3,
               grid=(12, 16), inflow: bool = True, z_top: float | None = None, steps: bool = False,
               start: int = 0, seed: int = 0):
    """Tracks ``frame, particle, xs, zs, species, species_conf`` of grains on a heap (eq. 3.1:
    ``u = us0 (1 - x/L) e^{kz/delta}``; eq. 3.2: the rising frame's normal velocity) with the
    normal motion of the module docstring, and the truth dict (``D``, ``S_D``, kinematics).

    ``sd`` is in px (``S_D``); ``noise`` the location noise (px, both coordinates); with
    ``inflow`` grains leaving the layer (below ``-1.6 delta``) or passing ``0.9 L`` are replaced
    by mixed grains fed at the inlet (a steady stream: the downstream columns are the most
    segregated, with the steepest gradients).  The top (centres at ``z_top``, default ``-d/2``)
    reflects the centre and its velocity; a ``z_top`` above the analysed layer (e.g. ``3 d``)
    keeps the free surface's confinement out of a test of the window rule (the exact D is
    then the same at every depth the estimator uses).

    ``steps``: also return, per row, the two parts of the centre's step to the next frame as
    the generator draws them: ``step_drift = w(z) + w_s,i`` (its imposed mean) and
    ``step_noise = v`` (the fluctuation velocity), so a reader can split any estimate that is
    linear in the steps into the imposed drift's share and the random steps' share.  The
    trajectories are the same with and without it (the reflection at the top is in neither).

    ``start``: rows of frames before it (a warm-up) are simulated with the same draws but not
    returned, so ``heap_walks(..., start=s)`` is ``heap_walks(...)`` cut at ``frame >= s``.
    """
    rng = np.random.default_rng(seed)
    q = us0 * delta * (1 - math.exp(-k)) / k
    ztop = -0.5 * D_PX if z_top is None else float(z_top)
    zbot = -1.6 * delta
    x = rng.uniform(0, 0.9 * L, n)
    c = rng.uniform(zbot, ztop, n)
    light = rng.random(n) < 0.5
    pid = np.arange(n)
    nxt = n
    a = math.exp(-1.0 / tau) if tau > 0 else 0.0
    s = ar1_std(D, tau)
    v = s * rng.standard_normal(n)
    b = math.exp(-1.0 / tau_y) if tau_y > 0 else 0.0
    y = sigma_y * rng.standard_normal(n)
    nxg, nzg = grid
    rows = []

    def light_fraction(x, z):
        ix = np.clip((x / (0.9 * L) * nxg).astype(int), 0, nxg - 1)
        iz = np.clip(((z + delta) / (delta + min(ztop, -0.5 * D_PX)) * nzg).astype(int), -1, nzg - 1)
        cell = np.where(iz >= 0, ix * nzg + iz, -1)
        ok = cell >= 0
        nl = np.bincount(cell[ok], weights=light[ok], minlength=nxg * nzg)
        na = np.bincount(cell[ok], minlength=nxg * nzg)
        # the light fraction of the *other* grains of the cell: a grain counted in its own c_i
        # would see (1 - c_i) lowered by ~1/N, and the species' mean drifts by (N - 1)/N
        # (-11 % for the ~9 grains of a cell); without itself the cell's mean drift is exact
        cc = np.maximum(cell, 0)
        others = na[cc] - 1
        cl = np.where(others > 0, (nl[cc] - light) / np.maximum(others, 1), 0.5)
        return np.where(ok, cl, 0.5)

    for f in range(frames):
        z = c + y
        row = {"frame": np.full(x.size, f), "particle": pid.copy(), "xs": x + noise * rng.standard_normal(x.size),
               "zs": z + noise * rng.standard_normal(x.size), "light": light.copy()}
        if f >= start:
            rows.append(row)
        uu = us0 * np.clip(1 - x / L, 0, None) * np.exp(k * np.minimum(c, 0) / delta)
        w = q / (L * (1 - math.exp(-k))) * (np.exp(k * np.minimum(c, 0) / delta) - 1)
        ws = np.zeros_like(c)
        if sd:
            cl = light_fraction(x, c)
            gam = k / delta * uu
            inside = c > -delta
            ws = np.where(inside, np.where(light, sd * gam * (1 - cl), -sd * gam * cl), 0.0)
        if steps:
            row["step_drift"] = w + ws
            row["step_noise"] = v
        x = x + uu
        c = c + w + ws + v
        # reflect the centre (and its velocity) at the top and at the bottom of the drift's layer
        over = c > ztop
        c = np.where(over, 2 * ztop - c, c)
        v = np.where(over, -v, v)
        v = a * v + math.sqrt(1 - a * a) * s * rng.standard_normal(x.size)
        y = b * y + math.sqrt(1 - b * b) * sigma_y * rng.standard_normal(x.size)
        if inflow:
            gone = (x > 0.9 * L) | (c < zbot)
            m = int(gone.sum())
            if m:
                x[gone] = rng.uniform(0, 0.02 * L, m)
                c[gone] = rng.uniform(-delta, ztop, m)
                light[gone] = rng.random(m) < 0.5
                v[gone] = s * rng.standard_normal(m)
                y[gone] = sigma_y * rng.standard_normal(m)
                pid = pid.copy()
                pid[gone] = np.arange(nxt, nxt + m)
                nxt += m
    df = pd.DataFrame({k: np.concatenate([r[k] for r in rows]) for k in rows[0]})
    df["species"] = _species_names(df.pop("light").to_numpy())
    df["species_conf"] = 1.0
    truth = {"D": D, "S_D": sd, "tau": tau, "sigma_y": sigma_y, "tau_y": tau_y, "us_inlet": us0,
             "us_slope": -us0 / L, "L": L, "delta": delta, "k": k, "d": D_PX}
    return df, truth


def _species_names(light: np.ndarray) -> pd.Series:
    """``"light"``/``"heavy"`` per row as pandas' string dtype, by an Arrow take (the same column
    as ``np.where(light, "light", "heavy")``, whose conversion takes ~0.6 us a row)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    dtype = pd.Series(["light"]).dtype
    names = pc.take(pa.array(["heavy", "light"], type=pa.large_string()), pa.array(light.astype(np.int8)))
    return pd.Series(names.to_pandas(types_mapper=lambda _: dtype) if dtype != object else names.to_pylist())


def layer_kinematics(truth: dict) -> dict:
    """The kinematics ``measure_segregation`` takes, from :func:`heap_walks`' truth."""
    return {k: truth[k] for k in ("delta", "k", "us_inlet", "us_slope", "L")}
