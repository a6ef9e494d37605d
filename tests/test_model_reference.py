"""``model.solve`` against solutions it did not compute (issue 17).

Three layers, none of which uses ``model.solve`` for its truth:

1. the independent oracle ``tests/reference/model_reference.py`` (vertex-centred
   method of lines on uniform z nodes, central fluxes, natural boundary fluxes,
   ``solve_ivp`` BDF in x -- written from the equations, not from model/solver.py)
   is itself checked against an analytic solution of its diffusion term (a step
   inlet in plug flow with Lambda = 0: the cosine series of the heat equation with
   no-flux walls), against a manufactured solution of the full heap operator
   (source term derived by hand), and for its own mass balance;
2. ``model.solve`` is checked against an analytic solution that exercises its
   diffusion and segregation terms together: in plug flow the layer relaxes to the
   segregation-diffusion balance Lam h c (1 - c) = (1/Pe) dc/dz, a logistic profile
   of slope Pe Lam h (halving D doubles it);
3. ``model.solve`` is checked against the oracle on the heap (the Figure 10 and
   Figure 12 cases, strong segregation, a callable Lambda(c), a measured profile).

The oracle is run on 400 and 800 intervals and Richardson-extrapolated; its own error
estimate is asserted to be small against the tolerance, so a failure is the solver's.
"""

import functools
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from heapseg.model import measured, plug_flow, solve
from reference.model_reference import (Profile, chute_reference, exponential_profile,
                                       heap_reference, richardson)

# model.solve at its default resolution is 2.7-3.6e-4 from the oracle on the heap cases
# below (3.1e-4 with a callable Lambda); the bound leaves ~1.7x of that, with the oracle's
# own error (<= 1.1e-4, asserted below 1.5e-4 in every comparison).  (The solver's
# resolution spec, 2e-3 against a converged solve, is checked in test_model_solver.)
DEPOSIT_TOL = 6e-4
REF_TOL = 1.5e-4
X_OUT = np.r_[0.0, np.geomspace(1e-3, 0.99, 300)]
CMP = (X_OUT > 0.02) & (X_OUT <= 0.99)   # the deposit's sqrt(x) inlet start is excluded


@functools.lru_cache(maxsize=None)   # the Figure 10 case is used twice
def _oracle(pe, lam, c0=0.5, n=400, **kw):
    coarse = heap_reference(pe, lam, c0, n=n, x_out=X_OUT, **kw)
    fine = heap_reference(pe, lam, c0, n=2 * n, x_out=X_OUT, **kw)
    dep, err = richardson(coarse.deposit, fine.deposit)
    return dep, err, coarse, fine


# --------------------------------------------------------------------------------------
# 1. the oracle itself
# --------------------------------------------------------------------------------------

def test_oracle_diffusion_matches_the_heat_equation_series():
    """Plug flow, Lambda = 0, inlet c = 1 above z = -1/2 and 0 below: (1/2) dc/dx =
    (1/Pe) d2c/dz2 with dc/dz = 0 at both walls, so
    c = 1/2 - sum_m 2 sin(m pi/2)/(m pi) cos(m pi (z + 1)) exp(-2 (m pi)^2 x / Pe)."""
    pe = 20.0
    x_out = np.array([0.0, 0.05, 0.1, 0.3, 0.6, 1.0])

    def step(z):
        c = (z > -0.5).astype(float)
        c[np.isclose(z, -0.5)] = 0.5
        return c

    r = chute_reference(pe, 0.0, step, n=400, x_out=x_out)
    m = np.arange(1, 4001)[:, None]
    for j, xq in enumerate(x_out):
        if xq < 0.1:
            continue   # the discontinuity is smeared over a few nodes at first
        series = 0.5 - np.sum(2 * np.sin(m * np.pi / 2) / (m * np.pi) * np.cos(m * np.pi * (r.z + 1))
                              * np.exp(-2 * (m * np.pi) ** 2 * xq / pe), axis=0)
        assert np.abs(r.c[:, j] - series).max() < 5e-5, xq    # measured 4.2e-6 ... 2.7e-8
    # and D enters with the right factor: the same march at 2 Pe is far off
    r2 = chute_reference(2 * pe, 0.0, step, n=400, x_out=x_out)
    assert np.abs(r2.c[:, -1] - r.c[:, -1]).max() > 0.05


def _manufactured(pe, lam, k=2.3):
    """c = sigma(Phi), Phi = Pe Lam (1 - x) f/(2F) + b(x) + p(x) cos(pi z): dPhi/dz =
    Pe Lam h at z = 0 and -1, so the no-flux conditions (4.3) hold exactly; the source
    is S = d(u c)/dx + dJ/dz with J = w c + Lam h c (1 - c) - c_z / Pe."""
    prof = exponential_profile(k)
    F = float(prof.P(np.array(0.0)))

    def phi(z):
        return prof.f(z) / (2 * F)

    def b(x):
        return 0.4 - 1.2 * x

    def db(x):
        return -1.2

    def p(x):
        return 1.5 * np.sin(np.pi * x) + 0.5

    def dp(x):
        return 1.5 * np.pi * np.cos(np.pi * x)

    def Phi(x, z):
        return pe * lam * (1 - x) * phi(z) + b(x) + p(x) * np.cos(np.pi * z)

    def c_exact(x, z):
        return 1.0 / (1.0 + np.exp(-Phi(x, z)))

    def J(x, z):
        c = c_exact(x, z)
        w = (prof.P(z) - F) / (2 * F)
        h = (1 - x) * prof.df(z) / (2 * F)
        cz = c * (1 - c) * (pe * lam * (1 - x) * prof.df(z) / (2 * F) - np.pi * p(x) * np.sin(np.pi * z))
        return w * c + lam * h * c * (1 - c) - cz / pe

    def duc_dx(x, z):
        c = c_exact(x, z)
        phix = -pe * lam * phi(z) + db(x) + dp(x) * np.cos(np.pi * z)
        return -phi(z) * c + (1 - x) * phi(z) * c * (1 - c) * phix

    gx, gw = np.polynomial.legendre.leggauss(6)

    def source(x, zf):
        """int over each dual cell of S dz: exact for dJ/dz, Gauss-Legendre for d(uc)/dx."""
        lo, hi = zf[:-1], zf[1:]
        zq = 0.5 * (hi - lo)[:, None] * gx[None, :] + 0.5 * (hi + lo)[:, None]
        adv = 0.5 * (hi - lo) * (duc_dx(x, zq) * gw[None, :]).sum(axis=1)
        flux = J(x, hi) - J(x, lo)
        # the bottom boundary flux of the scheme is w(-1) c(-1): J(-1) equals it exactly
        return adv + flux

    return c_exact, source


def test_oracle_manufactured_solution_converges_at_second_order():
    pe, lam = 50.0, 0.3
    c_exact, source = _manufactured(pe, lam)
    x_out = np.array([0.0, 0.2, 0.5, 0.8, 0.95])
    errs = []
    for n in (100, 200, 400):
        z = np.linspace(-1, 0, n + 1)
        r = heap_reference(pe, lam, lambda zz: c_exact(0.0, zz), n=n, x_out=x_out, source=source)
        errs.append(np.abs(r.c - c_exact(x_out[None, :], z[:, None])).max())
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 1.7), (errs, orders)
    assert errs[-1] < 2e-5, errs      # measured 6.3e-6 at n = 400 (orders 2.00, 2.00)
    # the manufactured field is far from trivial: it spans 0.22 ... 1 at x = 0.5
    zz = np.linspace(-1, 0, 101)
    assert np.ptp(c_exact(0.5, zz)) > 0.7


def test_oracle_conserves_the_inflow():
    """Half the deposit integral plus the flux still in the layer is the inflow c0/2."""
    from scipy.integrate import cumulative_trapezoid

    x = np.r_[0.0, np.geomspace(1e-4, 0.99, 2000)]
    r = heap_reference(189.0, 0.21, 0.5, n=400, x_out=x)
    left = 0.5 * cumulative_trapezoid(r.deposit, r.x, initial=0.0)
    assert np.abs(left + r.flux_in_layer - 0.25).max() < 2e-5


# --------------------------------------------------------------------------------------
# 2. model.solve against an analytic balance of segregation and diffusion
# --------------------------------------------------------------------------------------

def _balance_profile(beta, c0, z):
    """Steady Lam h c (1 - c) = (1/Pe) c_z: c = 1/(1 + e^{-beta (z - z0)}), beta = Pe Lam h,
    with int_{-1}^0 c dz = c0 fixing z0 (a chute keeps its inflow)."""
    def mass(z0):
        return (np.logaddexp(0.0, -beta * z0) - np.logaddexp(0.0, beta * (-1.0 - z0))) / beta - c0

    z0 = brentq(mass, -5.0, 5.0, xtol=1e-14)
    return 1.0 / (1.0 + np.exp(-beta * (np.asarray(z) - z0)))


@pytest.mark.parametrize("pe, lam, shear, c0", [(10.0, 2.0, 1.0, 0.3), (4.0, 1.0, 2.0, 0.6)])
def test_solve_plug_flow_relaxes_to_the_segregation_diffusion_balance(pe, lam, shear, c0):
    sol = solve(pe, lam, c0=c0, kinematics=plug_flow(shear), nx=200, nz=320)
    exact = _balance_profile(pe * lam * shear, c0, sol.z)
    col = sol.c[:, -1]
    assert np.abs(col - exact).max() < 1.5e-4     # measured 6.4e-5, 1.2e-5
    # steady by x = 1 (the analytic profile is the x -> infinity state)
    assert np.abs(sol.field_at([0.9])[:, 0] - col).max() < 1e-3
    # the interface thickness is 1/(Pe Lam h): with D halved it would be half as thick
    wrong = _balance_profile(2 * pe * lam * shear, c0, sol.z)
    assert np.abs(col - wrong).max() > 0.05


# --------------------------------------------------------------------------------------
# 3. model.solve against the oracle on the heap
# --------------------------------------------------------------------------------------

CASES = [
    (189.0, 0.21, 0.5),   # Figure 10 top, glass-steel
    (189.0, 0.12, 0.5),   # Figure 10 middle, ceramic-steel
    (192.0, 0.04, 0.5),   # Figure 10 bottom, HD ceramic-steel
    (146.0, 0.23, 0.2),   # Figure 12 left
    (143.0, 0.23, 0.8),   # Figure 12 right
    (50.0, 1.0, 0.5),     # strong segregation, weak Pe
    (500.0, 0.5, 0.5),    # sharp front (704 cells by default)
]


@pytest.mark.parametrize("pe, lam, c0", CASES, ids=[f"Pe{p:g}-L{l:g}-c{c:g}" for p, l, c in CASES])
def test_solve_deposit_matches_the_oracle(pe, lam, c0):
    ref, ref_err, _, _ = _oracle(pe, lam, c0)
    assert ref_err[CMP].max() < REF_TOL
    sol = solve(pe, lam, c0=c0)
    err = np.abs(sol.deposit_at(X_OUT) - ref)[CMP]
    assert err.max() < DEPOSIT_TOL, (err.max(), X_OUT[CMP][np.argmax(err)])


def test_solve_field_matches_the_oracle_figure10_top():
    """The whole c(x, z), not only its bottom row: columns at x = 0.1 ... 0.8 within 1.5e-3
    (measured 0.3-0.85e-3 with the default 80 cells), at the solver's cell centres."""
    ref_dep, _, coarse, fine = _oracle(189.0, 0.21)
    sol = solve(189.0, 0.21)
    for xq in (0.1, 0.3, 0.5, 0.8):
        i = int(np.argmin(np.abs(X_OUT - xq)))
        ref_col, ref_col_err = richardson(coarse.c[:, i], fine.c[::2, i])
        assert ref_col_err.max() < REF_TOL
        # compared on the solver's own cells: the oracle's 400 intervals interpolate far more
        # finely than the solver's (clustered, 64-160) cells would
        col = sol.field_at([X_OUT[i]])[:, 0]
        ref_on_cells = np.interp(sol.z, coarse.z, ref_col)
        assert np.abs(col - ref_on_cells).max() < 1.5e-3, xq


def test_solve_callable_lambda_matches_the_oracle():
    """The §4c concentration-dependent S_D, Lambda(c) = 0.19 + 0.09 c."""
    lam = lambda c: 0.19 + 0.09 * c  # noqa: E731
    ref, ref_err, _, _ = _oracle(146.0, lam)
    assert ref_err[CMP].max() < REF_TOL
    sol = solve(146.0, lam)
    assert np.abs(sol.deposit_at(X_OUT) - ref)[CMP].max() < DEPOSIT_TOL


def test_solve_measured_profile_matches_the_oracle():
    """A non-exponential profile f = e^{2z} + (1 + z)/2 given to model.measured as 21
    samples (PCHIP-interpolated there, exact in the oracle): deposit within 1.5e-3
    (measured 9.7e-4); the exponential profile at the same Pe, Lambda is 0.2 away."""
    prof = Profile(f=lambda z: np.exp(2 * z) + 0.5 * (1 + z),
                   P=lambda z: (np.exp(2 * z) - math.exp(-2)) / 2 + 0.25 * (1 + z) ** 2,
                   df=lambda z: 2 * np.exp(2 * z) + 0.5 + 0 * z)
    ref, ref_err, _, _ = _oracle(189.0, 0.21, profile=prof)
    assert ref_err[CMP].max() < REF_TOL
    zs = np.linspace(-1, 0, 21)
    sol = solve(189.0, 0.21, kinematics=measured(zs, prof.f(zs)))
    assert np.abs(sol.deposit_at(X_OUT) - ref)[CMP].max() < 1.5e-3     # + the PCHIP of 21 samples
    assert np.abs(solve(189.0, 0.21).deposit_at(X_OUT) - ref)[CMP].max() > 0.1
