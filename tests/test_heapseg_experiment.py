"""Experiment description parsing and the chain's step list (heapseg.experiment, heapseg.pipeline)."""

import textwrap

import pytest

from heapseg.errors import InputError
from heapseg.experiment import load_experiment
from heapseg.pipeline import StepFailed, Step, _run, build_steps

GOOD = """
name = "test"
[camera]
px_size = 3.0e-4
fps = 400.0
[particles]
diameter = 0.003
density_light = 2580.0
density_heavy = 7840.0
[deposit]
image = "deposit.png"
heavy_ref = "h.png"
light_ref = "l.png"
surface = [100.0, 80.0, 900.0, 371.0]
below = 40.0
height = 120.0
[video]
path = "video.avi"
diameter_px = 10.0
"""


def _write(tmp_path, text):
    p = tmp_path / "experiment.toml"
    p.write_text(textwrap.dedent(text))
    return p


def test_load_experiment_resolves_paths_and_ratio(tmp_path):
    exp = load_experiment(_write(tmp_path, GOOD))
    assert exp.deposit.image == tmp_path / "deposit.png"
    assert exp.density_ratio == pytest.approx(7840 / 2580)
    assert exp.video.surface == "auto"
    names = [s.name for s in build_steps(exp, tmp_path / "out")]
    assert names == ["imaging profile", "ptv track", "ptv segregation", "model compare", "model fit"]
    track = build_steps(exp, tmp_path / "out")[1]
    assert "--fps" in track.args and "--px-size" in track.args


@pytest.mark.parametrize("bad, fragment", [
    (GOOD.replace("px_size = 3.0e-4", "px_size = -1.0"), "px_size"),
    (GOOD.replace('surface = [100.0, 80.0, 900.0, 371.0]', 'surface = [1.0, 2.0]'), "surface"),
    (GOOD.replace('below = 40.0\n', ''), "below"),
    ("name = 'x'\n", "nothing to analyse"),
    ("name = \n", "not a valid TOML"),
])
def test_load_experiment_rejects_bad_files(tmp_path, bad, fragment):
    with pytest.raises(InputError, match=fragment):
        load_experiment(_write(tmp_path, bad))


def test_failed_step_names_step_and_file(tmp_path):
    step = Step("model predict", "heapseg.model", ("predict", "--pe", "-1", "--lambda", "0.2", "--out", str(tmp_path / "o")),
                tmp_path / "input.csv", tmp_path / "o")
    with pytest.raises(StepFailed) as err:
        _run(step, log=open("/dev/null", "w"))
    msg = str(err.value)
    assert "model predict" in msg and "input.csv" in msg and "\n" not in msg
