"""Continuum model of density segregation on a bounded heap (Xiao et al. 2016, §4).

Public API::

    from heapseg.model import solve, HeapParameters, exponential, measured, plug_flow
    sol = solve(pe=189, lam=0.21)          # steady c(x, z) and the deposit
    sol.x, sol.z, sol.c, sol.deposit

    cmp = compare(deposit_df, kinematics)  # measured deposit against theory -> Comparison
    f = fit(deposit_df)                     # least-squares Lambda (and Pe) -> Fit

See ``docs/model.md`` for the equations and the numerical method.
"""

from .velocity import VelocityProfile, exponential, measured, plug_flow
from .params import HeapParameters, lambda_, peclet, segregation_length
from .solver import Solution, solve
from .compare import Comparison, compare, write_comparison  # noqa: E402  (the function shadows the module name)
from .fit import Fit, fit, write_fit  # noqa: E402

__all__ = [
    "solve", "Solution",
    "HeapParameters", "segregation_length", "peclet", "lambda_",
    "VelocityProfile", "exponential", "measured", "plug_flow",
    "compare", "Comparison", "write_comparison", "fit", "Fit", "write_fit",
]
