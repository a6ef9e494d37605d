"""Experiment against theory through the real commands (issue 7).

A deposit still is drawn from a ``model.solve`` prediction with known Pe and
Lambda (synthetic), measured with ``heap-imaging profile``, and compared with
the theory by ``heap-model compare`` (true parameters) and ``heap-model fit``.
Bounds: compare RMS <= 0.04; fit recovers Lambda within 15 % and Pe within 30 %.
"""

import json

import cv2
import pandas as pd
import pytest

from heapseg import imaging
import heapseg.imaging.cli  # noqa: F401
from heapseg import model
import heapseg.model.cli  # noqa: F401
from heapseg.synthetic.deposit import DepositScene, make_deposit, model_profile
from heapseg.synthetic.render import RenderStyle

# kinematics of a glass-steel heap (SI); D and S_D are set from the target Pe and Lambda
DELTA, LENGTH, Q = 0.024, 0.31, 0.0035


def _run(cli, argv):
    assert cli.main(argv) == 0, f"{cli.__name__} {argv[0]} failed"


@pytest.fixture(scope="module", params=[(240.0, 0.16), (150.0, 0.30)], ids=["Pe240-L0.16", "Pe150-L0.30"])
def measured(request, tmp_path_factory):
    pe, lam = request.param
    tmp = tmp_path_factory.mktemp(f"chain{pe:g}")
    # a camera-like still: 12 % gradient, vignette, noise, blur, +-10 % sizes; a deep bed and a 15 d box
    scene = DepositScene(shape=(720, 1000), box_height=150.0, sampling="stratified", seed=7,
                         light_material="glass", style=RenderStyle.experiment())
    dep = make_deposit(scene, model_profile(pe, lam))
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


def test_compare_with_true_parameters(measured):
    pe, lam, tmp = measured
    _run(model.cli, ["compare", "--deposit", str(tmp / "dep" / "deposit.csv"),
                     "--kinematics", str(tmp / "kinematics.json"), "--out", str(tmp / "cmp")])
    res = json.loads((tmp / "cmp" / "comparison.json").read_text())
    assert res["pe"] == pytest.approx(pe, rel=1e-6) and res["lambda"] == pytest.approx(lam, rel=1e-6)
    assert res["rms"] <= 0.04
    table = pd.read_csv(tmp / "cmp" / "comparison.csv")
    assert list(table.columns[:3]) == ["x_norm", "c_measured", "c_theory"] and len(table) == 20
    assert (tmp / "cmp" / "comparison.png").stat().st_size > 10_000


def test_fit_recovers_pe_and_lambda(measured):
    pe, lam, tmp = measured
    _run(model.cli, ["fit", "--deposit", str(tmp / "dep" / "deposit.csv"),
                     "--kinematics", str(tmp / "kinematics.json"), "--out", str(tmp / "fit")])
    res = json.loads((tmp / "fit" / "fit.json").read_text())
    assert res["lambda"] == pytest.approx(lam, rel=0.15)
    assert res["pe"] == pytest.approx(pe, rel=0.30)
    lo, hi = res["lambda_ci"]
    assert lo < res["lambda"] < hi
