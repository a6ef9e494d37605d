"""Physical inputs -> the model's two numbers, Pe and Lambda (paper eqs. 3.4, 4.1-4.2).

All lengths in metres, times in seconds (SI): ``d``, ``delta``, ``L``, ``sd`` in m,
``q`` (2D feed rate, per unit gap width) in m^2/s, ``D`` in m^2/s.
Pe and Lambda are dimensionless, so any *consistent* set of units gives the
same values (pixels and frames work too, as long as every input uses them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Union

import numpy as np

from heapseg.errors import InputError, check_finite, check_fraction, check_positive

__all__ = ["segregation_length", "peclet", "lambda_", "HeapParameters", "C_SEGREGATION"]

#: Fitted constant of eq. 3.4, S_D / d = C ln R_D (paper fig. 7b).
C_SEGREGATION = 0.081

SdLike = Union[float, Callable[[np.ndarray], np.ndarray]]


def segregation_length(d, density_ratio, C: float = C_SEGREGATION) -> float:
    """Density-segregation length scale S_D = C d ln R_D (eq. 3.4).

    Parameters
    ----------
    d : float
        Particle diameter (m).
    density_ratio : float
        R_D = rho_heavy / rho_light (> 0; R_D > 1 for a heavy/light pair).
    C : float
        Fitted constant, 0.081 in the paper.

    Returns
    -------
    float
        S_D in the units of ``d`` (positive when R_D > 1: light particles rise).
    """
    d = check_positive(d, "diameter")
    r = check_positive(density_ratio, "density_ratio")
    C = check_finite(C, "C")
    return C * d * math.log(r)


def peclet(q, delta, D, L) -> float:
    """Peclet number Pe = 2 q delta / (D L) (eq. 4.2 scaling 4.1).

    Parameters
    ----------
    q : float
        2D feed rate, m^2/s.
    delta : float
        Flowing-layer depth, m.
    D : float
        Diffusivity, m^2/s.
    L : float
        Flowing-layer length, m.

    Returns
    -------
    float

    Examples
    --------
    >>> round(peclet(q=0.0035, delta=0.024, D=1.0e-6, L=0.4), 1)
    420.0
    """
    q = check_positive(q, "feed_rate")
    delta = check_positive(delta, "depth")
    D = check_positive(D, "diffusivity")
    L = check_positive(L, "length")
    return 2.0 * q * delta / (D * L)


def lambda_(sd, L, delta) -> float:
    """Segregation number Lambda = S_D L / delta^2 (eq. 4.2).

    Parameters
    ----------
    sd : float
        Segregation length S_D, m (negative for a reversed density ratio).
    L : float
        Flowing-layer length, m.
    delta : float
        Flowing-layer depth, m.

    Returns
    -------
    float

    Examples
    --------
    >>> round(lambda_(sd=0.3e-3, L=0.4, delta=0.024), 3)
    0.208
    """
    sd = check_finite(sd, "sd")
    L = check_positive(L, "length")
    delta = check_positive(delta, "depth")
    return sd * L / delta ** 2


@dataclass(frozen=True)
class HeapParameters:
    """Physical description of one bounded-heap experiment (SI units).

    Parameters
    ----------
    density_ratio : float
        R_D = rho_h / rho_l (> 0).
    diameter : float
        Particle diameter d (m).
    feed_rate : float
        2D feed rate q (m^2/s).
    diffusivity : float
        Mean diffusion coefficient D (m^2/s).
    length : float
        Length of the flowing layer L (m).
    depth : float
        Mean flowing-layer thickness delta (m).
    k : float
        Exponent of the streamwise velocity profile (eq. 3.1), 2.3.
    c0 : float
        Inlet light concentration.
    sd : float or callable, optional
        Segregation length S_D (m). Default (``None``): eq. 3.4, filled in at
        construction (``sd_source`` records ``"given"`` or ``"eq. 3.4"``). A callable ``sd(c)`` of the
        local light concentration gives the concentration-dependent S_D of §4c;
        then :attr:`lam` is the callable ``lam(c) = sd(c) L / delta^2``.
    """

    density_ratio: float
    diameter: float
    feed_rate: float
    diffusivity: float
    length: float
    depth: float
    k: float = 2.3
    c0: float = 0.5
    sd: SdLike | None = None
    sd_source: str = field(init=False, default="given")

    def __post_init__(self):
        for name in ("density_ratio", "diameter", "feed_rate", "diffusivity", "length", "depth", "k"):
            object.__setattr__(self, name, check_positive(getattr(self, name), name))
        object.__setattr__(self, "c0", check_fraction(self.c0, "c0"))
        if self.sd is not None and not callable(self.sd):
            object.__setattr__(self, "sd", check_finite(self.sd, "sd"))
        if self.sd is None:  # eq. 3.4
            object.__setattr__(self, "sd", segregation_length(self.diameter, self.density_ratio))
            object.__setattr__(self, "sd_source", "eq. 3.4")
        if callable(self.sd):
            test = np.asarray(self.sd(np.linspace(0.0, 1.0, 5)), dtype=float)
            if test.shape != (5,) or not np.all(np.isfinite(test)):
                raise InputError("sd: callable must map an array of concentrations to finite values")

    # --- derived numbers -----------------------------------------------------
    @property
    def pe(self) -> float:
        """Pe = 2 q delta / (D L)."""
        return peclet(self.feed_rate, self.depth, self.diffusivity, self.length)

    @property
    def lam(self):
        """Lambda = S_D L / delta^2 (a callable of c when S_D is)."""
        sd = self.sd
        if callable(sd):
            scale = self.length / self.depth ** 2

            def lam_of_c(c, _sd=sd, _s=scale):
                return np.asarray(_sd(c), dtype=float) * _s

            return lam_of_c
        return lambda_(sd, self.length, self.depth)

    def as_dict(self) -> dict:
        """Every input and the derived S_D, Pe, Lambda (JSON-ready, SI units)."""
        sd = self.sd
        return {
            "units": "m,s",
            "density_ratio": self.density_ratio,
            "diameter_m": self.diameter,
            "feed_rate_m2_per_s": self.feed_rate,
            "diffusivity_m2_per_s": self.diffusivity,
            "length_m": self.length,
            "depth_m": self.depth,
            "k": self.k,
            "c0": self.c0,
            "sd_m": None if callable(sd) else sd,
            "sd_source": self.sd_source,
            "pe": self.pe,
            "lambda": None if callable(sd) else self.lam,
        }
