"""Benchmark: model.solve against scipy.integrate.solve_ivp solutions of the same equations.

The obvious alternative (always run): **a scipy BDF march in x with a
dense Jacobian** -- the z discretisation (finite volumes on model.solve's own
clustered cells, central fluxes, the no-flux condition 4.3 at the surface and
the zero segregation + diffusion flux across the bottom half cell with
advective outflow, as in model.solve) as an ODE system in x, integrated from
x = 0 to 0.99 by ``solve_ivp(method="BDF", rtol=1e-6, atol=1e-9)`` without
``jac_sparsity`` (dense finite-difference Jacobian), on 200 cells.

Both are scored on the deposit c(x, -1) for 0 <= x <= 0.99 against a
converged reference: model.solve on 768 cells with 40x tighter x steps, itself
checked against an independent scipy solution (central fluxes, 800 cells,
banded Jacobian, rtol 1e-9); the printed ratio is the baseline's time over
model.solve's (best of repeated runs, both on one core: BLAS threads are set
to 1 before numpy loads, the model is single-threaded).  It also times the
whole processes ``heap-model predict`` and ``heap-model fit`` (fresh
interpreters, numba cache warm).

``--all`` adds the two older, slower alternatives (minutes):

1. *time-dependent method of lines* -- how the paper solves eq. 4.2: a 2D grid
   (x nodes clustered to the inlet as xi^2, second-order upwind d(u c)/dx),
   integrated in time with BDF and a sparse ``jac_sparsity`` until the deposit
   stops changing (to 1e-4 between t = T and 2T);
2. *x-marching method of lines with a tridiagonal jac_sparsity*,
   each refined until its error is no worse than model.solve's.

Run::

    python benchmarks/bench_model.py [--pe 189 --lambda 0.21] [--all [--budget 300]] [--markdown PATH]
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import scipy.sparse as sp
from scipy.integrate import solve_ivp

from heapseg.model import exponential, solve
from heapseg.model.solver import DEFAULT_Z_CLUSTER, z_faces

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _markdown import Report, add_option  # noqa: E402


# ---------------------------------------------------------------------------
# shared z discretisation (uniform finite volumes, vectorised over columns)

class _ZOperator:
    """Face fluxes of eq. 4.2 in z for columns c (..., nz) at a(x) = 1 - x."""

    def __init__(self, pe, lam, nz, k=2.3):
        kin = exponential(k)
        # the same cells as model.solve (clustered to both walls, graded
        # bottom zone): the baselines get the same spatial resolution
        d = kin.discretise(nz, z_faces(nz, DEFAULT_Z_CLUSTER))
        self.nz, self.pe, self.lam = nz, pe, lam
        self.dz = np.diff(d["zf"])             # cell widths
        self.dzc = d["dzc"]                    # centre-to-centre distances
        self.U = d["U"]                        # int over the cell of f/(2F)
        self.wf = d["Wf"]                      # w~ at faces (heap: -a' W = W)
        self.gc = d["Gc"]                      # g between neighbouring centres
        self.gb = d["gb"]                      # int of g over the bottom half cell

    def bottom(self, c0, a):
        """c(-1): zero seg + diffusion flux across the bottom half cell (4.3)."""
        e = self.pe * self.lam * a * self.gb
        t = np.exp(-e)
        return c0 * t / (c0 * t + 1.0 - c0)

    def divergence(self, c, a):
        """J_{j+1/2} - J_{j-1/2} for c (..., nz), a broadcastable to c[..., :1]."""
        cl, cr = c[..., :-1], c[..., 1:]
        beta = self.lam * a * self.gc
        J = np.empty(c.shape[:-1] + (self.nz + 1,))
        J[..., 1:-1] = (self.wf[1:-1] * 0.5 * (cl + cr)
                        + beta * 0.5 * (cl * (1.0 - cl) + cr * (1.0 - cr))
                        - (cr - cl) / (self.pe * self.dzc))
        J[..., 0] = self.wf[0] * self.bottom(c[..., 0], a[..., 0] if np.ndim(a) else a)
        J[..., -1] = 0.0
        return np.diff(J, axis=-1)


# ---------------------------------------------------------------------------
# 1. time-dependent method of lines (the straightforward alternative)

def _x_nodes(nx, x_end=0.99):
    xi = np.linspace(0.0, 1.0, nx + 1)
    return x_end * xi ** 2


def mol_time_dependent(pe, lam, c0=0.5, k=2.3, nz=64, nx=64, x_end=0.99,
                       rtol=1e-3, atol=1e-6, t_end=200.0, tol_steady=1e-4, t_max=2e5):
    """Time-step eq. 4.2 on an (nx, nz) grid to steady state with solve_ivp (BDF).

    Returns (x, deposit, t_final, n_rhs)."""
    op = _ZOperator(pe, lam, nz, k)
    x = _x_nodes(nx, x_end)
    a = (1.0 - x)[1:, None]                   # unknown nodes x_1 .. x_nx
    h1 = np.diff(x)                           # x_i - x_{i-1}
    # second-order upwind (3-point backward) weights for dF/dx at x_i, i >= 2;
    # first-order at x_1
    wi = np.zeros(nx)
    wm1 = np.zeros(nx)
    wm2 = np.zeros(nx)
    wi[0], wm1[0] = 1.0 / h1[0], -1.0 / h1[0]
    for i in range(1, nx):
        p, q = h1[i], h1[i - 1]
        wi[i] = (2 * p + q) / (p * (p + q))
        wm1[i] = -(p + q) / (p * q)
        wm2[i] = p / (q * (p + q))
    wi, wm1, wm2 = wi[:, None], wm1[:, None], wm2[:, None]
    F0 = c0 * np.ones(nz)                     # a(0) c at the inlet
    U = op.U

    def rhs(t, y):
        c = y.reshape(nx, nz)
        F = a * c
        dF = wi * F
        dF[0] += wm1[0] * F0
        dF[1:] += wm1[1:] * F[:-1]
        dF[1] += wm2[1] * F0
        dF[2:] += wm2[2:] * F[:-2]
        return (-(U * dF + op.divergence(c, a)) / op.dz).ravel()

    n = nx * nz
    idx = np.arange(n).reshape(nx, nz)
    pairs = [(idx, idx),                        # (row, column) blocks of the stencil
             (idx[:, 1:], idx[:, :-1]), (idx[:, :-1], idx[:, 1:]),   # z neighbours
             (idx[1:], idx[:-1]), (idx[2:], idx[:-2])]               # x_{i-1}, x_{i-2}
    rows = np.concatenate([r.ravel() for r, _ in pairs])
    cols = np.concatenate([c.ravel() for _, c in pairs])
    sparsity = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    y = np.full(n, c0)
    t0 = 0.0
    nfev = 0
    dep_prev = None
    T = t_end
    while True:
        sol = solve_ivp(rhs, (t0, T), y, method="BDF", jac_sparsity=sparsity,
                        rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(sol.message)
        nfev += sol.nfev
        y = sol.y[:, -1]
        dep = op.bottom(y.reshape(nx, nz)[:, 0], a[:, 0])
        if dep_prev is not None and np.max(np.abs(dep - dep_prev)) < tol_steady:
            break
        if T >= t_max:
            raise RuntimeError(f"no steady state by t = {T:g}")
        dep_prev = dep
        t0, T = T, 2.0 * T
    return np.r_[0.0, x[1:]], np.r_[c0, dep], T, nfev


# ---------------------------------------------------------------------------
# 2. x-marching method of lines (a stronger baseline)

def mol_x_march(pe, lam, c0=0.5, k=2.3, nz=100, x_end=0.99, rtol=1e-6, atol=1e-9):
    """d(a U c)/dx = -div J in z, integrated in x by solve_ivp (BDF)."""
    op = _ZOperator(pe, lam, nz, k)
    U = op.U

    def rhs(x, c):
        a = 1.0 - x
        # d(a U c)/dx = a U dc/dx - U c = -(J_{j+1/2} - J_{j-1/2})
        return (U * c - op.divergence(c, a)) / (a * U)

    sparsity = sp.diags([1.0, 1.0, 1.0], [-1, 0, 1], shape=(nz, nz))
    xs = np.r_[0.0, np.geomspace(1e-6, 0.01, 100)[:-1], np.linspace(0.01, x_end, 500)]
    sol = solve_ivp(rhs, (0.0, x_end), np.full(nz, c0), method="BDF", t_eval=xs,
                    jac_sparsity=sparsity, rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(sol.message)
    dep = op.bottom(sol.y[0], 1.0 - xs)
    dep[0] = c0
    return xs, dep


def bdf_x_march_dense(pe, lam, c0=0.5, k=2.3, nz=200, x_end=0.99, rtol=1e-6, atol=1e-9,
                      sparse=False):
    """The obvious alternative: the z discretisation as an ODE in x, solve_ivp BDF,
    dense finite-difference Jacobian (``sparse=True``: tridiagonal jac_sparsity)."""
    op = _ZOperator(pe, lam, nz, k)
    U = op.U

    def rhs(x, c):
        a = 1.0 - x
        return (U * c - op.divergence(c, a)) / (a * U)

    kw = {"jac_sparsity": sp.diags([1.0, 1.0, 1.0], [-1, 0, 1], shape=(nz, nz))} if sparse else {}
    xs = np.r_[0.0, np.geomspace(1e-6, 0.01, 100)[:-1], np.linspace(0.01, x_end, 500)]
    sol = solve_ivp(rhs, (0.0, x_end), np.full(nz, c0), method="BDF", t_eval=xs,
                    rtol=rtol, atol=atol, **kw)
    if not sol.success:
        raise RuntimeError(sol.message)
    dep = op.bottom(sol.y[0], 1.0 - xs)
    dep[0] = c0
    return xs, dep


# ---------------------------------------------------------------------------

def _timeit(fn, repeat):
    """Best CPU time (process_time) of ``repeat`` runs: single-threaded code on a
    shared machine -- wall time would charge other jobs' load to whichever run is
    longer.  The wall time of the same runs is kept in _timeit.wall."""
    best = np.inf
    wall = np.inf
    out = None
    for _ in range(repeat):
        t, w = time.process_time(), time.perf_counter()
        out = fn()
        best = min(best, time.process_time() - t)
        wall = min(wall, time.perf_counter() - w)
    _timeit.wall = wall
    return best, out


def _size(g):
    return float(np.prod(g))


def _matched(label, grids, run, err, t_model, e_model, budget):
    """Refine through ``grids`` until err <= e_model, or until the next grid
    would take the runs past ``budget`` seconds (its time extrapolated as
    size^1.5).  Returns (time, error, grid) of the last grid run."""
    best = None
    spent = 0.0
    for i, g in enumerate(grids):
        try:
            t, (x, d, *_) = _timeit(lambda: run(g), 1)
            if t < 0.5:                       # short runs: best of 3
                t = min(t, _timeit(lambda: run(g), 2)[0])
        except RuntimeError as exc:
            print(f"  {label} {g}: failed ({exc})")
            continue
        spent += t
        e = err(x, d)
        print(f"  {label} {g}: {t * 1e3:9.1f} ms   max error {e:.2e}   ({t / t_model:8.1f}x model.solve)",
              flush=True)
        best = (t, e, g)
        if e <= e_model:
            break
        if i + 1 < len(grids):
            t_next = t * (_size(grids[i + 1]) / _size(g)) ** 1.5
            if spent + t_next > budget:
                print(f"  (next grid {grids[i + 1]} would take ~{t_next:.0f} s: over the {budget:g} s budget)")
                break
    return best


def _reference(pe, lam):
    """Converged deposit: model.solve on 768 cells, 40x tighter x steps."""
    from heapseg.model.solver import default_resolution

    _, dmax = default_resolution(pe, lam)
    return solve(pe, lam, nx=160, nz=768, dmax=dmax / 40, max_refine=200000)


def _process_times(repeat=3):
    """Wall time of whole `heap-model predict` and `heap-model fit` processes."""
    exe = [sys.executable, "-m", "heapseg.model"]
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # a measured-looking deposit: the model's Figure 10 case, 50 bins, noise 0.03
        sol = solve(189.0, 0.21)
        rng = np.random.default_rng(0)
        x = (np.arange(50) + 0.5) / 50
        c = np.clip(sol.deposit_at(x) + 0.03 * rng.standard_normal(50), 0, 1)
        dep = tmp / "deposit.csv"
        dep.write_text("x_norm,c_light,stderr\n" + "".join(f"{a:.6g},{b:.6g},0.03\n" for a, b in zip(x, c)))
        cmds = {"predict": exe + ["predict", "--pe", "189", "--lambda", "0.21", "--out", str(tmp / "p")],
                "fit": exe + ["fit", "--deposit", str(dep), "--out", str(tmp / "f")]}
        for name, cmd in cmds.items():
            subprocess.run(cmd, check=True, capture_output=True)       # warm the numba cache
            best, best_cpu = np.inf, np.inf
            for _ in range(repeat):
                r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                t = time.perf_counter()
                subprocess.run(cmd, check=True, capture_output=True)
                best = min(best, time.perf_counter() - t)
                r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                best_cpu = min(best_cpu, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
            out[name] = best
            out[name + "_cpu"] = best_cpu
        fit = json.loads((tmp / "f" / "fit.json").read_text())
    return out, fit


def run_case(pe, lam, budget, all_baselines=False, repeat=10):
    t0 = time.perf_counter()
    ref = _reference(pe, lam)
    t_ref = time.perf_counter() - t0

    def err(x, d):
        k = x <= 0.99
        return float(np.max(np.abs(d[k] - ref.deposit_at(x[k]))))

    # independent check of the reference: scipy, central fluxes, 800 cells, banded Jacobian
    xc, dc = bdf_x_march_dense(pe, lam, nz=800, rtol=1e-9, atol=1e-12, sparse=True)
    e_check = err(xc, dc)
    print(f"\nPe = {pe:g}, Lambda = {lam:g}; deposit error on 0 <= x <= 0.99 against the converged reference "
          f"(model.solve, {ref.z.size} cells, {ref.x.size} stations, {t_ref:.1f} s; an independent scipy "
          f"solution on 800 cells differs from it by {e_check:.1e})")

    solve(pe, lam)  # compile (cached on disk after the first run)
    t_model, s = _timeit(lambda: solve(pe, lam), repeat * 3)
    w_model = _timeit.wall
    e_model = err(s.x, s.deposit)
    print("times: best CPU time of repeated runs (wall time of the best run in brackets), one core")
    print(f"model.solve (defaults, nz={s.z.size}, {s.x.size} stations): {t_model * 1e3:8.2f} ms "
          f"({w_model * 1e3:.2f})   "
          f"max error {e_model:.2e}   mass balance error {abs(s.deposit_mean() - 0.5):.1e}")
    t_bdf, (x, d) = _timeit(lambda: bdf_x_march_dense(pe, lam, nz=200), max(3, repeat // 2))
    e_bdf = err(x, d)
    print(f"scipy BDF march in x, dense Jacobian, 200 cells, rtol 1e-6: {t_bdf * 1e3:8.1f} ms "
          f"({_timeit.wall * 1e3:.1f})   "
          f"max error {e_bdf:.2e}")
    tag = "equal or better accuracy" if e_model <= e_bdf else "model LESS accurate"
    print(f"speed-up model.solve vs scipy BDF march: {t_bdf / t_model:6.1f}x   [{tag}: "
          f"{e_model:.1e} vs {e_bdf:.1e}]", flush=True)
    out = {"ratio": t_bdf / t_model, "e_model": e_model, "e_bdf": e_bdf,
           "rows": [[f"{pe:g}", f"{lam:g}", f"model.solve (defaults, {s.z.size} cells)", f"{t_model * 1e3:.2f}",
                     f"{e_model:.1e}", "1.0x"],
                    [f"{pe:g}", f"{lam:g}", "scipy BDF march in x, dense Jacobian, 200 cells", f"{t_bdf * 1e3:.1f}",
                     f"{e_bdf:.1e}", f"{t_bdf / t_model:.1f}x"]]}
    if not all_baselines:
        return out
    print("1. time-dependent method of lines (2D grid, solve_ivp BDF to steady state):")
    grids = [(512, 160), (768, 192), (1024, 224)]
    td = _matched("nx, nz =", grids, lambda g: mol_time_dependent(pe, lam, nx=g[0], nz=g[1]),
                  err, t_model, e_model, budget)
    print("2. x-marching method of lines (solve_ivp BDF in x, tridiagonal jac_sparsity):")
    xm = _matched("nz =", [64, 96, 128, 160, 192, 256, 320, 384, 512, 640, 768, 1024],
                  lambda g: mol_x_march(pe, lam, nz=g),
                  err, t_model, e_model, budget)
    for name, r in (("time-dependent MOL", td), ("x-marching MOL (sparse)", xm)):
        if r is None:
            print(f"{name}: no successful run")
            continue
        t, e, g = r
        ok = e <= e_model
        tag = "matched accuracy" if ok else f"NOT matched ({e:.1e} > {e_model:.1e}): ratio is a lower bound"
        print(f"speed-up model.solve vs {name} ({g}): {t / t_model:8.1f}x   [{tag}]")
        out[name] = t / t_model
        out["rows"].append([f"{pe:g}", f"{lam:g}", f"{name} {g}", f"{t * 1e3:.1f}", f"{e:.1e}",
                            f"{t / t_model:.1f}x" + ("" if ok else " (lower bound)")])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pe", type=float, action="append", help="Pe (repeat with --lambda for more cases)")
    ap.add_argument("--lambda", dest="lam", type=float, action="append")
    ap.add_argument("--all", action="store_true", help="also the two older, slower baselines (minutes)")
    ap.add_argument("--budget", type=float, default=300.0,
                    help="with --all: seconds of runs per baseline and case before it stops refining")
    ap.add_argument("--no-process", action="store_true", help="skip the heap-model process timings")
    add_option(ap)
    args = ap.parse_args(argv)
    cases = list(zip(args.pe, args.lam)) if args.pe else [(189.0, 0.21)]
    rep = Report("bench_model.py", "model.solve against scipy solutions of the same equations",
                 "Deposit error on 0 <= x <= 0.99 against a converged reference; best CPU time of repeated "
                 "runs, one core.")
    rows = []
    for pe, lam in cases:
        rows += run_case(pe, lam, args.budget, all_baselines=args.all)["rows"]
    rep.table(["Pe", "Λ", "method", "CPU ms", "max deposit error", "time / model.solve"], rows)
    if not args.no_process:
        t, fit = _process_times()
        print(f"\nwhole process (fresh interpreter, warm numba cache, best of 3; wall, CPU in brackets): "
              f"heap-model predict {t['predict']:.2f} s ({t['predict_cpu']:.2f}), "
              f"heap-model fit {t['fit']:.2f} s ({t['fit_cpu']:.2f}) "
              f"(fit: Lambda {fit['lambda']:.3g}, Pe {fit['pe']:.3g}, {fit['nfev']} optimizer evaluations)")
        rep.table(["whole process", "wall s", "CPU s"],
                  [["heap-model predict (Pe 189, Λ 0.21)", f"{t['predict']:.2f}", f"{t['predict_cpu']:.2f}"],
                   ["heap-model fit (50 bins)", f"{t['fit']:.2f}", f"{t['fit_cpu']:.2f}"]],
                  caption="Whole processes (fresh interpreter, warm numba cache, best of 3):")
    rep.write(args.markdown)


if __name__ == "__main__":
    main()
