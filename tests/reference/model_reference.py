"""An independent oracle for the bounded-heap model (paper eq. 4.2), for the tests only.

Written from the equations in ``/work/shared/physics.md`` (paper §3-4), not from
``model/solver.py``, and deliberately discretised differently:

* **vertex-centred** finite volumes on a **uniform** z grid: nodes z_i = -1 + i dz,
  i = 0..N, including both boundaries, each node owning the dual cell
  [z_{i-1/2}, z_{i+1/2}] (half cells at the ends); the deposit is the value at
  the bottom **node** (model.solve uses cell averages on clustered cells and a
  half-cell logit formula for the boundary value);
* plain **central** face fluxes (no upwind/hybrid blending);
* the boundary conditions (4.3) enter as natural boundary fluxes: at z = 0 the
  total flux is zero; at z = -1 segregation and diffusion cancel, so only the
  advective flux w(-1) c(-1) = -c(-1)/2 crosses;
* the march in x is a **method of lines** integrated by ``scipy.integrate.solve_ivp``
  (BDF, tight tolerances) in s = -ln(1 - x), where the heap's u = (1 - x) f/(2F)
  makes the system autonomous except for the shear h = (1 - x) g(z) (model.solve
  uses its own two-stage SDIRK with Newton steps).

Steady, conservative form of eq. 4.2 (scaled variables, eq. 4.1)::

    d(u c)/dx + d/dz [ w c + Lam h c (1 - c) - (1/Pe) dc/dz ] = S(x, z)

with u = a(x) phi(z), phi = f/(2F), F = int_{-1}^0 f, w = -a'(x) W(z),
W(z) = int_0^z phi, h = a(x) f'(z)/(2F); heap: a = 1 - x, chute: a = 1 (w = 0).
For the exponential profile f = e^{kz} these are the paper's
u = k (1 - x) e^{kz} / (2 (1 - e^{-k})), w = (e^{kz} - 1) / (2 (1 - e^{-k})),
h = k^2 (1 - x) e^{kz} / (2 (1 - e^{-k})).  The optional source S (and an inlet
profile c(0, z) instead of a constant c0) exist for manufactured-solution tests.

Discretely, for node i with dual-cell weight V_i = int_cell phi dz (exact):

    a V_i dc_i/dx + a' V_i c_i + (G_{i+1/2} - G_{i-1/2}) = int_cell S dz,

and continuity makes the face advective speeds exactly w_{i+1/2} = -a' W(z_{i+1/2}).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.integrate import solve_ivp
from scipy.sparse import diags

__all__ = ["RefSolution", "heap_reference", "chute_reference", "richardson",
           "exponential_profile", "plug_profile"]


@dataclass(frozen=True)
class Profile:
    """Velocity shape f(z) with its integral P(z) = int_{-1}^z f and derivative f'(z)."""

    f: Callable
    P: Callable
    df: Callable


def exponential_profile(k: float = 2.3) -> Profile:
    """u/u_s = e^{kz} (paper eq. 3.1)."""
    return Profile(f=lambda z: np.exp(k * z),
                   P=lambda z: (np.exp(k * z) - math.exp(-k)) / k,
                   df=lambda z: k * np.exp(k * z))


def plug_profile() -> Profile:
    """Uniform velocity (a chute); the shear is given separately."""
    return Profile(f=lambda z: np.ones_like(z), P=lambda z: z + 1.0, df=lambda z: np.zeros_like(z))


@dataclass(frozen=True)
class RefSolution:
    x: np.ndarray         # stations x/L
    z: np.ndarray         # nodes z/delta, -1 ... 0
    c: np.ndarray         # (nz + 1, nx) node values
    deposit: np.ndarray   # c at the bottom node, z = -1
    flux_in_layer: np.ndarray  # a(x) sum V_i c_i = int u c dz (for the mass balance)

    def deposit_at(self, x):
        return np.interp(np.asarray(x, float), self.x, self.deposit)


def _march(pe, lam, n, profile, heap, shear, c_in, x_out, source, rtol, atol, c0_scalar):
    """Method of lines in x for N = n intervals (n + 1 nodes)."""
    z = np.linspace(-1.0, 0.0, n + 1)
    dz = 1.0 / n
    zf = np.r_[-1.0, 0.5 * (z[1:] + z[:-1]), 0.0]       # dual-cell faces (n + 2)
    F = float(profile.P(np.array(0.0)))
    if heap:
        Wf = (profile.P(zf) - F) / (2.0 * F)            # W at faces; W(-1) = -1/2, W(0) = 0
        Wf[-1] = 0.0
        V = np.diff(Wf)                                 # int_cell f/(2F)
        gface = profile.df(zf[1:-1]) / (2.0 * F)        # h = a g at interior faces
    else:
        Wf = np.zeros_like(zf)
        V = 0.5 * np.diff(zf)                           # u = 1/2
        gface = np.full(n, float(shear))
    wface_int = Wf[1:-1]                                # w = -a' W = W on the heap, 0 on a chute

    def a_of(x):
        return 1.0 - x if heap else 1.0

    # the state is marched in t = s = -ln(1 - x) on the heap (a dc/dx = dc/ds), t = x on a chute
    def x_of(t):
        return -math.expm1(-t) if heap else t

    lam_f = lam if callable(lam) else (lambda c, _l=float(lam): _l + 0.0 * c)

    def rhs(t, c):
        x = x_of(t)
        a = a_of(x)
        cf = 0.5 * (c[1:] + c[:-1])                     # central face values
        G = (wface_int * cf + lam_f(cf) * a * gface * cf * (1.0 - cf)
             - (c[1:] - c[:-1]) / (pe * dz))
        Gfull = np.empty(n + 2)
        Gfull[1:-1] = G
        Gfull[0] = Wf[0] * c[0] if heap else 0.0         # only advection leaves through the bottom
        Gfull[-1] = 0.0                                 # nothing crosses the surface
        div = np.diff(Gfull)
        # heap: a V dc/dx = V c - div + S;  d/ds = a d/dx.  chute: V dc/dx = -div + S
        r = (V * c if heap else 0.0) - div
        if source is not None:
            r = r + source(x, zf)                       # int_cell S dz (callable on faces)
        return r / V

    # tridiagonal Jacobian sparsity
    sparsity = diags([np.ones(n), np.ones(n + 1), np.ones(n)], [-1, 0, 1]).tocsc()
    t_out = -np.log1p(-x_out) if heap else x_out
    y0 = c_in(z) if callable(c_in) else np.full(n + 1, float(c_in))
    sol = solve_ivp(rhs, (0.0, float(t_out[-1])), y0, method="BDF", t_eval=t_out,
                    jac_sparsity=sparsity, rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"reference march failed: {sol.message}")
    c = sol.y
    a = np.array([a_of(x) for x in x_out])
    flux = a * (V[:, None] * c).sum(axis=0)
    return RefSolution(x=np.asarray(x_out, float), z=z, c=c, deposit=c[0].copy(), flux_in_layer=flux)


def heap_reference(pe, lam, c0=0.5, *, n=400, k=2.3, profile=None, x_out=None, source=None,
                   rtol=1e-9, atol=1e-11) -> RefSolution:
    """Bounded heap (a = 1 - x) on n uniform intervals; stations ``x_out`` (default to 0.99)."""
    if x_out is None:
        x_out = np.r_[0.0, np.geomspace(1e-3, 0.99, 300)]
    return _march(pe, lam, n, profile or exponential_profile(k), True, None, c0,
                  np.asarray(x_out, float), source, rtol, atol, c0)


def chute_reference(pe, lam, c_in=0.5, *, shear=1.0, n=400, x_out=None, source=None,
                    rtol=1e-9, atol=1e-11) -> RefSolution:
    """Chute plug flow (u = 1/2, w = 0, h = shear) from an inlet value or profile ``c_in(z)``."""
    if x_out is None:
        x_out = np.linspace(0.0, 1.0, 201)
    return _march(pe, lam, n, plug_profile(), False, shear, c_in, np.asarray(x_out, float),
                  source, rtol, atol, c_in)


def richardson(coarse: np.ndarray, fine: np.ndarray, order: float = 2.0):
    """Extrapolated values and the fine solution's error estimate (grid ratio 2)."""
    f = 2.0 ** order
    extrap = fine + (fine - coarse) / (f - 1.0)
    return extrap, np.abs(fine - extrap)
