"""D against an analytic truth on exact trajectories (tests/exact_walks.py, no rendering).

The generator imposes the long-time normal diffusivity (AR(1) persistent walk, plus a bounded
rattle in a harmonic cage): the truth is its parameter, exact, never an estimate.  Fed
straight to ``compute_kinematics``.  Measured (3000 grains, noise 0.1 px; the layer's D,
depth average of the converged interior slabs; seeds 1 / 2):

| walk | former largest-slope rule | converged window |
| --- | --- | --- |
| fresh steps, 400 frames | -1 % | -0.5 % / -0.4 % |
| persistent, tau = 10, 400 frames | -12 % | -0.5 % / -1.9 % |
| persistent, tau = 25, 800 frames, lags to 512 | -- | -3.7 % / -0.9 % |
| persistent, tau = 25, 400 frames | -21 % | -7.4 % warned / -9.9 % (the pooled curve called converged) |
| caged (slope overshoots by 37 %), 400 frames | +342 % (not reached) | +0.6 % / +4.0 % |
"""


import numpy as np
import pytest

from exact_walks import D_PX, heap_walks, layer_kinematics, msd_exact
from heapseg.kinematics import Bins, compute_kinematics

D_TRUE = 0.05
CAGE = dict(sigma_y=1.1, tau_y=20.0)


def _kin(tau, frames=400, max_lag=None, **kw):
    tr, truth = heap_walks(n=3000, frames=frames, D=D_TRUE, tau=tau, noise=0.1, seed=1, **kw)
    with _quiet():
        return compute_kinematics(tr, D_PX, 1.0, Bins(), L_surface=truth["L"], max_lag=max_lag).summary


class _quiet:
    def __enter__(self):
        import warnings
        self._w = warnings.catch_warnings(record=True)
        self.log = self._w.__enter__()
        warnings.simplefilter("always")
        return self.log

    def __exit__(self, *a):
        return self._w.__exit__(*a)


def test_exact_msd_has_the_shapes_the_tests_need():
    """The analytic truth: the caged walk's local slope overshoots the long-time D by >= 30 %
    and settles at D; the persistent walk's rises to D."""
    n = np.arange(1, 400, dtype=float)
    s_cage = np.gradient(msd_exact(n, D_TRUE, 10.0, **CAGE), n) / 2
    assert s_cage.max() >= 1.3 * D_TRUE and s_cage[-1] == pytest.approx(D_TRUE, rel=0.01)
    s_pw = np.gradient(msd_exact(n, D_TRUE, 25.0), n) / 2
    assert s_pw[0] < 0.1 * D_TRUE and s_pw[-1] == pytest.approx(D_TRUE, rel=0.01)


@pytest.mark.parametrize("tau, frames, max_lag", [(0.0, 400, None), (10.0, 400, None), (25.0, 800, 512)])
def test_long_time_d_of_persistent_walks(tau, frames, max_lag):
    """The converged window's D against the imposed long-time D within 5 %, the window
    starting at least three memory times in (tau = 25 needs lags to 12 tau: 800 frames)."""
    s = _kin(tau, frames, max_lag)
    assert s["D"] == pytest.approx(D_TRUE, rel=0.05)
    assert s["D_plateau"]
    assert s["D_window"][0] >= 2.5 * tau
    lo, hi = s["D_ci"]
    assert lo <= s["D"] <= hi and hi - lo < 0.5 * s["D"]


def test_too_short_a_record_is_said():
    """tau = 25 on 400 frames (lags to 256 = 10 tau): no window reaches three memory times
    with a factor 4 after it in most slabs, so the reading is flagged, in strain, and it is
    still within 12 % (the longest window, 2.6 tau on)."""
    s = _kin(25.0)
    assert s["D"] == pytest.approx(D_TRUE, rel=0.12)
    assert not s["D_plateau"]
    assert "not converged" in s["D_warning"] and "strain" in s["D_warning"]


def test_caged_walk_is_not_read_at_its_overshoot():
    """The largest-slope rule returned the overshoot (+30 % and more); the converged rule reads
    the long-time value within 10 %."""
    s = _kin(10.0, **CAGE)
    assert s["D"] == pytest.approx(D_TRUE, rel=0.10)
    assert s["D_plateau"]


# --- S_D: the drift, not the flux -------------------------------------------------------------
#
# Walks with imposed segregation (eq. 3.3 on the generator's own 12 x 16 grid, each grain's c_i
# from its cell mates), S_D = 2 px = 0.2 d, D = 0.2 px^2/frame, inflow of mixed grains: the
# downstream columns segregate to c_l ~ 0.9-0.99 at the top, segregation near balance with
# diffusion (the log-ratio's scale D/(S_D gamma_dot) ~ 3-7 px, under a bin).  Truth: the imposed
# S_D.  Measured (3000 grains, frames 700-1400, seeds 4 and 5; docs/segregation.md):
# tau = 10: Fick drift 1.004, 0.983, one-frame flux 0.72, 3-memory-time lag 0.93;
# tau = 25: Fick drift 0.986, 0.993, flux 0.75, lag 0.87-0.88.

SD_TRUE = 2.0
D_SEG = 0.2


def _drift_and_flux(n: int, frames: int, tau: float):
    """S_D of segregating exact walks (seed 4, frames 600 on) by the Fick-corrected drift (D
    given exact) and by the one-frame flux velocity."""
    from heapseg.segregation import measure_segregation

    tr, truth = heap_walks(n=n, frames=frames, D=D_SEG, tau=tau, sd=SD_TRUE, noise=0.1, us0=2.0, seed=4, start=600)
    kin = layer_kinematics(truth)
    with _quiet():
        return (measure_segregation(tr, kin, n_boot=0, drift="fick", diffusion=D_SEG),
                measure_segregation(tr, kin, n_boot=0, drift="flux"))


@pytest.mark.slow
@pytest.mark.parametrize("tau", [10.0, 25.0])
def test_sd_is_the_drift_with_velocity_memory(tau):
    """The Fick-corrected drift recovers the imposed S_D, S_D,l and S_D,h within 10 %; the
    one-frame flux velocity (the former estimator) misses it by more than 15 %."""
    r, flux = _drift_and_flux(n=6000, frames=1200, tau=tau)
    assert r.drift == "fick"
    assert r.sd == pytest.approx(SD_TRUE, rel=0.10)
    assert r.sd_light == pytest.approx(SD_TRUE, rel=0.10)
    assert -r.sd_heavy == pytest.approx(SD_TRUE, rel=0.10)
    assert flux.sd < 0.85 * SD_TRUE
    # eq. 3.3 holds at every depth: the rows' S_D scatter about the layer's
    bd = r.by_depth.dropna(subset=["sd"])
    assert len(bd) >= 5 and (bd["sd"] > 0).all()


@pytest.mark.slow
def test_sd_of_fresh_steps():
    """Fresh steps (tau = 0): the Fick-corrected drift recovers the imposed S_D, S_D,l and S_D,h
    within 10 %; without memory the one-frame flux velocity (binned a frame before) is the
    drift too, and agrees with it within 3 %.

    The former "-19 %" (benchmarks/truth_gap.py) was one seed of a noisy sample, not a bias: at
    3000 grains x 500 frames the estimate spreads by 6.5 % over seeds (0.989 over 64 seeds, seed
    4 the lowest), and it splits exactly into the imposed drift's share (0.996) and the fresh
    random steps' share (mean zero by construction; -0.18 on that seed)
    (benchmarks/sd_seed_scatter.py, docs/segregation.md).  Here 8000 grains x 800 frames,
    measured over seeds 0-10: 0.982, spread 0.024 (0.922 to 1.011; seed 4, this one, 0.992), so
    the 10 % bound is more than 3 spreads from the mean; flux / Fick drift - 1 within +-0.01."""
    r, flux = _drift_and_flux(n=8000, frames=1400, tau=0.0)
    assert r.drift == "fick"
    assert r.sd == pytest.approx(SD_TRUE, rel=0.10)
    assert r.sd_light == pytest.approx(SD_TRUE, rel=0.10)
    assert -r.sd_heavy == pytest.approx(SD_TRUE, rel=0.10)
    assert flux.sd == pytest.approx(r.sd, rel=0.03)
