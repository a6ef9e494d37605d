"""kinematics on tracks with exact, known kinematics (no images): every estimator recovers its input."""

import math

import numpy as np
import pandas as pd
import pytest

from heapseg.kinematics import Bins, compute_kinematics, displacements, w_model

D_PX = 10.0          # particle diameter, px
US0, DELTA, K, L = 4.0, 80.0, 2.3, 600.0
Q = US0 * DELTA * (1 - math.exp(-K)) / K


def _flow_tracks(n=3000, frames=40, D=0.05, noise=0.1, seed=0, tau=0.0):
    """Particles advected by eqs. 3.1-3.2 (rising frame) plus a normal fluctuation velocity,
    AR(1) with correlation time ``tau`` frames (0: a fresh step each frame) and long-time
    diffusivity D (written here, independently of synthetic.flow); noisy positions."""
    rng = np.random.default_rng(seed)
    xs = rng.uniform(0, L, n)
    zs = rng.uniform(-1.6 * DELTA, -0.5 * D_PX, n)
    a = math.exp(-1 / tau) if tau > 0 else 0.0
    s = math.sqrt(2 * D * (1 - a) / (1 + a))           # stationary std: D = s^2 (1+a)/(2(1-a))
    v = s * rng.standard_normal(n)
    za = np.zeros(n)                 # exact non-affine normal displacement so far (truth only)
    rows = []
    for f in range(frames):
        rows.append(pd.DataFrame({"frame": f, "particle": np.arange(n),
                                  "xs": xs + rng.normal(0, noise, n), "zs": zs + rng.normal(0, noise, n),
                                  "species": np.where(np.arange(n) % 2, "light", "heavy"), "za": za, "z_true": zs}))
        u = US0 * np.clip(1 - xs / L, 0, None) * np.exp(K * zs / DELTA)
        w = w_model(zs, Q, L, K, DELTA)
        xs = xs + u
        z_new = np.minimum(zs + w + v, -0.5 * D_PX)
        za = za + (z_new - zs - w)
        zs = z_new
        v = a * v + math.sqrt(1 - a * a) * s * rng.standard_normal(n)
    return pd.concat(rows, ignore_index=True)


@pytest.fixture(scope="module")
def kin():
    return compute_kinematics(_flow_tracks(), D_PX, 1.0, Bins(), L_surface=L)


def test_displacements_pairs_frames():
    t = pd.DataFrame({"frame": [0, 1, 3, 0, 1], "particle": [1, 1, 1, 2, 2],
                      "xs": [0.0, 1.0, 5.0, 10.0, 12.0], "zs": [0, 0, 0, -1, -3.0]})
    d = displacements(t, lag=1, dt=0.5)
    assert len(d) == 2  # 1->3 is not a lag-1 pair
    r = d.set_index("particle")
    assert r.loc[1, "u"] == pytest.approx(2.0) and r.loc[2, "w"] == pytest.approx(-4.0)
    assert r.loc[2, "z"] == pytest.approx(-2.0)
    assert len(displacements(t, lag=2)) == 1


def test_surface_velocity_and_L(kin):
    p = kin.profiles
    truth = US0 * (1 - p["x"] / L)
    inner = p["x"] < 0.8 * L
    assert np.sqrt(np.mean(((p["u_s"] - truth) / truth)[inner] ** 2)) < 0.03
    s = kin.summary
    assert s["us_inlet"] == pytest.approx(US0, rel=0.03)
    assert s["L"] == pytest.approx(L, rel=0.05)


def test_delta_k_q(kin):
    s = kin.summary
    # the 10 % criterion on an exact exponential: delta ln(10)/k
    assert s["delta"] == pytest.approx(DELTA * math.log(10) / K, rel=0.06)
    assert s["k"] == pytest.approx(K, rel=0.06)
    assert s["q"] == pytest.approx(Q, rel=0.06)


def test_normal_velocity_follows_eq_3_2(kin):
    f = kin.field
    prof = f.groupby("z").apply(lambda g: np.average(g["w"], weights=g["n"]), include_groups=False)
    z = prof.index.to_numpy()
    sel = (z > -DELTA) & (z < -D_PX)
    model = w_model(z[sel], Q, L, K, DELTA)
    # w(-delta) = -q/L: compare on the scale of v_r'
    assert np.sqrt(np.mean((prof.to_numpy()[sel] - model) ** 2)) < 0.15 * Q / L


def test_diffusivity_recovered_despite_noise(kin):
    assert kin.summary["D"] == pytest.approx(0.05, rel=0.1)
    # the intercept holds the location noise, 2 sigma^2 = 0.02 px^2
    by = kin.diffusion
    assert len(by) >= 4 and np.all(by["gd2"].iloc[-3:] > by["gd2"].iloc[:3].mean())


def test_diffusivity_zero_is_small():
    k0 = compute_kinematics(_flow_tracks(n=1500, frames=25, D=0.0, seed=2), D_PX, 1.0, Bins(), L_surface=L)
    assert abs(k0.summary["D"]) < 0.005


def test_units_scale_linearly():
    t = _flow_tracks(n=1500, frames=20, seed=1)
    a = compute_kinematics(t, D_PX, 1.0, Bins(), L_surface=L).summary
    px, fps = 3e-4, 400.0
    ts = t.assign(xs=t["xs"] * px, zs=t["zs"] * px)
    b = compute_kinematics(ts, D_PX * px, 1 / fps, Bins(), L_surface=L * px).summary
    assert b["us_inlet"] == pytest.approx(a["us_inlet"] * px * fps, rel=1e-6)
    assert b["delta"] == pytest.approx(a["delta"] * px, rel=1e-6)
    assert b["k"] == pytest.approx(a["k"], rel=1e-6)
    assert b["D"] == pytest.approx(a["D"] * px * px * fps, rel=1e-6)


def test_accumulator_pair_sums_equal_a_direct_count():
    """FieldAccumulator.add (compiled pair search) against a direct statement of its sums:
    tracks with gaps, unsorted rows, a window [first, stop), points outside the bins."""
    from heapseg.kinematics import FieldAccumulator

    rng = np.random.default_rng(5)
    rows = []
    for pid in range(60):
        f0 = int(rng.integers(0, 30))
        frames = np.arange(f0, f0 + int(rng.integers(3, 40)))
        frames = frames[rng.random(frames.size) > 0.15]  # gaps
        x = rng.uniform(-20, 260) + np.cumsum(rng.normal(2, 1, frames.size))
        z = rng.uniform(-75, 8) + np.cumsum(rng.normal(0, 0.5, frames.size))
        rows += [(int(f), pid, a, b) for f, a, b in zip(frames, x, z)]
    tr = pd.DataFrame(rows, columns=["frame", "particle", "xs", "zs"]).sample(frac=1, random_state=1)
    d, dt, first, stop, lag_max = 10.0, 0.5, 8, 50, 8
    acc = FieldAccumulator(d, Bins(), (0.0, 240.0), dt, lag_max)
    acc.add(tr, first=first, stop=stop)

    nx, nz = len(acc.xe) - 1, len(acc.ze) - 1
    f = np.zeros((5, nx, nz))
    m = np.zeros((lag_max, 6, 2, nx, nz))
    assert list(acc.lags) == list(range(1, lag_max + 1))

    def cell(xv, zv):
        ix = int(np.searchsorted(acc.xe, xv, side="right")) - 1
        iz = int(np.searchsorted(acc.ze, zv, side="right")) - 1
        return (ix, iz) if 0 <= ix < nx and 0 <= iz < nz else None

    pos = {(r.particle, r.frame): (r.xs, r.zs) for r in tr.itertuples()}
    n_disp = 0
    for (pid, fr), (x0, z0) in pos.items():
        if not first <= fr < stop:
            continue
        for lag in range(1, lag_max + 1):
            if (pid, fr + lag) not in pos:
                continue
            x1, z1 = pos[(pid, fr + lag)]
            if lag == 1 and (c := cell(0.5 * (x0 + x1), 0.5 * (z0 + z1))):
                u, w = (x1 - x0) / dt, (z1 - z0) / dt
                f[:, c[0], c[1]] += (1, u, u * u, w, w * w)
                n_disp += 1
            if c0 := cell(x0, z0):
                zeta = z0 - 0.5 * (acc.ze[c0[1]] + acc.ze[c0[1] + 1])
                dz = z1 - z0
                m[lag - 1, :, 0, c0[0], c0[1]] += (1, dz, dz * dz, zeta, zeta * zeta, zeta * dz)
    assert n_disp > 300 and acc.n_disp == n_disp
    np.testing.assert_allclose(acc.f, f, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(acc.m, m, rtol=1e-12, atol=1e-9)


def _plain_D(tracks, lags=(150, 250)):
    """Truth written here: the long-lag slope of the mean-square exact non-affine normal
    displacement (the generator's own sum of fluctuation steps, column ``za``), starts between
    -0.8 delta and -2 d."""
    t = tracks.sort_values(["particle", "frame"])
    piv = t.pivot(index="particle", columns="frame", values="za").to_numpy()
    z = t.pivot(index="particle", columns="frame", values="z_true").to_numpy()
    out = []
    for n in lags:
        z0 = z[:, :-n].ravel()
        ok = (z0 < -2 * D_PX) & (z0 > -0.8 * DELTA)
        out.append(np.mean(((piv[:, n:] - piv[:, :-n]).ravel()[ok]) ** 2))
    return (out[1] - out[0]) / (2 * (lags[1] - lags[0]))


@pytest.fixture(scope="module", params=[0.0, 10.0, 25.0], ids=lambda t: f"tau{t:g}")
def memory_case(request):
    tau = request.param
    tr = _flow_tracks(n=1500, frames=320, D=0.05, noise=0.15, seed=3, tau=tau)
    return tau, tr, compute_kinematics(tr, D_PX, 1.0, Bins(), L_surface=L).summary


def test_diffusivity_with_velocity_memory(memory_case):
    """With grains that keep their fluctuation velocity over tau frames, D is the long-time
    slope where the running slope of the MSD converged (flat within its error over a factor
    4 in lag, kinematics.diffusion.converged_window).  Measured (320 frames, noise 0.15 px,
    truth the long-lag slope of the generator's own path): -2.9 % and -1.7 % at tau = 0 and
    10, converged.  At tau = 25, 320 frames cannot hold a factor-4 window beyond the crossover:
    the estimator says so (not converged, -20 %, a warning naming the strain reached) instead
    of choosing a window silently (the former largest-slope rule returned -11 % as reached)."""
    tau, tr, s = memory_case
    truth = _plain_D(tr)
    assert truth == pytest.approx(0.05, rel=0.15)      # the generator does what it says
    assert len(s["msd"]) > 10 and all(len(r) == 3 for r in s["msd"])
    if tau < 20:
        assert s["D_plateau"] and s["D_warning"] is None
        assert s["D"] == pytest.approx(truth, rel=0.15)
        # the window starts beyond the correlation time (the ballistic part is left out)
        assert s["D_window"][0] >= 1.5 * tau
        assert s["D_ci"][0] <= s["D"] <= s["D_ci"][1]
    else:
        assert not s["D_plateau"]
        assert "not converged" in s["D_warning"] and "strain" in s["D_warning"] and "frame" in s["D_warning"]
        assert s["D"] < truth


def test_too_short_video_is_reported():
    """A clip shorter than the crossover (40 frames at tau = 25) never becomes diffusive:
    the plateau is not reached, a one-line warning says so, and the value is a lower bound."""
    from heapseg.kinematics import DiffusionWarning

    tr = _flow_tracks(n=1500, frames=40, D=0.05, noise=0.15, seed=4, tau=25.0)
    with pytest.warns(DiffusionWarning, match="lower bound"):
        s = compute_kinematics(tr, D_PX, 1.0, Bins(), L_surface=L).summary
    assert not s["D_plateau"]
    assert "\n" not in s["D_warning"]
    assert s["D"] < 0.8 * 0.05


def test_max_lag_option_in_seconds():
    """--max-lag (seconds) sets the longest MSD lag in frames; without a frame rate it is refused."""
    from heapseg.errors import InputError
    from heapseg.ptv.cli import main
    from heapseg.kinematics import FieldAccumulator

    meta = {"diameter": 0.003, "surface_L": 0.4, "fps": 400.0, "frame_step": 2, "max_lag_s": 0.2,
            "xs_drift": 0.001}
    acc = FieldAccumulator.from_meta(meta, Bins())
    assert acc.max_lag == 40 and acc.lags[-1] == 40 and acc.dt == pytest.approx(2 / 400)
    assert acc.x_drift == 0.001 and acc.z0_from_grains
    with pytest.raises(InputError, match="--fps"):
        FieldAccumulator.from_meta({"diameter": 10, "surface_L": 400, "max_lag_s": 0.2}, Bins())
    assert main(["track", "nonexistent.avi", "--diameter-px", "10", "--surface", "auto", "--max-lag", "0.2",
                 "--out", "x"]) == 2


def test_flow_against_the_surface_line_is_refused():
    """A surface line given the wrong way round (wall first) makes the flow run towards
    x = 0: a one-line error that says so, never a silent negative q (issue 15)."""
    from heapseg.errors import InputError

    t = _flow_tracks(n=1500, frames=25, D=0.0, seed=2)
    good = compute_kinematics(t, D_PX, 1.0, Bins(), L_surface=L).summary
    assert good["q"] > 0 and good["geometry_warning"] is None
    rev = t.assign(xs=L - t["xs"])      # the same flow seen from a reversed line
    with pytest.raises(InputError, match="against the surface line; give the surface upstream"):
        compute_kinematics(rev, D_PX, 1.0, Bins(), L_surface=L)
