"""The independent truths themselves (oracles, not the estimators).

``tests/exact_walks.py`` imposes the long-time normal diffusivity D and the segregation drift
S_D of its grains; ``synthetic.dem_truth`` gives the DEM heap's memory time, long-time D and
drift S_D from the exact trajectories.  These tests check, with plain numpy on the exact
positions, that the oracles are what they say: the walks' long-lag mean-square path grows
at 2 D, their species drift is S_D gamma_dot (1 - c_i), and the DEM's new truths are finite
and positive, the long-time D below the former largest-slope D.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from exact_walks import D_PX, heap_walks, msd_exact

D_TRUE = 0.05


def _positions(tr, n):
    """``zs`` as an array (frames, grains): without inflow every grain is in every frame."""
    t = tr.sort_values(["frame", "particle"])
    return t["zs"].to_numpy().reshape(-1, n)


@pytest.mark.parametrize("tau, cage", [(0.0, {}), (10.0, {}), (25.0, {}),
                                       (10.0, {"sigma_y": 1.1, "tau_y": 20.0})],
                         ids=["fresh", "tau10", "tau25", "caged"])
def test_walks_long_lag_msd_slope_is_the_analytic_D(tau, cage):
    """The slope of <dz^2> between lags of 10 and 20 memory times (the longer of tau and the
    cage's tau_y) is 2 D.  Flow off (us0 = 0: the positions are the fluctuations alone), the top
    6 rms paths above every analysed start (its reflection never reached).  Per grain, the
    slope from all start frames (2 blocks of 10 memory times); grains are independent, so the
    standard error is the spread over grains / sqrt(N).  With N ~ 1900 grains it is 3.3 %:
    Gaussian increments A (to m1) and B (m1 to m2) give var(B^2 + 2AB) = 6 msd(m1)^2, a
    relative error sqrt(6 / N_eff), N_eff ~ 2.8 N.  Bound: 3 standard errors (~10 %; a few %
    would take ~10x the grains), the error measured 0.0 % to -3.2 %; the exact slope
    (msd_exact's) equals D within 1e-4 at these lags."""
    n = 2000
    mem = max(tau, cage.get("tau_y", 0.0), 1.0)
    m1, m2 = int(10 * mem), int(20 * mem)
    frames = m2 + 2 * m1 + 1
    tr, truth = heap_walks(n=n, frames=frames, D=D_TRUE, tau=tau, us0=0.0, delta=400.0, inflow=False,
                           z_top=0.0, seed=11, **cage)
    z = _positions(tr, n)
    rms = math.sqrt(2 * D_TRUE * m2) + 2 * cage.get("sigma_y", 0.0)
    keep = z[0] < -6 * rms
    z = z[:, keep]
    starts = frames - m2
    d1 = (z[m1:m1 + starts] - z[:starts]) ** 2
    d2 = (z[m2:m2 + starts] - z[:starts]) ** 2
    slope_g = (d2.mean(0) - d1.mean(0)) / (2.0 * (m2 - m1))
    D_hat = float(slope_g.mean())
    se = float(slope_g.std(ddof=1) / math.sqrt(slope_g.size))
    exact = float((msd_exact(m2, D_TRUE, tau, **cage) - msd_exact(m1, D_TRUE, tau, **cage)) / (2.0 * (m2 - m1)))
    assert exact == pytest.approx(truth["D"], rel=1e-4)
    assert keep.sum() > 0.8 * n and se < 0.04 * D_TRUE
    assert abs(D_hat - exact) < 3 * se, (D_hat, exact, se)


def _cell_mates_light_fraction(x, z, light, L, delta, z_top, grid=(12, 16)):
    """The light fraction of the other grains of each grain's cell on the walks' stated grid
    (12 x 16 cells over 0 < x < 0.9 L, -delta < z < z_top); NaN outside or alone."""
    nx, nz = grid
    ix = np.floor(x / (0.9 * L) * nx).astype(int)
    iz = np.floor((z + delta) / (delta + z_top) * nz).astype(int)
    ok = (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz)
    cell = np.where(ok, ix * nz + iz, 0)
    nl = np.bincount(cell[ok], weights=light[ok], minlength=nx * nz)
    na = np.bincount(cell[ok], minlength=nx * nz).astype(float)
    others = na[cell] - 1
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (nl[cell] - light) / others
    return np.where(ok & (others > 0), c, np.nan)


def test_walks_species_drift_is_the_imposed_SD():
    """Per grain and frame, the normal step minus the mean flow w(z) of eq. 3.2 is, on average,
    +S_D gamma_dot (1 - c_l) for a light grain and -S_D gamma_dot c_l for a heavy one (eq. 3.3;
    gamma_dot = k u / delta from eq. 3.1; c_l of its cell mates), regressed over ~0.27 M steps
    per species.
    Fresh steps (tau = 0): a step is independent of where it starts, so the mean step binned
    at the start is the drift (with memory it also holds the diffusive flux, the point of
    docs/segregation.md).  Bound: 4 standard errors of the slope (noise std sqrt(2 D) per
    step, independent steps; 1.5 % each here; measured -2.2 % light, +2.6 % heavy), the
    standard error itself under 3 %."""
    sd, D, us0, L, delta, k = 2.0, 0.005, 2.0, 1200.0, 80.0, 2.3
    tr, truth = heap_walks(n=3000, frames=300, D=D, tau=0.0, sd=sd, us0=us0, L=L, delta=delta, k=k, seed=5)
    assert truth["S_D"] == sd
    z_top = -0.5 * D_PX
    t = tr.sort_values(["particle", "frame"])
    pid, fr = t["particle"].to_numpy(), t["frame"].to_numpy()
    x, z = t["xs"].to_numpy(), t["zs"].to_numpy()
    light = (t["species"] == "light").to_numpy()
    c = np.full(x.size, np.nan)
    for f in np.unique(fr):
        m = fr == f
        c[m] = _cell_mates_light_fraction(x[m], z[m], light[m], L, delta, z_top)
    nxt = np.r_[(pid[1:] == pid[:-1]) & (fr[1:] == fr[:-1] + 1), False]
    dz = np.r_[np.diff(z), 0.0]
    q = us0 * delta * (1 - math.exp(-k)) / k
    e = np.exp(k * np.minimum(z, 0) / delta)
    w = q / (L * (1 - math.exp(-k))) * (e - 1)                         # eq. 3.2, rising frame
    gam = k / delta * us0 * np.clip(1 - x / L, 0, None) * e             # du/dz of eq. 3.1
    # inside the drift's layer, away from the reflecting top (4 step stds)
    use = nxt & np.isfinite(c) & (z > -delta) & (z < z_top - 4 * math.sqrt(2 * D))
    for name, sp, X in (("light", light, gam * (1 - c)), ("heavy", ~light, -gam * c)):
        m = use & sp
        Y = dz[m] - w[m]
        Xm = X[m]
        S = float(np.sum(Xm * Y) / np.sum(Xm * Xm))
        se = math.sqrt(2 * D) / math.sqrt(float(np.sum(Xm * Xm)))
        assert m.sum() > 1e5 and se < 0.03 * sd, (name, m.sum(), se)
        assert abs(S - sd) < 4 * se, (name, S, sd, se)


def test_dem_truth_memory_time_long_time_D_and_drift(tmp_path):
    """The shipped DEM case: the memory time of the normal velocity, the long-time D (10-20
    memory times) and the drift S_D (6 memory times) are finite and positive; the long-time D
    lies below the former largest-slope D (the velocity autocorrelation's negative lobe bends
    the path's slope down after its maximum), and the old keys are still there."""
    from heapseg.synthetic.dem import read_trajectories
    from heapseg.synthetic.dem_truth import HeapGeometry, heap_truth

    df, meta = read_trajectories(Path(__file__).parent / "data" / "dem" / "dem_case.npz")
    geo = HeapGeometry(meta["width"], meta["diameter"], meta["x0"], meta["frame_dt"])
    T = heap_truth(df.rename(columns={"x_m": "x", "y_m": "y", "d_m": "d"}), geo)
    diff, seg, kin = T["diffusion"], T["segregation"], T["kinematics"]
    tau = diff["memory_time"]["tau"]
    assert math.isfinite(tau) and tau > 0.5 and diff["memory_time"]["zero_crossing_found"]
    vacf = np.asarray(diff["vacf"])
    assert vacf[0] == 1.0 and vacf.min() < 0                       # a negative lobe
    m1, m2 = diff["D_long_time_window"]
    assert m1 >= 10 * tau and diff["D_long_time_window_s"][1] >= 15 * tau * geo.dt
    assert math.isfinite(diff["D_long_time"]) and diff["D_long_time"] > 0
    assert diff["D_long_time"] < diff["D"]                         # the old key: the largest slope
    for key in ("S_D_drift", "S_D_drift_light"):
        assert math.isfinite(seg[key]) and seg[key] > 0
    assert seg["S_D_drift_heavy"] < 0 and seg["S_D_drift_memory_times"] >= 6.0
    assert 0.8 * kin["delta"] < kin["delta_bar_inside_L"] < 1.2 * kin["delta"]
