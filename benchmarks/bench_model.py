"""Benchmark: model.solve against a straightforward method-of-lines solution.

The alternative is what one would write first: the same conservative
finite-volume semi-discretisation of eq. 4.2 in z (central fluxes, uniform
cells, the no-flux condition 4.3 at both walls, advective outflow at the
bottom) handed to ``scipy.integrate.solve_ivp`` (BDF with a tridiagonal
Jacobian sparsity pattern) as an ODE in x from x = 0 to x = 0.99.

Both are scored on the deposit c(x, -1) for 0 <= x <= 0.99 against a
grid-converged model.solve reference.  The MOL grid is refined until its
error is no worse than model.solve's at defaults ("matched accuracy"), and
the wall times of the two are compared.  Run::

    python benchmarks/bench_model.py [--pe 189 --lambda 0.21]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.sparse import diags

from model import exponential, solve


def mol_solve(pe, lam, c0=0.5, k=2.3, nz=100, x_end=0.99, rtol=1e-6, atol=1e-9):
    """Method of lines: d(a U c)/dx = -div J in z, integrated by solve_ivp (BDF)."""
    kin = exponential(k)
    zf = np.linspace(-1.0, 0.0, nz + 1)
    z = 0.5 * (zf[1:] + zf[:-1])
    dz = 1.0 / nz
    Wf = kin.W(zf)
    Wf[-1] = 0.0
    U = np.diff(Wf)                      # int over cell of f/(2F)
    wf = Wf.copy()                       # w~ at faces (heap: -a' W = W)
    gfi = kin.shear_shape(zf[1:-1])      # g at interior faces
    gb = float(kin.shear_shape(-1.0))
    D = 1.0 / pe

    def bottom_value(c0_, a):
        # zero seg + diffusion flux across the bottom half cell (first order)
        return c0_ - 0.5 * dz * pe * lam * a * gb * c0_ * (1.0 - c0_)

    def rhs(x, c):
        a = 1.0 - x
        cm = 0.5 * (c[1:] + c[:-1])
        J = np.empty(nz + 1)
        J[1:-1] = wf[1:-1] * cm + lam * a * gfi * cm * (1.0 - cm) - D * np.diff(c) / dz
        J[0] = wf[0] * bottom_value(c[0], a)
        J[-1] = 0.0
        # d(a U c)/dx = a U dc/dx - U c = -(J_{j+1/2} - J_{j-1/2})
        return (U * c - np.diff(J)) / (a * U)

    sparsity = diags([1.0, 1.0, 1.0], [-1, 0, 1], shape=(nz, nz))
    xs = np.linspace(0.0, x_end, 400)
    sol = solve_ivp(rhs, (0.0, x_end), np.full(nz, c0), method="BDF", t_eval=xs,
                    jac_sparsity=sparsity, rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(sol.message)
    dep = np.array([bottom_value(sol.y[0, i], 1.0 - xs[i]) for i in range(xs.size)])
    return xs, dep


def _timeit(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def run_case(pe, lam):
    ref = solve(pe, lam, nx=640, nz=768, dmax=1e-5, max_refine=40000)

    def err(x, d):
        k = x <= 0.99
        return float(np.max(np.abs(d[k] - ref.deposit_at(x[k]))))

    solve(pe, lam)  # compile (cached on disk after the first run)
    t_model, s = _timeit(lambda: solve(pe, lam), 20)
    e_model = err(s.x, s.deposit)
    print(f"\nPe = {pe:g}, Lambda = {lam:g}; deposit error on 0 <= x <= 0.99 vs converged reference")
    print(f"model.solve (defaults, nz={s.z.size}, {s.x.size} stations): {t_model * 1e3:8.2f} ms   "
          f"max error {e_model:.2e}   mass balance error {abs(s.deposit_mean() - 0.5):.1e}")
    t_mol = e_mol = None
    for nz in (50, 100, 200, 400, 800):
        try:
            t, (x, d) = _timeit(lambda: mol_solve(pe, lam, nz=nz), 1)
        except RuntimeError as exc:
            print(f"solve_ivp BDF method of lines, nz={nz:4d}: failed ({exc})")
            continue
        e = err(x, d)
        print(f"solve_ivp BDF method of lines, nz={nz:4d}:        {t * 1e3:8.1f} ms   max error {e:.2e}"
              f"   ({t / t_model:.1f}x model.solve's time)")
        t_mol, e_mol = t, e
        if e <= e_model:
            break
    matched = "matched" if e_mol <= e_model else "NOT matched (finest MOL grid still less accurate)"
    print(f"accuracy {matched}: model {e_model:.2e} vs MOL {e_mol:.2e}")
    print(f"speed-up model.solve / solve_ivp: {t_mol / t_model:.1f}x")
    return t_mol / t_model


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pe", type=float, action="append", help="Pe (repeat with --lambda for more cases)")
    ap.add_argument("--lambda", dest="lam", type=float, action="append")
    args = ap.parse_args(argv)
    cases = list(zip(args.pe, args.lam)) if args.pe else [(189.0, 0.21), (500.0, 0.2)]
    for pe, lam in cases:
        run_case(pe, lam)


if __name__ == "__main__":
    main()
