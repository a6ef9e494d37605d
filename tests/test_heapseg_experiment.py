"""Experiment description parsing and validation, and the chain's step list (heapseg.experiment,
heapseg.pipeline; issue 15 item 4: validated before any step runs, messages in TOML terms)."""

import textwrap

import cv2
import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.experiment import load_experiment
from heapseg.chain import _c_feed, _video_params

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
    """The TOML plus the files it names (1000x540 stills, a 3-frame video)."""
    img = np.zeros((540, 1000), np.uint8)
    for name in ("deposit.png", "h.png", "l.png"):
        if not (tmp_path / name).exists():
            cv2.imwrite(str(tmp_path / name), img)
    if not (tmp_path / "video.avi").exists():
        vw = cv2.VideoWriter(str(tmp_path / "video.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 30, (1000, 540),
                             isColor=False)
        for _ in range(3):
            vw.write(img)
        vw.release()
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
    assert p.diameter_px == 10.0 and p.polarity == "auto" and p.background is None  # auto: chosen on the data
    assert _c_feed(exp) is None


def test_polarity_background_and_c0_reach_the_steps(tmp_path):
    (tmp_path / "bg.png").write_bytes(b"")
    text = GOOD.replace("diameter_px = 10.0", 'diameter_px = 10.0\npolarity = "both"\nbackground = "bg.png"')
    exp = load_experiment(_write(tmp_path, text.replace("density_heavy = 7840.0", "density_heavy = 7840.0\nc0 = 0.3")))
    p = _video_params(exp)
    assert p.polarity == "both" and p.background == str(tmp_path / "bg.png")
    assert _c_feed(exp) == 0.3
    # "any" (radial symmetry of the edges: clear glass next to steel) reaches the tracker too;
    # an unknown one is refused with the choices named
    p = _video_params(load_experiment(_write(tmp_path, text.replace('polarity = "both"', 'polarity = "any"'))))
    assert p.polarity == "any"
    with pytest.raises(InputError, match='"any"'):
        load_experiment(_write(tmp_path, text.replace('polarity = "both"', 'polarity = "glass"')))
    # the link memory reaches the tracker; unset, the tracker's default holds
    assert _video_params(load_experiment(_write(tmp_path, text + "link_memory = 2\n"))).memory == 2
    assert _video_params(exp).memory == 0
    # so does gap closing
    assert _video_params(load_experiment(_write(tmp_path, text + "close_gaps = 2\n"))).close_gaps == 2
    assert _video_params(exp).close_gaps == 0
    # and the segregation step's drift estimator
    assert load_experiment(_write(tmp_path, text + 'segregation_drift = "lag"\n')).video.segregation_drift == "lag"
    assert exp.video.segregation_drift == "auto"


@pytest.mark.parametrize("bad, fragment", [
    (GOOD.replace("px_size = 3.0e-4", "px_size = -1.0"), "px_size"),
    (GOOD.replace('surface = [100.0, 80.0, 900.0, 371.0]', 'surface = [1.0, 2.0]'), "surface"),
    (GOOD.replace('below = 40.0\n', ''), "below"),
    ("name = 'x'\n", "nothing to analyse"),
    ("name = \n", "not a valid TOML"),
    # issue 15: unknown keys name the key and the nearest valid one
    (GOOD.replace("px_size = 3.0e-4", "pxsize = 3.0e-4"), r"unknown key \[camera\] pxsize \(did you mean px_size\?\)"),
    (GOOD.replace("[particles]", "[particle]"), r"unknown section \[particle\] \(did you mean \[particles\]\?\)"),
    (GOOD, None),
    (GOOD.replace("below = 40.0", "bellow = 40.0"), r"\[deposit\] bellow \(did you mean below\?\)"),
    # required sections and types
    (GOOD.replace("[camera]\npx_size = 3.0e-4\nfps = 400.0\n", ""), r"missing section \[camera\]"),
    (GOOD.replace("fps = 400.0", ""), r"missing \[camera\] fps"),
    (GOOD.replace("px_size = 3.0e-4", 'px_size = "0.3 mm"'), r"\[camera\] px_size must be a finite number"),
    (GOOD.replace("diameter_px = 10.0", ""), r"missing \[video\] diameter_px"),
    (GOOD.replace('image = "deposit.png"', 'image = "nowhere.png"'), r"\[deposit\] image: file not found"),
    (GOOD.replace('[video]\n', '[video]\nframes = "40:10"\n'), r"\[video\] frames"),
    (GOOD.replace('[video]\n', '[video]\nframes = "1:10"\n'), r"\[video\] frames = '1:10' reaches past the end of video.avi, which has 3 frames"),
    # physical plausibility
    (GOOD.replace("2580.0", "9000.0"), r"density_light = 9000 must be smaller than density_heavy = 7840.*wrong order"),
    (GOOD.replace("density_light = 2580.0", "density_light = 2.58"), r"density_light = 2.58 is not plausible.*g/cm\^3"),
    (GOOD.replace("[900.0, 371.0]", "[100.01, 80.0]").replace("[100.0, 80.0, 900.0, 371.0]", "[100.0, 80.0, 100.01, 80.0]"),
     r"\[deposit\] surface is a line 0.01 px long"),
    (GOOD.replace("[100.0, 80.0, 900.0, 371.0]", "[900.0, 371.0, 100.0, 80.0]"), r"upstream .* first"),
    (GOOD.replace("[100.0, 80.0, 900.0, 371.0]", "[100.0, 80.0, 1900.0, 371.0]"), r"outside the 1000x540 px image"),
    (GOOD.replace("height = 120.0", "height = 400.0"), r"below the 540 px high image"),
    (GOOD.replace("px_size = 3.0e-4", "px_size = 1.0e-4"), r"diameter_px = 10 but \[particles\] diameter / \[camera\] px_size"),
    (GOOD.replace("px_size = 3.0e-4", "px_size = 0.3"), r"\[camera\] px_size = 0.3 is not plausible"),
    (GOOD + "[flow]\nfeed_rate = -0.0035\n", r"\[flow\] feed_rate must be > 0"),
    (GOOD + "[flow]\nfeed_rate = 35.0\n", r"\[flow\] feed_rate = 35 is not plausible.*cm\^2/s"),
    (GOOD + "link_memory = -1\n", r"\[video\] link_memory must be a whole number of frames"),
    (GOOD + "link_memory = 1.5\n", r"\[video\] link_memory must be a whole number of frames"),
    (GOOD + "close_gaps = -2\n", r"\[video\] close_gaps must be a whole number of frames"),
    (GOOD + 'segregation_drift = "sideways"\n', r"\[video\] segregation_drift must be one of 'auto', 'fick', 'lag', 'flux'"),
])
def test_load_experiment_rejects_bad_files(tmp_path, bad, fragment):
    if fragment is None:                      # (the unchanged file is accepted)
        load_experiment(_write(tmp_path, bad))
        return
    with pytest.raises(InputError, match=fragment) as err:
        load_experiment(_write(tmp_path, bad))
    msg = str(err.value)
    assert "\n" not in msg and "--" not in msg.split(": ", 1)[1]    # one line, TOML terms, no CLI flags

