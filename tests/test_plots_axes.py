"""Every figure function draws on what it is given: ``ax=`` (one panel) or ``fig=`` (several),
and returns it; without one it makes its own figure without pyplot."""

import json

import numpy as np
import pandas as pd
import pytest
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from heapseg import model
from heapseg.imaging import measure_deposit
from heapseg.imaging.plot import deposit_figure
from heapseg.io import agg_figure
from heapseg.model.compare import comparison_figure
from heapseg.model.fit import fit_figure
from heapseg.model.plot import prediction_figure
from heapseg.synthetic.deposit import DepositScene, make_deposit

DELTA, L, Q = 0.024, 0.40, 0.0035


@pytest.fixture(scope="module")
def deposit_and_kinematics():
    sol = model.solve(189.0, 0.21)
    x = (np.arange(20) + 0.5) / 20
    dep = pd.DataFrame({"x_norm": x, "c_light": sol.deposit_at(x), "stderr": np.full(20, 0.02)})
    kin = {"units": "m,s", "delta": DELTA, "L": L, "q": Q, "D": 2 * Q * DELTA / (189.0 * L), "k": 2.3,
           "S_D": 0.21 * DELTA ** 2 / L, "diameter": 0.003}
    return dep, kin


def test_prediction_figure_draws_on_the_given_figure():
    sol = model.solve(189.0, 0.21)
    fig = agg_figure((6.4, 5.2))
    assert prediction_figure(sol, fig=fig) is fig
    assert len(fig.axes) == 3  # two panels and the colour bar
    assert isinstance(prediction_figure(sol), Figure)


def test_comparison_and_fit_figures_draw_on_the_given_axes(deposit_and_kinematics):
    dep, kin = deposit_and_kinematics
    cmp = model.compare(dep, json.loads(json.dumps(kin)))
    ax = agg_figure().add_subplot()
    assert comparison_figure(cmp.solution, cmp.deposit, cmp.to_dict(), ax=ax) is ax
    assert len(ax.lines) >= 2
    ax2 = agg_figure().add_subplot()
    assert cmp.figure(ax=ax2) is ax2.figure
    assert isinstance(comparison_figure(cmp.solution, cmp.deposit, cmp.to_dict()), Axes)
    assert isinstance(cmp.figure(), Figure)

    f = model.fit(dep, kinematics=kin, pe=189.0)
    ax = agg_figure().add_subplot()
    assert fit_figure(f.solution, f.deposit, f.to_dict(), ax=ax) is ax
    assert len(ax.lines) >= 1
    assert isinstance(fit_figure(f.solution, f.deposit, f.to_dict()), Axes)
    assert isinstance(f.figure(), Figure)


def test_deposit_figure_draws_on_the_given_figure():
    d = make_deposit(DepositScene(seed=3))
    res = measure_deposit(d.image, d.heavy_ref, d.light_ref, box=d.truth["box"], bins=10)
    fig = agg_figure((7.2, 8.4), layout="constrained")
    assert deposit_figure(res, fig=fig) is fig
    assert len(fig.axes) >= 3
    assert isinstance(deposit_figure(res), Figure)
