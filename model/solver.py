"""Steady solution of the advection-segregation-diffusion equation (paper eq. 4.2).

The steady equation in conservative form (div u = 0),

    d(u~ c)/dx + d/dz [ w~ c + Lam h c (1 - c) - (1/Pe) dc/dz ] = 0,

has no streamwise diffusion, so it is parabolic in x and is marched
downstream from the inlet c(0, z) = c0 -- no time stepping.

Discretisation
--------------
* z: ``nz`` finite-volume cells on [-1, 0] (by default chosen from Pe and
  Lambda, :func:`default_resolution`), clustered towards the bottom (where
  the deposit is read) and the top (``z_cluster``), with a graded bottom
  zone for the sqrt(x/Pe) inlet boundary layer (:func:`z_faces`).  Unknown per
  cell: the streamwise flux m_j = int_cell u~ c dz = a(x) U_j c_j.  Interior
  face fluxes use the secant speed of the nonlinear flux w c + Lam h c (1-c)
  with a smooth hybrid of central and upwind differencing (see
  :mod:`model._kernel`): monotone (no over/undershoot) where a front is not
  resolved, at any Pe; where it is resolved, a fourth-order correction
  (4-cell face values and gradients of the plain cell averages, the shear at
  the face point) makes the scheme fourth order in z (``order4``, default).
* Top (z = 0): w~ = 0 and the no-flux condition (4.3): nothing crosses.
* Bottom (z = -1): segregation and diffusion fluxes cancel (4.3); material
  leaves by advection only, flux w~(-1) c(-1) with w~(-1) = -1/2 on the heap.
  The boundary value c(-1), which is the deposit, follows from the zero
  flux across the bottom half cell: logit c(-1) = logit c_0 - Pe Lam int h dz.
* x: two-stage L-stable SDIRK (order 2), each stage a Newton iteration with
  a pentadiagonal (tridiagonal without ``order4``) banded solve.  The longest steps are uniform in a
  stretched s = -ln(1 - x), so the march runs right up to the wall where
  u~ -> 0 (Delta x ~ (1 - x) Delta s); within them the step adapts to an
  error indicator (stage value against the linear interpolant of the step's
  ends) and is shortened where the field would leave [0, 1].

Conservation (exact in the discrete sense)
------------------------------------------
The bookkeeping of m telescopes, so the flux at the last station plus all
that left through the bottom equals the inlet flux c0/2 to round-off.  The
solution therefore lists as stations every step end, every SDIRK stage
point, and finally x = 1, where the material still in the layer at the end
of the march (a(x_end) = 1e-8 of the inflow) is deposited with its
flux-weighted mean concentration.  ``Solution.weights`` are the matching
quadrature weights (sum 1) and ``Solution.deposit_mean()`` =
sum(weights * deposit) equals c0 to round-off (~1e-16).  The plain trapezoid
rule over the stations agrees with it to ~1e-6 at defaults.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Callable, Union

import numpy as np

from heapseg.errors import InputError, check_finite, check_fraction, check_positive

from . import _kernel
from .velocity import VelocityProfile, exponential

__all__ = ["Solution", "solve", "x_steps", "default_resolution", "DEFAULT_NX", "DEFAULT_NZ"]

DEFAULT_NX = 40      # longest march steps from x = 0 to 0.99 (adaptive steps are shorter)
DEFAULT_NZ = 64      # least finite-volume cells across the layer (see default_resolution)
NZ_AUTO_MAX = 1024   # most cells the automatic rule picks
NZ_MAX = 4096        # most cells accepted (the march reserves (2 nx + 40001) x nz floats: 1.3 GB at nx = 40)
NX_MAX = 5000        # most march steps accepted
N_BOTTOM_SPLIT = 4      # bottom cell 2^-4 of the regular one (inlet boundary layer of the deposit)
BOTTOM_GROWTH = 1.25    # geometric growth of the bottom-zone cells
DEFAULT_Z_CLUSTER = 0.5  # cells 3x finer at bottom and top than in the middle
DEFAULT_DMAX = 1.2e-4  # x-step error indicator bound for |Lam| <= 0.8 (stage vs interpolant, max over the column)
_N_LAM_TABLE = 513   # tabulation of a concentration-dependent Lambda(c)

LamLike = Union[float, Callable[[np.ndarray], np.ndarray]]


@dataclass(frozen=True)
class Solution:
    """Steady light-particle concentration in the flowing layer.

    Parameters
    ----------
    x : ndarray (nx,)
        Streamwise stations x/L, increasing from 0 to 1 (non-uniform).
    z : ndarray (nz,)
        Cell centres z/delta in (-1, 0), bottom first.
    zf : ndarray (nz + 1,)
        Cell faces (-1 ... 0); cells are clustered towards both ends.
    c : ndarray (nz, nx)
        Light concentration c_l(x, z) (cell averages).
    deposit : ndarray (nx,)
        Light concentration of the material leaving through the bottom,
        c_l(x, -1) -- the deposit profile the experiment measures.
    weights : ndarray (nx,)
        Quadrature weights of the discrete mass balance; sum(weights) = 1
        and sum(weights * deposit) = c0 (heap kinematics).
    pe : float
        Peclet number of eq. 4.2 (input of :func:`solve`).
    lam : float or callable
        Segregation number Lambda, or a callable of c (input of :func:`solve`).
    c0 : float
        Inlet light concentration.
    kinematics : VelocityProfile
        The velocity profile used (:mod:`heapseg.model.velocity`).
    newton_iterations : int
        Worst Newton iteration count of any stage.
    """

    x: np.ndarray
    z: np.ndarray
    c: np.ndarray
    deposit: np.ndarray
    weights: np.ndarray
    pe: float
    lam: LamLike
    c0: float
    kinematics: VelocityProfile = field(repr=False)
    newton_iterations: int = 0
    zf: np.ndarray | None = field(default=None, repr=False)

    def deposit_mean(self) -> float:
        """Discrete mass balance sum(weights * deposit); = c0 on the heap."""
        return float(np.dot(self.weights, self.deposit))

    def deposit_at(self, x) -> np.ndarray:
        """Deposit c_l(x, -1) linearly interpolated at stations ``x`` in [0, 1]."""
        return np.interp(np.asarray(x, float), self.x, self.deposit)

    def field_at(self, x) -> np.ndarray:
        """c(z) columns (nz, len(x)) linearly interpolated in x."""
        x = np.atleast_1d(np.asarray(x, float))
        out = np.empty((self.z.size, x.size))
        for i, zi in enumerate(self.z):
            out[i] = np.interp(x, self.x, self.c[i])
        return out


def x_steps(nx: int, heap: bool = True, x_hi: float = 0.99, a_end: float = 1e-8,
            stretch: float = 3.0, ds_tail: float = 1.0, n_inlet: int = 10) -> np.ndarray:
    """Step ends of the march in x (including 0).

    Heap: ``nx`` steps on [0, x_hi] uniform in a stretched
    s = -ln(1 - x): s_i = s_hi (e^{b i/nx} - 1)/(e^b - 1), b = ``stretch``
    (small steps at the inlet where the boundary layers form, Delta x ~ (1-x)
    Delta s near the wall), then steps of ``ds_tail`` in s until
    1 - x = ``a_end``; ``n_inlet`` halving steps are put before the first
    step for the sqrt(x) start of the deposit.  Chute: ``nx`` uniform steps on [0, 1].
    """
    if not heap:
        return np.linspace(0.0, 1.0, nx + 1)
    s_hi = -math.log(1.0 - x_hi)
    t = np.arange(nx + 1) / nx
    s = s_hi * np.expm1(stretch * t) / math.expm1(stretch)
    s_end = -math.log(a_end)
    ntail = max(1, int(math.ceil((s_end - s_hi) / ds_tail)))
    s = np.r_[s, np.linspace(s_hi, s_end, ntail + 1)[1:]]
    x = -np.expm1(-s)
    # the deposit starts with a sqrt(x) inlet layer: add geometrically
    # shrinking steps before the first one (x1/2, x1/4, ... x1/2^n_inlet)
    inlet = x[1] * 0.5 ** np.arange(n_inlet, 0, -1)
    return np.r_[0.0, inlet, x[1:]]


def z_faces(nz: int, cluster: float = 0.0, bottom_split: int = N_BOTTOM_SPLIT,
            growth: float = BOTTOM_GROWTH) -> np.ndarray:
    """``nz + 1`` cell faces on [-1, 0], clustered towards both boundaries.

    z = -1 + xi - A sin(2 pi xi)/(2 pi) (xi uniform; cells at the bottom and
    the top are (1 - A)/(1 + A) times the widest one in the middle) on the
    upper cells; below them a graded bottom zone whose cells grow
    geometrically (ratio ``growth``) from 2^-``bottom_split`` of the regular
    bottom cell at z = -1 up to the regular size.  The deposit is read at the
    bottom, where near the inlet it starts with a diffusive boundary layer,
    sqrt(x/Pe) thick, that is thinner than any regular cell; the pure-light
    surface layer sits at the top.
    """
    a = check_finite(cluster, "z_cluster")
    if not 0.0 <= a < 1.0:
        raise InputError(f"z_cluster must be in [0, 1), got {cluster!r}")
    bottom_split = int(bottom_split)
    ng = 0
    if bottom_split > 0:
        ng = int(math.ceil(bottom_split * math.log(2.0) / math.log(growth)))
    ng = min(ng, nz // 4)
    n = nz - ng
    xi = np.linspace(0.0, 1.0, n + 1)
    zeta = xi - a * np.sin(2.0 * np.pi * xi) / (2.0 * np.pi)   # on [0, 1]
    if ng == 0:
        z = -1.0 + zeta
    else:
        r = growth
        g = r ** np.arange(ng)                  # zone cells / bottom-most cell
        # regular part spans [zb, 0]; its bottom cell h0 = (-zb) zeta[1];
        # zone cells hb r^i with hb = h0 2^-split and hb sum(g) = 1 + zb
        q = zeta[1] * 0.5 ** bottom_split * g.sum()
        zb = -1.0 / (1.0 + q)
        hb = -zb * zeta[1] * 0.5 ** bottom_split
        zone = -1.0 + hb * np.r_[0.0, np.cumsum(g)]
        z = np.r_[zone[:-1], zb - zb * zeta]
    z[0], z[-1] = -1.0, 0.0
    return z


# default_resolution: cells needed for a deposit error <~ 1e-3 (the spec is
# 2e-3) with the fourth-order fluxes, measured against converged solutions
# (768 cells, 40x tighter x steps) at these nodes
_RES_PE = np.array([50.0, 190.0, 500.0])
_RES_LAM = np.array([0.05, 0.21, 0.5, 2.0])
_RES_NZ = np.array([[64.0, 64.0, 64.0, 64.0],        # Pe = 50
                    [64.0, 80.0, 112.0, 208.0],      # Pe = 190
                    [112.0, 208.0, 320.0, 432.0]])   # Pe = 500


def default_resolution(pe: float, lam: LamLike) -> tuple[int, float]:
    """Default (nz, dmax) for Pe and Lambda: the grid adapts to the parameters.

    How many cells the deposit needs depends on how sharp the interior
    segregation front (width ~ 1/(Pe Lam h)) and the diffusive layers
    (~ sqrt(x/Pe)) are.  The rule is a table of the cells the fourth-order
    fluxes (``order4``, the default) need for a deposit error of ~1e-3 or less
    (the accuracy spec is 2e-3), measured against converged solutions::

                    Lam = 0.05   0.21   0.5    2 (and above)
        Pe =  50           64     64     64     64
        Pe = 190           64     80    112    208
        Pe = 500          112    208    320    432

    interpolated bilinearly in (log Pe, log Lam), Lam clamped to [0.05, 2],
    Pe below 50 as 50, above 500 extrapolated as a power of Pe along the
    190-500 slope (not verified there); rounded up to a multiple of 16 and
    capped at 1024 (beyond Pe ~ 1000 pass nz explicitly for the accuracy you
    need).  The cell count keeps growing with Lambda above 0.5: strong
    segregation makes fronts too sharp for the fourth-order correction, which
    switches off there.  Calibrated on the exponential heap kinematics.  The x-step bound is

        dmax = 1.2e-4 * min(2.5, max(1, 1.25 |Lam|))

    (the x-step error matters where the front reaches the bottom late,
    small Lam; for strong segregation the column-max indicator is dominated
    by the interior front, which the deposit hardly feels).  The paper's
    Figure 10 cases (Pe ~ 190, Lam <= 0.21) get nz = 64-80, dmax = 1.2e-4.
    A callable Lambda(c) counts with its largest |value| on [0, 1].
    """
    if callable(lam):
        lmax = float(np.max(np.abs(_lam_table(lam))))
    else:
        lmax = abs(float(lam))
    ll = math.log(min(max(lmax, _RES_LAM[0]), _RES_LAM[-1]))
    lnz = np.log(np.array([np.interp(ll, np.log(_RES_LAM), row) for row in _RES_NZ]))
    lp = np.log(_RES_PE)
    x = math.log(max(pe, _RES_PE[0]))
    if x <= lp[-1]:
        n = math.exp(float(np.interp(x, lp, lnz)))
    else:
        n = math.exp(lnz[-1] + (lnz[-1] - lnz[-2]) / (lp[-1] - lp[-2]) * (x - lp[-1]))
    nz = min(NZ_AUTO_MAX, max(DEFAULT_NZ, 16 * int(math.ceil(n / 16.0 - 1e-9))))
    dmax = DEFAULT_DMAX * min(2.5, max(1.0, 1.25 * lmax))
    return nz, dmax


@functools.lru_cache(maxsize=32)
def _x_steps_default(nx: int, heap: bool) -> np.ndarray:
    return x_steps(nx, heap=heap)     # shared: never written (the kernel only reads it)


_GRIDS: dict = {}


def _grid(kin: VelocityProfile, nz: int, z_cluster: float):
    """Finite-volume coefficients and the fourth-order correction's arrays
    (cached for the parametric kinematics: the fit solves the same grid often)."""
    key = None
    if kin.name in ("exponential", "plug"):
        key = (kin.name, kin.heap, tuple(sorted(kin.params.items())), nz, float(z_cluster))
        hit = _GRIDS.get(key)
        if hit is not None:
            return hit
    d = kin.discretise(nz, z_faces(nz, z_cluster))
    d["wf"] = -kin.da * d["Wf"]
    aux = np.zeros((2, nz + 1))
    zc = d["z"]
    hw = np.diff(d["zf"])
    fz = kin.shape(zc)
    eps = 1e-6
    # u-weighting of the cell values: kap = f'/f at the centres (c_bar correction)
    kap = (kin.shape(zc + eps) - kin.shape(zc - eps)) / (2 * eps) / fz
    aux[0, 1:nz - 1] = kap[1:-1] * hw[1:-1] ** 2 / 12.0 / (zc[2:] - zc[:-2])
    aux[1, :] = kin.shear_shape(d["zf"])      # shear shape g at the face points
    if key is not None:
        if len(_GRIDS) > 64:
            _GRIDS.clear()
        _GRIDS[key] = (d, aux)       # shared: only read (solve copies what it returns)
    return d, aux


def _lam_table(lam, name="lam") -> np.ndarray:
    if callable(lam):
        cg = np.linspace(0.0, 1.0, _N_LAM_TABLE)
        try:
            tab = np.asarray(lam(cg), dtype=float)
        except Exception as exc:  # noqa: BLE001 -- user callable
            raise InputError(f"{name}: callable Lambda(c) failed on an array of c: {exc}") from None
        if tab.shape != cg.shape or not np.all(np.isfinite(tab)):
            raise InputError(f"{name}: callable Lambda(c) must return finite values of the same shape")
        return tab
    return np.array([float(lam), float(lam)])


def _inlet(c0, z) -> np.ndarray:
    """The inlet column c(0, z) at the cell centres ``z`` (bottom first): a constant, or a
    callable of the scaled depth checked to give fractions."""
    if not callable(c0):
        return np.full(z.shape, float(c0))
    try:
        v = np.asarray(c0(np.asarray(z, float)), dtype=float)
    except Exception as exc:  # noqa: BLE001 -- user callable
        raise InputError(f"c0: callable c0(z) failed on an array of z: {exc}") from None
    if v.shape != z.shape or not np.all(np.isfinite(v)) or np.any((v < 0) | (v > 1)):
        raise InputError("c0: callable c0(z) must return fractions in [0, 1] of the same shape as z")
    return np.ascontiguousarray(v)


def solve(pe, lam: LamLike, c0=0.5, kinematics: VelocityProfile | None = None,
          nx: int = DEFAULT_NX, nz: int | None = None, *, tol: float = 1e-6,
          maxit: int = 40, dmax: float | None = None,
          max_refine: int = 20000, z_cluster: float = DEFAULT_Z_CLUSTER,
          xs: np.ndarray | None = None, order4: bool = True) -> Solution:
    """Steady concentration field and deposit of the bounded-heap model.

    Parameters
    ----------
    pe : float
        Peclet number 2 q delta / (D L) (> 0).
    lam : float or callable
        Segregation number Lambda = S_D L / delta^2; positive: light rises.
        A callable ``lam(c)`` of the local light concentration gives the
        concentration-dependent S_D of §4c.  Negative values are allowed
        here (the heavy-species view); the CLI requires Lambda >= 0.
    c0 : float or callable
        Inlet light concentration c(0, z) in [0, 1]; a callable ``c0(z)`` of the scaled
        depth (-1 <= z <= 0, eq. 4.2's z~) gives an inlet that is already partly segregated
        (``Solution.c0`` is then its flux-weighted mean, what the deposit averages to).
    kinematics : VelocityProfile, optional
        Default :func:`model.velocity.exponential` (k = 2.3).
    nx : int
        March steps between x = 0 and x = 0.99 (heap) or 1 (chute).
    nz : int, optional
        Cells across the layer; default from :func:`default_resolution`
        (64-80 for the paper's Figure 10 cases, more for larger Pe and Lambda).
    tol : float
        Newton tolerance on the concentration update (max over the column);
        Newton converges quadratically (with ``order4`` superlinearly: the
        u-weighting correction is lagged, rate ~ k dz/24), so the state left
        after an update below ``tol`` is <~ 1e-2 tol from the stage solution.
    dmax : float, optional
        Default from :func:`default_resolution` (3e-4 for Pe <= 190).
        Step-error bound: the SDIRK stage value may depart from the linear
        interpolant of the step's ends by at most this (max over the column);
        longer steps are shortened, shorter ones grow (up to the nx schedule).
    max_refine : int
        Most extra steps the refinement may add.
    z_cluster : float
        Clustering A in [0, 1) of the cells towards the bottom and the top of
        the layer (see :func:`z_faces`); 0 gives uniform cells.
    xs : array, optional
        Explicit step ends (increasing, from 0, < 1 on the heap); overrides nx.
    order4 : bool
        Fourth-order face fluxes in z where fronts are resolved (default; see
        :mod:`model._kernel`); False: the second-order hybrid fluxes alone.  A
        march that fails with them (fronts far sharper than the cells) is
        redone with the second-order fluxes.

    Returns
    -------
    Solution
    """
    pe = check_positive(pe, "pe")
    if not callable(lam):
        lam = check_finite(lam, "lam")
    if not callable(c0):
        c0 = check_fraction(c0, "c0")
    kin = kinematics if kinematics is not None else exponential()
    if not isinstance(kin, VelocityProfile):
        raise InputError("kinematics must be a model.velocity.VelocityProfile")
    auto_nz, auto_dmax = default_resolution(pe, lam)
    nz = auto_nz if nz is None else nz
    dmax = auto_dmax if dmax is None else dmax
    nx, nz = int(nx), int(nz)
    if not 2 <= nx <= NX_MAX:
        raise InputError(f"nx must be between 2 and {NX_MAX} march steps, got {nx}")
    if not 8 <= nz <= NZ_MAX:
        raise InputError(f"nz must be between 8 and {NZ_MAX} cells (memory grows with nz), got {nz}")
    tab = _lam_table(lam)
    if xs is None:
        xs = _x_steps_default(nx, kin.heap)
    else:
        xs = np.asarray(xs, dtype=float)
        if xs[0] != 0.0 or np.any(np.diff(xs) <= 0) or (kin.heap and xs[-1] >= 1.0) or xs[-1] > 1.0:
            raise InputError("xs must increase from 0 (and stay < 1 on the heap)")
    d, aux = _grid(kin, nz, z_cluster)
    wf = d["wf"]                            # w~ at faces (eq. 3.2 / continuity)
    wb = float(wf[0])                       # -1/2 on the heap
    gb = d["gb"]                            # int of g over the bottom half cell
    cap = 2 * (xs.size - 1) + 1 + 2 * max_refine
    c0v = _inlet(c0, d["z"])
    c0 = float(np.sum(d["U"] * c0v) / np.sum(d["U"])) if callable(c0) else c0
    xo, co, dep, w, m_end, ns, worst = _kernel.march(
        pe, tab, d["U"], d["dzc"], wf, d["Gc"], gb, wb, kin.heap, c0v, xs, tol, maxit, dmax, cap,
        aux, bool(order4))
    if worst < 0 and order4:
        # fronts far sharper than the cells: the monotone second-order fluxes alone
        xo, co, dep, w, m_end, ns, worst = _kernel.march(
            pe, tab, d["U"], d["dzc"], wf, d["Gc"], gb, wb, kin.heap, c0v, xs, tol, maxit, dmax, cap,
            aux, False)
    if worst == -1:
        raise InputError(f"model did not converge for Pe = {pe:.4g}, Lambda = {lam!r} "
                         "(Newton iteration limit reached)")
    if worst == -2:
        raise InputError(f"model: the deposit front at Pe = {pe:.4g}, Lambda = {lam!r} is too sharp to resolve "
                         f"within the solver's step limit ({max_refine} extra steps)")
    x, c, dep, w = xo[:ns].copy(), co[:ns].copy(), dep[:ns].copy(), w[:ns].copy()
    if kin.heap:
        a_end = 1.0 - xs[-1]
        # what is still flowing at x_end is deposited at the wall (x = 1) with
        # its flux-weighted mean concentration: exact closure of the balance
        cbar = float(np.sum(m_end)) / (a_end * float(np.sum(d["U"])))
        x = np.r_[x, 1.0]
        dep = np.r_[dep, cbar]
        w = np.r_[w, a_end]
        c = np.vstack([c, c[-1:]])
    return Solution(x=x, z=d["z"].copy(), c=np.ascontiguousarray(c.T), deposit=dep, weights=w,
                    pe=pe, lam=lam, c0=c0, kinematics=kin, newton_iterations=int(worst),
                    zf=d["zf"].copy())
