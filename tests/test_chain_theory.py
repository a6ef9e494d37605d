"""Experiment against theory, with truth that ``model.solve`` did not draw (issues 7, 17).

The deposits here come from the independent oracle (``tests/reference/model_reference.py``,
Richardson-extrapolated, error < 1e-4), never from ``model.solve``, so a wrong model fails:

* ``fit_deposit`` on oracle samples (no imaging): point samples at 30 stations, noiseless
  and with known noise, for three kinematics (k = 2.0, 2.3, 3.0) and c0 = 0.3, 0.5;
* the chain through the real commands: a deposit still drawn from the oracle's profile is
  measured with ``heap-imaging profile`` and compared with the theory by ``heap-model
  compare`` (true Pe, Lambda) and ``heap-model fit``.

Bounds and what they rest on (measured over 5 seeds x 2 cases of the chain, 10 stills):
compare RMS 0.007-0.013 -> bound 0.02; fit Lambda -1.2 ... +2.0 % -> bound 5 %; fit Pe
3-11 % low -> bound -20 % ... +5 % (the 20 bins average a steep profile, which reads as a
smoother, lower-Pe deposit: -6 to -8 % on the noiseless oracle profile itself).
"""

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from heapseg import imaging
import heapseg.imaging.cli  # noqa: F401
from heapseg import model
import heapseg.model.cli  # noqa: F401
from heapseg.model.fit import fit_deposit
from heapseg.synthetic.deposit import DepositScene, make_deposit
from heapseg.synthetic.render import RenderStyle
from reference.model_reference import heap_reference, richardson

# kinematics of a glass-steel heap (SI); D and S_D are set from the target Pe and Lambda
DELTA, LENGTH, Q = 0.024, 0.31, 0.0035
X_ORACLE = np.r_[0.0, np.geomspace(1e-3, 0.99, 400)]


def _get(r, key):
    """fit_deposit's result, a dict or an object with the same names."""
    return r[key] if isinstance(r, dict) else getattr(r, key)


def oracle_deposit(pe, lam, c0=0.5, k=2.3):
    """The oracle's deposit on [0, 0.99] (Richardson from 400 and 800 intervals)."""
    a = heap_reference(pe, lam, c0, n=400, k=k, x_out=X_ORACLE)
    b = heap_reference(pe, lam, c0, n=800, k=k, x_out=X_ORACLE)
    dep, err = richardson(a.deposit, b.deposit)
    assert err[X_ORACLE > 0.02].max() < 1e-4
    return dep


# --------------------------------------------------------------------------------------
# fit_deposit on oracle samples
# --------------------------------------------------------------------------------------

FIT_CASES = [(189.0, 0.21, 2.0, 0.5), (120.0, 0.5, 2.3, 0.3), (300.0, 0.1, 3.0, 0.5)]
XS = (np.arange(30) + 0.5) / 30


@pytest.mark.parametrize("pe, lam, k, c0", FIT_CASES, ids=[f"Pe{p:g}-L{l:g}-k{k:g}-c{c:g}" for p, l, k, c in FIT_CASES])
def test_fit_deposit_recovers_the_oracles_parameters(pe, lam, k, c0):
    """Noiseless: Lambda within 1.5 % (measured 0.2-0.4 %), Pe within 5 % (1.0-2.7 %);
    with Pe given, Lambda within 1 % (0.1-0.3 %).  The residue is the fit's own coarse
    model grid (nz = 96)."""
    c = np.interp(XS, X_ORACLE, oracle_deposit(pe, lam, c0, k))
    r = fit_deposit(XS, c, k=k, c0=c0)
    assert _get(r, "lambda") == pytest.approx(lam, rel=0.015)
    assert _get(r, "pe") == pytest.approx(pe, rel=0.05)
    assert not _get(r, "poorly_constrained"), _get(r, "reasons")
    r = fit_deposit(XS, c, k=k, c0=c0, pe=pe)
    assert _get(r, "lambda") == pytest.approx(lam, rel=0.01)


def test_fit_deposit_with_noise_covers_the_truth():
    """sigma = 0.01 on 30 oracle samples (Pe 189, Lambda 0.21), six draws: each estimate
    within 4 of its own reported standard errors of the truth, and the 95 % intervals
    contain it in at least 5 of 6 (binomial: P(<= 4 of 6) = 3 % for true 95 % coverage).
    Measured over 10 draws: Lambda sd 1.1 %, Pe sd 4.1 %, coverage 19/20."""
    pe, lam = 189.0, 0.21
    c = np.interp(XS, X_ORACLE, oracle_deposit(pe, lam))
    rng = np.random.default_rng(17)
    covered = {"lambda": 0, "pe": 0}
    for _ in range(6):
        r = fit_deposit(XS, c + 0.01 * rng.standard_normal(c.size), np.full(c.size, 0.01))
        for key, truth in (("lambda", lam), ("pe", pe)):
            est, se = _get(r, key), _get(r, f"{key}_rel_se")
            assert abs(np.log(est / truth)) < 4 * se, (key, est, se)
            lo, hi = _get(r, f"{key}_ci")
            covered[key] += lo < truth < hi
    assert covered["lambda"] >= 5 and covered["pe"] >= 5, covered


# --------------------------------------------------------------------------------------
# the chain: still -> heap-imaging profile -> heap-model compare / fit
# --------------------------------------------------------------------------------------

def _run(cli, argv):
    assert cli.main(argv) == 0, f"{cli.__name__} {argv[0]} failed"


@pytest.fixture(scope="module", params=[(240.0, 0.16), (150.0, 0.30)], ids=["Pe240-L0.16", "Pe150-L0.30"])
def measured(request, tmp_path_factory):
    pe, lam = request.param
    tmp = tmp_path_factory.mktemp(f"chain{pe:g}")
    dep_oracle = oracle_deposit(pe, lam)
    profile = (np.r_[X_ORACLE, 1.0], np.r_[dep_oracle, 1.0])   # the last 1 % is pure light
    # a camera-like still: 12 % gradient, vignette, noise, blur, +-10 % sizes; a deep bed and a 15 d box
    scene = DepositScene(shape=(720, 1000), box_height=150.0, sampling="stratified", seed=7,
                         light_material="glass", style=RenderStyle.experiment())
    dep = make_deposit(scene, profile)
    for name, img in (("deposit.png", dep.image), ("heavy.png", dep.heavy_ref), ("light.png", dep.light_ref)):
        cv2.imwrite(str(tmp / name), img)
    box = ",".join(f"{v:.6f}" for p in dep.truth["box"] for v in p)
    _run(imaging.cli, ["profile", str(tmp / "deposit.png"), "--heavy-ref", str(tmp / "heavy.png"),
                       "--light-ref", str(tmp / "light.png"), "--box", box, "--bins", "20", "--out", str(tmp / "dep")])
    kin = {"units": "m,s", "delta": DELTA, "L": LENGTH, "q": Q,
           "D": 2 * Q * DELTA / (pe * LENGTH),       # Pe = 2 q delta / (D L)
           "S_D": lam * DELTA ** 2 / LENGTH}         # Lambda = S_D L / delta^2
    (tmp / "kinematics.json").write_text(json.dumps(kin))
    return pe, lam, tmp


@pytest.mark.xdist_group("chain")   # one worker renders each still once (module fixture)
def test_compare_with_true_parameters(measured):
    pe, lam, tmp = measured
    _run(model.cli, ["compare", "--deposit", str(tmp / "dep" / "deposit.csv"),
                     "--kinematics", str(tmp / "kinematics.json"), "--out", str(tmp / "cmp")])
    res = json.loads((tmp / "cmp" / "comparison.json").read_text())
    # the theory at the true parameters against the measured still (seed 7: 0.0111, 0.0097)
    assert res["rms"] <= 0.02
    table = pd.read_csv(tmp / "cmp" / "comparison.csv")
    assert list(table.columns[:3]) == ["x_norm", "c_measured", "c_theory"] and len(table) == 20
    assert (tmp / "cmp" / "comparison.png").stat().st_size > 10_000


@pytest.mark.xdist_group("chain")
def test_fit_recovers_pe_and_lambda(measured):
    pe, lam, tmp = measured
    _run(model.cli, ["fit", "--deposit", str(tmp / "dep" / "deposit.csv"),
                     "--kinematics", str(tmp / "kinematics.json"), "--out", str(tmp / "fit")])
    res = json.loads((tmp / "fit" / "fit.json").read_text())
    # seed 7: Lambda -0.5 % / -0.2 %, Pe -7.6 % / -7.7 %
    assert res["lambda"] == pytest.approx(lam, rel=0.05)
    assert -0.20 < res["pe"] / pe - 1 < 0.05
    lo, hi = res["lambda_ci"]
    assert lo < lam < hi
