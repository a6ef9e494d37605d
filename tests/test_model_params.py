"""Parameters of the model: eq. 3.4 and the paper's Figure 10 table."""

import itertools
import math

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.model import HeapParameters, lambda_, peclet, segregation_length

# Figure 10 caption: R_D, q (m^2/s), S_D (mm), D (mm^2/s), L (m), delta (m), Pe, Lambda
FIG10 = [
    (3.04, "0.0035", "0.29", "2.24", "0.40", "0.024", "189", "0.21"),
    (1.88, "0.0036", "0.15", "2.17", "0.40", "0.023", "189", "0.12"),
    (1.24, "0.0035", "0.05", "2.27", "0.39", "0.024", "192", "0.04"),
]


def _interval(text, scale=1.0):
    """Values that round to the printed ``text`` (half a unit of its last digit)."""
    v = float(text)
    decimals = len(text.split(".")[1]) if "." in text else 0
    h = 0.5 * 10.0 ** (-decimals)
    return (v - h) * scale, (v + h) * scale


@pytest.mark.parametrize("case", FIG10)
def test_figure10_pe_lambda_within_the_papers_rounding(case):
    """Printed inputs are rounded; the printed Pe and Lambda must be reachable
    from inputs that round to the printed ones (interval arithmetic over the
    corners: Pe and Lambda are monotone in every input)."""
    _, q, sd, D, L, delta, pe_txt, lam_txt = case
    qs, sds, Ds = _interval(q), _interval(sd, 1e-3), _interval(D, 1e-6)
    Ls, ds = _interval(L), _interval(delta)
    pes = [peclet(a, b, c, e) for a, b, c, e in itertools.product(qs, ds, Ds, Ls)]
    lams = [lambda_(a, b, c) for a, b, c in itertools.product(sds, Ls, ds)]
    pe_lo, pe_hi = _interval(pe_txt)
    lam_lo, lam_hi = _interval(lam_txt)
    assert min(pes) <= pe_hi and max(pes) >= pe_lo
    assert min(lams) <= lam_hi and max(lams) >= lam_lo
    # and the central values are close to the printed ones
    hp = HeapParameters(case[0], 3e-3, float(q), float(D) * 1e-6, float(L), float(delta), sd=float(sd) * 1e-3)
    assert hp.pe == pytest.approx(float(pe_txt), rel=0.02)
    assert min(lams) <= hp.lam <= max(lams)
    assert hp.sd_source == "given"


# S_D from eq. 3.4 against the paper's own numbers (not against the formula restated):
# Fig. 12 gives S_D = 0.27 mm for glass-steel (R_D = 3.04) at d = 3 mm; §3c gives
# S_D,l = 0.150 mm, S_D,h = -0.151 mm for ceramic-steel (R_D = 1.88); Fig. 10 prints
# 0.05 mm for HD ceramic-steel (R_D = 1.24).  The printed values are measured S_D, to
# which eq. 3.4 is a fit (C = 0.081 over 20 cases), so they agree to its rounding.
@pytest.mark.parametrize("density_ratio, sd_paper_mm, tol_mm", [
    (3.04, 0.27, 0.005), (1.88, 0.1505, 0.005), (1.24, 0.05, 0.005),
])
def test_segregation_length_eq34_against_the_papers_values(density_ratio, sd_paper_mm, tol_mm):
    assert segregation_length(3e-3, density_ratio) == pytest.approx(sd_paper_mm * 1e-3, abs=tol_mm * 1e-3)
    hp = HeapParameters(density_ratio, 3e-3, 0.0035, 2.24e-6, 0.40, 0.024)
    assert hp.sd == segregation_length(3e-3, density_ratio) and hp.sd_source == "eq. 3.4"


def test_segregation_length_limits():
    # no density difference, no segregation; S_D grows with d and with R_D, and is odd in ln R_D
    # (swapping the species' roles flips its sign)
    assert segregation_length(3e-3, 1.0) == 0.0
    assert segregation_length(4e-3, 3.04) > segregation_length(3e-3, 3.04) > segregation_length(3e-3, 1.88) > 0
    assert segregation_length(3e-3, 1 / 3.04) == pytest.approx(-segregation_length(3e-3, 3.04))


def test_callable_sd_gives_callable_lambda():
    """A callable S_D(c) gives a callable Lambda(c) that agrees, at each c, with the
    constant-S_D parameters built with S_D(c) (the constant path is checked against the
    paper's Figure 10 table above)."""
    sd = lambda c: 0.25e-3 + 0.09e-3 * c  # noqa: E731
    hp = HeapParameters(3.04, 3e-3, 0.0035, 2.24e-6, 0.40, 0.024, sd=sd)
    lam = hp.lam
    assert callable(lam)
    cs = np.array([0.0, 0.3, 1.0])
    const = [HeapParameters(3.04, 3e-3, 0.0035, 2.24e-6, 0.40, 0.024, sd=float(sd(c))).lam for c in cs]
    np.testing.assert_allclose(lam(cs), const, rtol=1e-12)


@pytest.mark.parametrize("kw, name", [
    (dict(density_ratio=0.0), "density_ratio"),
    (dict(density_ratio=float("nan")), "density_ratio"),
    (dict(diameter=-1e-3), "diameter"),
    (dict(feed_rate=0.0), "feed_rate"),
    (dict(diffusivity=-2e-6), "diffusivity"),
    (dict(length=-0.4), "length"),
    (dict(depth=0.0), "depth"),
    (dict(c0=1.1), "c0"),
    (dict(sd=float("inf")), "sd"),
])
def test_bad_parameters_raise_naming_the_argument(kw, name):
    base = dict(density_ratio=3.04, diameter=3e-3, feed_rate=0.0035, diffusivity=2.24e-6, length=0.4, depth=0.024)
    base.update(kw)
    with pytest.raises(InputError, match=name):
        HeapParameters(**base)
