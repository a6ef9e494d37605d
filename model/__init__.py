"""Continuum model of density segregation on a bounded heap (Xiao et al. 2016, §4).

Public API::

    from heapseg.model import solve, HeapParameters, exponential, measured, plug_flow
    sol = solve(pe=189, lam=0.21)          # steady c(x, z) and the deposit
    sol.x, sol.z, sol.c, sol.deposit

See ``docs/model.md`` for the equations and the numerical method.
"""

from .kinematics import Kinematics, exponential, measured, plug_flow
from .params import HeapParameters, lambda_, peclet, segregation_length
from .solver import Solution, solve

__all__ = [
    "solve", "Solution",
    "HeapParameters", "segregation_length", "peclet", "lambda_",
    "Kinematics", "exponential", "measured", "plug_flow",
]
