"""``heapseg run`` end to end on a bundled synthetic experiment, and its failure mode."""

import json
import shutil

import pytest

from heapseg.cli import main as heapseg_main
from heapseg.synthetic.experiment import ExperimentSetup, write_experiment


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    write_experiment(out, ExperimentSetup(n_frames=40, seed=2), progress=False)
    return out


@pytest.fixture(scope="module")
def results(experiment, tmp_path_factory):
    out = tmp_path_factory.mktemp("res")
    assert heapseg_main(["run", str(experiment / "experiment.toml"), "--out", str(out)]) == 0
    return out


def test_run_writes_every_step_and_a_report(results, experiment):
    for rel in ("deposit/deposit.csv", "deposit/deposit.png", "ptv/kinematics.json", "ptv/kinematics.png",
                "ptv/segregation.png", "compare/comparison.json", "compare/comparison.png", "fit/fit.json",
                "report.md", "report.html"):
        assert (results / rel).is_file(), rel
    report = (results / "report.md").read_text()
    for fig in ("deposit/deposit.png", "ptv/kinematics.png", "compare/comparison.png"):
        assert f"]({fig})" in report
    assert report.count("data:image/png;base64,") == 0
    assert (results / "report.html").read_text().count("data:image/png;base64,") >= 5


def test_run_measures_the_synthetic_truth(results, experiment):
    """The chain's numbers against the synthetic experiment's truth (40 frames, so loose bounds)."""
    truth = json.loads((experiment / "truth.json").read_text())
    si = truth["video"]["si"]
    kin = json.loads((results / "ptv" / "kinematics.json").read_text())
    assert kin["units"] == "m,s"
    assert kin["us_inlet"] == pytest.approx(si["us_inlet"], rel=0.05)
    assert kin["L"] == pytest.approx(si["L"], rel=0.05)
    assert kin["delta"] == pytest.approx(si["delta"], rel=0.15)
    cmp = json.loads((results / "compare" / "comparison.json").read_text())
    # theory from the measured kinematics against the measured deposit, which was drawn
    # from model.solve with the video's own Pe and Lambda
    assert cmp["pe"] == pytest.approx(truth["deposit"]["model"]["pe"], rel=0.35)
    assert cmp["rms"] <= 0.06


def test_failed_step_names_step_and_file_and_keeps_earlier_results(experiment, tmp_path, capsys):
    broken = tmp_path / "exp"
    shutil.copytree(experiment, broken)
    (broken / "video.avi").write_bytes(b"this is not a video")
    out = tmp_path / "res"
    assert heapseg_main(["run", str(broken / "experiment.toml"), "--out", str(out)]) != 0
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("heapseg: error: step 'ptv track' failed on ") and "video.avi" in err
    assert (out / "deposit" / "deposit.csv").is_file()      # the earlier step's results are kept
    assert not (out / "ptv").exists() or not any((out / "ptv").iterdir())
    assert not (out / "report.md").exists()
