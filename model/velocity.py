"""Flowing-layer velocity profile as an input to the model (paper §3a-b, eqs. 3.1-3.2).

In the scaled variables of eq. 4.1 (x~ = x/L, z~ = z/delta in [-1, 0]) the
streamwise velocity separates into an x-dependence a(x) and a shape f(z):

    u~(x, z) = a(x) f(z) / (2 F),      F = int_{-1}^{0} f dz,

so that int u~ dz = a(x)/2 (the 2D flux q, scaled by 2q/delta * delta).
Continuity, du~/dx + dw~/dz = 0 with w~(x, 0) = 0 in the frame rising with the
surface, gives

    w~(x, z) = -a'(x) W(z),            W(z) = int_0^z f dz' / (2 F),

so on the heap (a = 1 - x) w~(-1) = -1/2: material leaves through the bottom of
the layer at the rise velocity of the surface.  The scaled shear rate is
h = gamma_dot delta^2 / (2 q) = a(x) g(z) with g = f'/(2F) (eq. 4.2).

Three velocity profiles are provided:

* :func:`exponential` (default): f = e^{k z} (eq. 3.1), k = 2.3;
  h = k^2/(2(1 - e^{-k})) (1 - x) e^{k z}.
* :func:`measured`: f from PTV samples of u/u_s against z/delta, made
  monotone (isotonic fit) and interpolated with a monotone cubic (PCHIP);
  W and g follow from its exact antiderivative and derivative.
* :func:`plug_flow`: a chute of uniform depth, a(x) = 1, u~ = 1/2, w~ = 0 and a
  constant shear h = ``shear`` -- the setting of Gray & Thornton (2005).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from heapseg.errors import InputError, check_positive

__all__ = ["VelocityProfile", "exponential", "measured", "plug_flow"]


@dataclass(frozen=True)
class VelocityProfile:
    """Scaled kinematics u~(x, z), w~(x, z), h(x, z) of the flowing layer.

    Parameters
    ----------
    name : str
        ``"exponential"``, ``"measured"`` or ``"plug"``.
    shape : callable
        f(z) on [-1, 0], the streamwise profile u/u(x, 0) (not normalised).
    shape_integral : callable
        P(z) = int_{-1}^{z} f dz' (so F = P(0)).
    shear_shape : callable
        g(z) with h = a(x) g(z); for a velocity-derived shear g = f'/(2F).
    heap : bool
        True: bounded heap, a(x) = 1 - x (flow stops at the wall, material
        leaves through the bottom).  False: chute, a = 1, w~ = 0.
    params : dict
        Description (e.g. ``{"k": 2.3}``) for output files.
    """

    name: str
    shape: Callable
    shape_integral: Callable
    shear_shape: Callable
    heap: bool = True
    params: dict = field(default_factory=dict)

    # --- x-dependence --------------------------------------------------------
    def a(self, x):
        """a(x): 1 - x on the heap, 1 on a chute."""
        x = np.asarray(x, dtype=float)
        return 1.0 - x if self.heap else np.ones_like(x)

    @property
    def da(self) -> float:
        """a'(x) (constant): -1 on the heap, 0 on a chute."""
        return -1.0 if self.heap else 0.0

    @property
    def F(self) -> float:
        return float(self.shape_integral(0.0))

    # --- fields ----------------------------------------------------------------
    def W(self, z):
        """W(z) = int_0^z f / (2F) (<= 0 for z < 0, W(-1) = -1/2)."""
        z = np.asarray(z, dtype=float)
        return (self.shape_integral(z) - self.F) / (2.0 * self.F)

    def u(self, x, z):
        """Scaled streamwise velocity u~ = a(x) f(z) / (2F)."""
        return self.a(x) * self.shape(np.asarray(z, float)) / (2.0 * self.F)

    def w(self, x, z):
        """Scaled normal velocity w~ = -a'(x) W(z) (continuity, eq. 3.2)."""
        return -self.da * self.W(z) + 0.0 * np.asarray(x, float)

    def h(self, x, z):
        """Scaled shear rate h = gamma_dot delta^2 / (2q) = a(x) g(z)."""
        return self.a(x) * self.shear_shape(np.asarray(z, float))

    # --- finite-volume coefficients on a uniform z grid ----------------------
    def discretise(self, nz: int, zgrid=None) -> dict:
        """Finite-volume coefficients for ``nz`` cells on [-1, 0] (cell 0 at the bottom).

        Parameters
        ----------
        nz : int
        zgrid : array, optional
            The nz + 1 cell faces (increasing, -1 ... 0); default uniform.

        Returns a dict with ``z`` (cell centres), ``zf`` (faces), ``U`` (cell
        integrals of f/(2F), exactly the differences of ``Wf``), ``Wf`` (W at
        faces), ``dzc`` (centre-to-centre distances, nz-1), ``Gc`` (mean of g
        between neighbouring centres), ``gb`` (integral of g over the bottom
        half cell, from z = -1 to the first centre).
        """
        zf = np.linspace(-1.0, 0.0, nz + 1) if zgrid is None else np.asarray(zgrid, float)
        z = 0.5 * (zf[1:] + zf[:-1])
        Wf = self.W(zf)
        Wf[-1] = 0.0
        U = np.diff(Wf)
        dzc = np.diff(z)
        if self.name == "plug":
            g0 = float(self.params["shear"])
            Gc = np.full(nz - 1, g0)
            gb = g0 * (z[0] + 1.0)
        else:
            fz = self.shape(z)
            fb = float(self.shape(-1.0))
            Gc = np.diff(fz) / (2.0 * self.F * dzc)  # exact mean of f'/(2F)
            gb = (fz[0] - fb) / (2.0 * self.F)
        return {"z": z, "zf": zf, "U": U, "Wf": Wf, "Gc": Gc, "gb": float(gb), "dzc": dzc}

    def describe(self) -> dict:
        return {"name": self.name, "heap": self.heap, **self.params}


def exponential(k: float = 2.3) -> VelocityProfile:
    """The paper's exponential profile u/u_s = e^{k z/delta} (eqs. 3.1-3.2).

    Parameters
    ----------
    k : float
        Decay of the streamwise velocity with depth (> 0; 2.3 in the paper).

    Returns
    -------
    VelocityProfile
        Heap kinematics, ``params={"k": k}``.

    Examples
    --------
    >>> exponential(2.3).params
    {'k': 2.3}
    """
    k = check_positive(k, "k")

    def f(z):
        return np.exp(k * np.asarray(z, float))

    def P(z):
        return (np.exp(k * np.asarray(z, float)) - math.exp(-k)) / k

    F = (1.0 - math.exp(-k)) / k

    def g(z):
        return k * np.exp(k * np.asarray(z, float)) / (2.0 * F)

    return VelocityProfile("exponential", f, P, g, heap=True, params={"k": k})


def _isotonic_increasing(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Pool-adjacent-violators: weighted least-squares non-decreasing fit."""
    vals, wts, counts = [], [], []
    for yi, wi in zip(y, w):
        vals.append(yi), wts.append(wi), counts.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            wt = wts[-2] + wts[-1]
            v = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / wt
            n = counts[-2] + counts[-1]
            vals.pop(), wts.pop(), counts.pop()
            vals[-1], wts[-1], counts[-1] = v, wt, n
    return np.repeat(vals, counts)


def measured(z_samples, f_samples) -> VelocityProfile:
    """Velocity profile from a measured, normalised streamwise profile (PTV).

    Parameters
    ----------
    z_samples : array_like
        z/delta of the samples (covering [-1, 0] as far as possible; values
        outside are used for the fit, the model uses [-1, 0]).
    f_samples : array_like
        u/u_s at those depths (> 0; ~1 at the surface).

    Returns
    -------
    VelocityProfile
        The interpolated profile, ``w`` from continuity, the shear from its
        derivative.

    Raises
    ------
    heapseg.errors.InputError
        With fewer than 3 distinct depths or a flat profile.

    Notes
    -----
    Duplicate depths are averaged, the profile is made non-decreasing in z by
    isotonic regression (a granular velocity profile decreases monotonically
    into the bed) and interpolated with a monotone cubic (PCHIP), extrapolated
    linearly-monotone beyond the samples.  w follows from continuity with the
    interpolant's exact antiderivative, the shear from its derivative.
    """
    from scipy.interpolate import PchipInterpolator  # lazy: ~0.5 s of heap-model's start-up, for measured profiles only

    z = np.asarray(z_samples, dtype=float).ravel()
    f = np.asarray(f_samples, dtype=float).ravel()
    if z.size != f.size:
        raise InputError(f"measured kinematics: z_samples ({z.size}) and f_samples ({f.size}) differ in length")
    if z.size < 3:
        raise InputError("measured kinematics: need at least 3 samples of u/u_s")
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(f))):
        raise InputError("measured kinematics: samples must be finite")
    if np.any(f <= 0):
        raise InputError("measured kinematics: u/u_s samples must be > 0")
    if z.min() > -0.5 or z.max() < -0.5:
        raise InputError("measured kinematics: z/delta samples must span the layer (-1..0)")
    order = np.argsort(z, kind="stable")
    z, f = z[order], f[order]
    zu, inv, cnt = np.unique(z, return_inverse=True, return_counts=True)
    fu = np.bincount(inv, weights=f) / cnt
    if zu.size < 3:
        raise InputError("measured kinematics: need at least 3 distinct depths")
    fm = _isotonic_increasing(fu, cnt.astype(float))
    # isotonic fits have flat runs: PCHIP needs distinct values to be strictly
    # monotone, so collapse each run to its mean depth
    zr, fr = [], []
    i = 0
    while i < len(fm):
        j = i
        while j + 1 < len(fm) and fm[j + 1] == fm[i]:
            j += 1
        zr.append(np.average(zu[i:j + 1], weights=cnt[i:j + 1]))
        fr.append(fm[i])
        i = j + 1
    zr, fr = np.array(zr), np.array(fr)
    if zr.size < 2:
        raise InputError("measured kinematics: profile is flat; not a shear flow (use plug_flow)")
    lo, hi = min(-1.0, zr[0]), max(0.0, zr[-1])
    # pad linearly (slope of the end intervals) so PCHIP never extrapolates
    s0 = (fr[1] - fr[0]) / (zr[1] - zr[0])
    s1 = (fr[-1] - fr[-2]) / (zr[-1] - zr[-2])
    if lo < zr[0]:
        zr = np.r_[lo, zr]
        fr = np.r_[max(fr[0] - s0 * (zr[1] - lo), 0.05 * fr[0]), fr]
    if hi > zr[-1]:
        zr = np.r_[zr, hi]
        fr = np.r_[fr, fr[-1] + s1 * (hi - zr[-1])]
    pch = PchipInterpolator(zr, fr, extrapolate=False)
    anti = pch.antiderivative()
    base = float(anti(-1.0))
    us = float(pch(0.0))
    F = (float(anti(0.0)) - base) / us
    dpch = pch.derivative()

    def fshape(zz):
        return pch(np.clip(np.asarray(zz, float), -1.0, 0.0)) / us

    def P(zz):
        return (anti(np.clip(np.asarray(zz, float), -1.0, 0.0)) - base) / us

    def g(zz):
        return dpch(np.clip(np.asarray(zz, float), -1.0, 0.0)) / us / (2.0 * F)

    return VelocityProfile("measured", fshape, P, g, heap=True,
                      params={"n_samples": int(z.size), "F": F})


def plug_flow(shear: float = 1.0) -> VelocityProfile:
    """Chute plug flow: u~ = 1/2, w~ = 0, constant scaled shear h = ``shear``.

    Parameters
    ----------
    shear : float
        The constant scaled shear rate h (> 0).

    Returns
    -------
    VelocityProfile
        Chute kinematics (``heap=False``), ``params={"shear": shear}``.
    """
    shear = check_positive(shear, "shear")

    def f(z):
        return np.ones_like(np.asarray(z, float))

    def P(z):
        return np.asarray(z, float) + 1.0

    def g(z):
        return np.full_like(np.asarray(z, float), shear)

    return VelocityProfile("plug", f, P, g, heap=False, params={"shear": shear})
