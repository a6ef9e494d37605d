"""Experiment description parsing and the chain's step list (heapseg.experiment, heapseg.pipeline)."""

import textwrap

import pytest

from heapseg.errors import InputError
from heapseg.experiment import load_experiment
from heapseg.pipeline import _c_feed, _video_params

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
    # typed parameters of the steps: the video's diameter, default polarity, no c0 stated
    p = _video_params(exp)
    assert p.diameter_px == 10.0 and p.polarity == "bright" and p.background is None
    assert _c_feed(exp) is None


def test_polarity_background_and_c0_reach_the_steps(tmp_path):
    (tmp_path / "bg.png").write_bytes(b"")
    text = GOOD.replace("diameter_px = 10.0", 'diameter_px = 10.0\npolarity = "both"\nbackground = "bg.png"')
    exp = load_experiment(_write(tmp_path, text.replace("density_heavy = 7840.0", "density_heavy = 7840.0\nc0 = 0.3")))
    p = _video_params(exp)
    assert p.polarity == "both" and p.background == str(tmp_path / "bg.png")
    assert _c_feed(exp) == 0.3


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
