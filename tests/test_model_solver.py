"""Physics checks of the steady solver (paper eqs. 4.2-4.3)."""

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.model import exponential, measured, plug_flow, solve
from heapseg.model.solver import DEFAULT_NZ, default_resolution, x_steps
from reference.figure10 import fig10_windows


def _step_ends(sol):
    """Stations at the ends of the x steps (even indices; last = x=1 closure dropped)."""
    return sol.x[:-1][0::2], sol.deposit[:-1][0::2]


def test_no_segregation_leaves_inlet_concentration():
    sol = solve(189.0, 0.0, c0=0.37)
    # round-off only, amplified by 1/a(x) as the flux a(x) U c -> 0 at the wall
    assert np.abs(sol.c - 0.37).max() < 1e-8
    assert np.abs(sol.deposit - 0.37).max() < 1e-8
    assert np.abs(sol.c[:, sol.x <= 0.99] - 0.37).max() < 1e-13


@pytest.mark.parametrize("c0", [0.2, 0.5, 0.8])
@pytest.mark.parametrize("pe, lam", [(189.0, 0.21), (500.0, 2.0)])
def test_deposit_conserves_the_inflow(c0, pe, lam):
    sol = solve(pe, lam, c0=c0)
    assert sol.weights.sum() == pytest.approx(1.0, abs=1e-13)
    # the discrete balance: exact to round-off
    assert abs(sol.deposit_mean() - c0) < 1e-12
    # and the plain trapezoid rule over the stations, to 1e-4
    assert abs(np.trapezoid(sol.deposit, sol.x) - c0) < 1e-4
    assert sol.c.min() > -1e-6 and sol.c.max() < 1 + 1e-6  # bounded (step rejection at 1e-7)


def test_light_rises_and_deposit_dips_then_rises():
    sol = solve(189.0, 0.21)
    top, bottom = sol.c[-1], sol.c[0]
    mid = (sol.x > 0.3) & (sol.x < 0.6)
    assert np.all(top[mid] > 0.9) and np.all(bottom[mid] < 0.45)
    ok = fig10_windows(sol.x, sol.deposit)
    assert all(ok.values()), ok
    assert sol.deposit_at(0.95) > 0.99


@pytest.mark.parametrize("pe, lam", [(378.0, 0.21), (94.5, 0.21), (189.0, 0.273), (189.0, 0.1615),
                                     (226.8, 0.21), (157.5, 0.21), (189.0, 0.231), (189.0, 0.191)])
def test_figure10_windows_reject_wrong_parameters(pe, lam):
    """The windows above discriminate: D halved or doubled, D or S_D off by 10-30 %
    (Pe x 1.2 or / 1.2, Lambda x 1.1 or / 1.1 and x 1.3 or / 1.3) fail at least one."""
    sol = solve(pe, lam)
    assert not all(fig10_windows(sol.x, sol.deposit).values())


def test_species_swap_gives_one_minus_c():
    a = solve(189.0, 0.21, c0=0.3)
    b = solve(189.0, -0.21, c0=0.7)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)  # adaptive steps, same to round-off
    k = a.x <= 0.99   # beyond, round-off is amplified by 1/(1 - x) as the flow stops
    np.testing.assert_allclose(b.c[:, k], 1.0 - a.c[:, k], atol=1e-9)
    np.testing.assert_allclose(b.deposit[k], 1.0 - a.deposit[k], atol=1e-9)
    np.testing.assert_allclose(b.deposit, 1.0 - a.deposit, atol=1e-6)
    # also for a concentration-dependent Lambda(c): heavy view is -Lambda(1 - c)
    lam = lambda c: 0.15 + 0.1 * c  # noqa: E731
    a = solve(150.0, lam, c0=0.4)
    b = solve(150.0, lambda c: -lam(1.0 - c), c0=0.6)
    np.testing.assert_allclose(b.deposit, 1.0 - a.deposit, atol=1e-6)


def test_callable_lambda():
    a = solve(189.0, 0.21)
    b = solve(189.0, lambda c: np.full_like(c, 0.21))
    np.testing.assert_allclose(b.deposit, a.deposit, atol=1e-12)
    # §4c asymmetry: stronger segregation when heavy are the minority (c large)
    c = solve(146.0, lambda c: 0.19 + 0.09 * c, c0=0.5)
    assert abs(c.deposit_mean() - 0.5) < 1e-12
    lo, hi = solve(146.0, 0.19), solve(146.0, 0.28)
    assert lo.deposit.min() > c.deposit.min() > hi.deposit.min()


def test_grid_convergence_is_second_order():
    """Refine x and z together by 2: the observed order (differences of
    successive grids at common step ends, 0.02 < x < 0.99) is 2 -- the
    SDIRK2 march and the centred/fitted fluxes.  (Right at the inlet the
    deposit has a sqrt(x) boundary-layer start that a fixed z grid resolves
    only at first order, hence x > 0.02.)"""
    sols = [solve(50.0, 0.3, nz=32 * 2 ** i, dmax=10.0, xs=x_steps(40 * 2 ** i, n_inlet=0))
            for i in range(4)]
    x0, _ = _step_ends(sols[0])
    deps = []
    for s in sols:
        x, d = _step_ends(s)
        idx = np.searchsorted(x, x0)
        np.testing.assert_allclose(x[idx], x0, rtol=0, atol=1e-14)
        deps.append(d[idx])
    k = (x0 > 0.02) & (x0 <= 0.99)
    e = [np.abs(deps[i] - deps[i + 1])[k].max() for i in range(3)]
    orders = np.log2(np.array(e[:-1]) / np.array(e[1:]))
    assert np.all(orders > 1.8), orders
    assert e[-1] < 5e-4


def test_default_grid_accuracy_figure10_case():
    """Defaults against a 3x finer grid in z and ~15x finer steps in x (itself
    converged to ~2e-4): the deposit is within 2e-3 everywhere on
    0 <= x <= 0.99 (measured 1.2e-3), including the inlet, where it starts
    with a sqrt(x) boundary layer resolved by the graded bottom cells."""
    ref = solve(189.0, 0.21, nx=160, nz=512, dmax=2e-5)
    sol = solve(189.0, 0.21)
    k = sol.x <= 0.99
    err = np.abs(sol.deposit - ref.deposit_at(sol.x))
    assert err[k].max() < 2e-3, err[k].max()


@pytest.mark.parametrize("pe", [50.0, 189.0, pytest.param(500.0, marks=pytest.mark.slow)])
def test_default_accuracy_sweep(pe):
    """Defaults (nz, dmax from default_resolution) against a solve on twice
    the cells with 4x tighter x steps and a 2x denser step schedule, for
    Lambda = 0.05 ... 2 at Pe = 50, 189, 500: the deposit differs by less
    than 1.5e-3 everywhere on 0 <= x <= 0.99.  The scheme is second order
    (test below), so the default's own error is ~ 4/3 of that difference:
    < 2e-3, the accuracy spec.  (Against solutions on 1280-1536 cells the
    measured default errors are 1.0e-4 ... 1.4e-3, docs/model.md.)"""
    for lam in (0.05, 0.21, 0.5, 2.0):
        nz, dmax = default_resolution(pe, lam)
        sol = solve(pe, lam)
        assert sol.z.size == nz
        ref = solve(pe, lam, nz=2 * nz, dmax=dmax / 4, nx=80, max_refine=60000)
        k = sol.x <= 0.99
        err = np.abs(sol.deposit[k] - ref.deposit_at(sol.x[k])).max()
        assert err < 1.5e-3, (pe, lam, err)


@pytest.mark.slow
@pytest.mark.parametrize("c0", [0.2, 0.8])
def test_default_accuracy_other_inlet_concentrations(c0):
    """As above for c0 = 0.2, 0.8 (Figure 12), where the front meets the
    bottom earlier or later (x ~ 0.3 or 0.8 at strong segregation)."""
    for pe, lam in [(146.0, 0.23), (189.0, 1.0), (189.0, 2.0), (500.0, 0.5)]:
        nz, dmax = default_resolution(pe, lam)
        sol = solve(pe, lam, c0=c0)
        ref = solve(pe, lam, c0=c0, nz=2 * nz, dmax=dmax / 4, nx=80, max_refine=60000)
        k = sol.x <= 0.99
        err = np.abs(sol.deposit[k] - ref.deposit_at(sol.x[k])).max()
        assert err < 1.5e-3, (pe, lam, c0, err)


def test_default_resolution_rule():
    # the paper's Figure 10 cases get a coarse grid (a few ms); sharper
    # problems get more cells, never fewer than DEFAULT_NZ
    for pe, lam in [(189.0, 0.21), (189.0, 0.12), (192.0, 0.04), (187.5, 0.188)]:
        assert DEFAULT_NZ <= default_resolution(pe, lam)[0] <= 80
    assert default_resolution(500.0, 0.5)[0] > default_resolution(189.0, 0.5)[0] > DEFAULT_NZ
    assert default_resolution(500.0, 2.0)[0] > default_resolution(500.0, 0.5)[0]
    assert default_resolution(10.0, 0.0)[0] == DEFAULT_NZ
    assert default_resolution(2e4, 1.0)[0] == 1024      # extrapolation is capped
    # a callable Lambda(c) counts with its largest |value|
    assert default_resolution(500.0, lambda c: 0.2 + 0.3 * c) == default_resolution(500.0, 0.5)


def test_figure11_trends():
    # larger Lambda: minimum upstream and deeper
    sols = [solve(189.0, lam) for lam in (0.1, 0.2, 0.4)]
    xmin = [s.x[np.argmin(s.deposit)] for s in sols]
    cmin = [s.deposit.min() for s in sols]
    assert xmin[0] > xmin[1] > xmin[2]
    assert cmin[0] > cmin[1] > cmin[2]
    # larger Pe: sharper transition (steeper maximum slope of the rise)
    slopes = []
    for pe in (60.0, 189.0, 500.0):
        s = solve(pe, 0.2)
        k = s.x < 0.99
        slopes.append(np.max(np.gradient(s.deposit[k], s.x[k])))
    assert slopes[0] < slopes[1] < slopes[2]


def test_plug_flow_reproduces_gray_thornton_shocks():
    """No-diffusion limit in a chute (u = const, w = 0, constant shear): with
    flux 2 Lam c (1-c) in 'time' x the upper shock (c0 | 1) descends at
    dz/dx = -2 Lam c0, the lower (0 | c0) rises at 2 Lam (1-c0); they meet
    at x = 1/(2 Lam), z = -c0, after which one stationary interface stays at
    z = -c0 (Gray & Thornton 2005)."""
    lam, c0, nz = 1.0, 0.3, 200
    sol = solve(2e4, lam, c0=c0, kinematics=plug_flow(), nx=400, nz=nz, z_cluster=0.0)
    dz = 1.0 / nz
    z = sol.z

    def crossing(col, level, upper):
        idx = np.nonzero(col > level)[0] if upper else np.nonzero(col < level)[0]
        j = idx.min() if upper else idx.max()   # first cell above/last below
        jj = j - 1 if upper else j + 1
        return np.interp(level, sorted([col[j], col[jj]]), [z[min(j, jj)], z[max(j, jj)]]) if col[j] != col[jj] else z[j]

    for xq in (0.1, 0.25, 0.4):
        col = sol.field_at([xq])[:, 0]
        zu = crossing(col, 0.5 * (1 + c0), upper=True)
        zl = crossing(col, 0.5 * c0, upper=False)
        assert zu == pytest.approx(-2 * lam * c0 * xq, abs=2 * dz)
        assert zl == pytest.approx(-1 + 2 * lam * (1 - c0) * xq, abs=2 * dz)
    # where they meet: the c0 plateau disappears
    plateau = np.array([np.any(np.abs(sol.c[:, i] - c0) < 0.02) for i in range(sol.x.size)])
    x_meet = sol.x[np.argmin(plateau)]
    assert x_meet == pytest.approx(1 / (2 * lam), abs=0.02)
    for xq in (0.6, 0.9):
        col = sol.field_at([xq])[:, 0]
        assert crossing(col, 0.5, upper=True) == pytest.approx(-c0, abs=2 * dz)
    # nothing leaves a chute: the flux int u c dz stays c0/2
    flux = (sol.c * np.diff(sol.zf)[:, None]).sum(axis=0) / 2
    np.testing.assert_allclose(flux, c0 / 2, atol=1e-10)


def test_measured_profile_reproduces_exponential():
    k = 2.3
    zs = np.linspace(-1.05, 0.0, 15)
    kin = measured(zs, np.exp(k * zs))
    a = solve(189.0, 0.21)
    b = solve(189.0, 0.21, kinematics=kin)
    assert abs(b.deposit_mean() - 0.5) < 1e-12
    kk = b.x <= 0.99
    assert np.abs(b.deposit[kk] - a.deposit_at(b.x[kk])).max() < 3e-3
    # noisy, slightly non-monotone samples still give a valid profile
    rng = np.random.default_rng(1)
    noisy = measured(zs, np.exp(k * zs) * (1 + 0.03 * rng.standard_normal(zs.size)))
    c = solve(189.0, 0.21, kinematics=noisy)
    assert abs(c.deposit_mean() - 0.5) < 1e-12
    kc = c.x <= 0.99
    assert np.abs(c.deposit[kc] - a.deposit_at(c.x[kc])).max() < 0.05


def test_kinematics_fields():
    kin = exponential(2.3)
    k = 2.3
    x = np.linspace(0, 0.9, 4)[:, None]
    z = np.linspace(-1, 0, 201)[None, :]
    h_paper = k ** 2 / (2 * (1 - np.exp(-k))) * (1 - x) * np.exp(k * z)
    np.testing.assert_allclose(kin.h(x, z), h_paper, rtol=1e-12)
    u_paper = k / (2 * (1 - np.exp(-k))) * (1 - x) * np.exp(k * z)
    np.testing.assert_allclose(kin.u(x, z), u_paper, rtol=1e-12)
    w_paper = (np.exp(k * z) - 1) / (2 * (1 - np.exp(-k)))
    np.testing.assert_allclose(kin.w(x, z) + 0 * x, w_paper + 0 * x, atol=1e-14)
    assert kin.w(0.3, -1.0) == pytest.approx(-0.5)
    for kn in (kin, measured(np.linspace(-1, 0, 11), np.exp(1.7 * np.linspace(-1, 0, 11)))):
        zz = np.linspace(-1, 0, 4001)
        # flux normalisation int u dz = a/2 and continuity du/dx + dw/dz = 0
        assert np.trapezoid(kn.u(0.2, zz), zz) == pytest.approx(0.4, rel=1e-6)
        dudx = kn.u(0.21, zz) - kn.u(0.2, zz)
        dwdz = np.gradient(kn.w(0.2, zz), zz) * 0.01
        np.testing.assert_allclose(dudx, -dwdz, atol=2e-5)
        assert kn.w(0.5, -1.0) == pytest.approx(-0.5) and kn.w(0.5, 0.0) == pytest.approx(0.0)
    pf = plug_flow(2.0)
    assert np.all(pf.w(0.3, z) == 0) and np.all(pf.h(0.3, z) == 2.0)


@pytest.mark.parametrize("kw, name", [
    (dict(pe=0.0), "pe"), (dict(pe=-3.0), "pe"), (dict(pe=float("nan")), "pe"),
    (dict(lam=float("nan")), "lam"), (dict(c0=1.2), "c0"), (dict(c0=-0.1), "c0"),
    (dict(nz=2), "nz"), (dict(nx=1), "nx"), (dict(kinematics="exp"), "kinematics"),
    (dict(lam=lambda c: np.nan * c), "lam"),
    (dict(c0=lambda z: 1.5 + 0 * z), "c0"), (dict(c0=lambda z: 0.5), "c0"),
])
def test_bad_input(kw, name):
    args = dict(pe=189.0, lam=0.21)
    args.update(kw)
    with pytest.raises(InputError, match=name):
        solve(**args)


@pytest.mark.parametrize("z, f", [
    ([-1, 0], [0.1, 1.0]), ([-1, -0.5, 0], [0.1, -0.2, 1.0]),
    ([-0.2, -0.1, 0], [0.5, 0.8, 1.0]), ([-1, -0.5, 0, 0.1], [0.1, 0.3, 1.0]),
])
def test_bad_measured_profile(z, f):
    with pytest.raises(InputError, match="measured"):
        measured(z, f)


def test_inlet_profile():
    """c(0, z) may be a profile (an inlet already partly segregated): a constant one is the
    scalar c0 bit for bit; any one is conserved in the deposit (its flux-weighted mean); light
    fed on top deposits further downstream than the same mean fed mixed."""
    flat = solve(189.0, 0.21, c0=0.4)
    same = solve(189.0, 0.21, c0=lambda z: np.full_like(z, 0.4))
    assert np.array_equal(flat.deposit, same.deposit) and same.c0 == pytest.approx(0.4, abs=1e-15)
    layered = solve(189.0, 0.21, c0=lambda z: 0.8 + 0.6 * z)        # 0.2 at the bed, 0.8 on top
    # the flux-weighted mean of the inlet: int u c dz / int u dz (eq. 3.1's u ~ exp(k z)), in
    # closed form, against the solver's cell sums (within the discretisation)
    k = layered.kinematics.params["k"]
    i1 = (1 - np.exp(-k)) / k
    iz = -1 / k ** 2 + np.exp(-k) * (1 / k + 1 / k ** 2)
    mean = 0.8 + 0.6 * iz / i1
    assert layered.c0 == pytest.approx(mean, rel=1e-3)
    assert abs(layered.deposit_mean() - layered.c0) < 1e-12
    mean = layered.c0
    mixed = solve(189.0, 0.21, c0=mean)
    x = np.linspace(0.05, 0.25, 5)                     # upstream the layered inlet drops its heavy first
    assert np.all(np.interp(x, layered.x, layered.deposit) < np.interp(x, mixed.x, mixed.deposit))
