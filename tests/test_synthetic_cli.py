"""heap-synth: files written, conventions of truth.json / experiment.toml, determinism, one-line errors."""

import json
import tomllib

import cv2
import numpy as np
import pandas as pd
import pytest

from heapseg.experiment import load_experiment
from heapseg.synthetic.cli import main
from heapseg.synthetic.experiment import dumps_toml

SMALL = ["--width", "400", "--height", "300", "--surface", "20,20,380,150", "--delta", "30",
         "--box-height", "40", "--bins", "10"]

DEPOSIT_KEYS = {"box", "surface", "alpha_deg", "L_px", "bin_edges", "bin_centres", "light_fraction",
                "target", "n_particles"}
VIDEO_KEYS = {"n_frames", "fps", "px_size", "diameter_px", "surface", "alpha_deg", "L_px", "delta_px", "k",
              "us_inlet_px_per_frame", "rise_velocity_px_per_frame", "vertical_rise_px_per_frame",
              "D_px2_per_frame", "S_D_px", "si", "trajectories"}


def test_deposit_writes_images_beads_and_truth(tmp_path):
    out = tmp_path / "dep"
    assert main(["deposit", "--out", str(out), "--seed", "3", "--profile", "logistic:0.5,0.1",
                 "--bit-depth", "16", "--light-dir", "180,60", *SMALL]) == 0
    truth = json.loads((out / "truth.json").read_text())["deposit"]
    assert DEPOSIT_KEYS <= truth.keys()
    # light from the left: the truth says centroids move left, not up or down
    shift = truth["optics"]["centroid_offset_px"]
    assert shift["light"][0] < -0.2 and shift["heavy"][0] < -0.2 and abs(shift["light"][1]) < 1e-9
    for name in ("deposit.png", "heavy_ref.png", "light_ref.png"):
        img = cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED)
        assert img.shape == (300, 400) and img.dtype == np.uint16
    beads = pd.read_csv(out / "beads.csv")
    assert list(beads.columns) == ["x", "y", "diameter_px", "species", "flowing"]
    assert len(beads) == truth["n_particles_total"]
    assert set(beads.species) == {"light", "heavy"}
    assert truth["surface"] == [[20.0, 20.0], [380.0, 150.0]]
    assert len(truth["light_fraction"]) == 10 and sum(truth["n_particles"]) == truth["n_particles_box"]


def test_deposit_same_seed_same_bytes(tmp_path):
    for name in ("a", "b", "c"):
        seed = "9" if name != "c" else "10"
        assert main(["deposit", "--out", str(tmp_path / name), "--seed", seed, *SMALL]) == 0
    for f in ("deposit.png", "heavy_ref.png", "light_ref.png", "truth.json", "beads.csv"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    assert (tmp_path / "a" / "deposit.png").read_bytes() != (tmp_path / "c" / "deposit.png").read_bytes()


def test_experiment_complete_and_readable(tmp_path):
    out = tmp_path / "demo"
    assert main(["experiment", "--out", str(out), "--frames", "3", "--format", "png"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"deposit.png", "heavy_ref.png", "light_ref.png", "video", "trajectories.csv.gz", "truth.json",
            "experiment.toml"} <= names
    assert len(list((out / "video").glob("frame_*.png"))) == 3
    truth = json.loads((out / "truth.json").read_text())
    assert DEPOSIT_KEYS <= truth["deposit"].keys() and VIDEO_KEYS <= truth["video"].keys()
    raw = tomllib.loads((out / "experiment.toml").read_text())
    exp = load_experiment(out / "experiment.toml")
    assert exp.deposit.image.is_file() and exp.deposit.heavy_ref.is_file() and exp.video.path.is_dir()
    # the TOML describes the same set-up as the truth
    np.testing.assert_allclose(np.array(exp.deposit.box), truth["deposit"]["box"])
    assert exp.deposit.surface == tuple(c for p in truth["deposit"]["surface"] for c in p)
    assert exp.deposit.height == pytest.approx(truth["deposit"]["box"][3][1] - truth["deposit"]["box"][0][1])
    assert exp.px_size == truth["video"]["px_size"] and exp.fps == truth["video"]["fps"]
    assert exp.feed_rate == pytest.approx(truth["video"]["si"]["q"])
    assert exp.video.diameter_px == truth["video"]["diameter_px"] and exp.video.frames == "0:3"
    assert (exp.light, exp.heavy) == ("ceramic", "steel")
    assert exp.density_ratio == pytest.approx(7840 / 4170) and exp.diameter == pytest.approx(3e-3, rel=1e-12)
    # the deposit is drawn with the Pe and Lambda of the video's own kinematics (self-consistent)
    si = truth["video"]["si"]
    assert raw["model"]["pe"] == pytest.approx(2 * si["q"] * si["delta"] / (si["D"] * si["L"]))
    assert raw["model"]["lam"] == pytest.approx(si["S_D"] * si["L"] / si["delta"] ** 2)
    # the paper case's kinematics in pixels: q = 0.0036 m^2/s at 3e-4 m/px, 400 frames/s
    assert truth["video"]["si"]["q"] == pytest.approx(0.0036, rel=1e-9)
    assert truth["video"]["si"]["S_D"] == pytest.approx(0.15e-3) and truth["video"]["si"]["D"] == pytest.approx(2.17e-6)


@pytest.mark.parametrize("argv, needle", [
    (["deposit", "--diameter", "-3"], "--diameter"),
    (["deposit", "--profile", "missing.csv"], "missing.csv"),
    (["deposit", "--box-height", "900"], "outside"),
    (["deposit", "--surface", "500,20,100,200"], "upstream"),
    (["deposit", "--light", "gold"], "--light"),
    (["video", "--bit-depth", "16", "--format", "avi"], "8-bit"),
    (["experiment", "--case", "brass-steel"], "--case"),
    (["experiment", "--bit-depth", "16"], "8-bit"),
])
def test_bad_input_one_line_and_nothing_written(tmp_path, capsys, argv, needle):
    out = tmp_path / "o"
    rc = main([argv[0], "--out", str(out), *argv[1:]])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def test_help_explains(capsys):
    assert main(["deposit", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--profile" in text and "px" in text and "model:PE,LAM" in text


def test_toml_writer_round_trip():
    data = {"name": 'a "quoted" name', "camera": {"px_size": 3e-4, "fps": 400.0},
            "deposit": {"box": [[1.0, 2.0], [3.0, 4.5]], "bins": 20, "ok": True, "image": "d.png"}}
    back = tomllib.loads(dumps_toml(data))
    assert back == data
    assert tomllib.loads(dumps_toml({"t": {"d": 0.1 + 0.2}}))["t"]["d"] == 0.1 + 0.2  # exact


def test_experiment_light_look_and_diameter_in_metres(tmp_path):
    """``--light glass`` draws the light beads as clear glass (the toml then names polarity
    any; the physics stays the case's); ``--diameter`` is metres, ``--diameter-px`` pixels."""
    import json
    import tomllib

    from heapseg.synthetic.cli import main

    out = tmp_path / "e"
    assert main(["experiment", "--out", str(out), "--case", "ceramic-steel", "--light", "glass", "--frames", "3",
                 "--diameter", "0.0036", "--px-size", "3e-4"]) == 0
    t = tomllib.loads((out / "experiment.toml").read_text())
    truth = json.loads((out / "truth.json").read_text())
    assert t["video"]["diameter_px"] == pytest.approx(12.0)  # 3.6 mm at 0.3 mm/px
    assert t["particles"]["diameter"] == pytest.approx(0.0036)
    assert t["video"]["polarity"] == "any"  # the glass look
    assert t["particles"]["density_light"] == pytest.approx(4170.0)  # ceramic's density: the case's physics
    assert truth["video"]["diameter_px"] == pytest.approx(12.0)
    out2 = tmp_path / "p"  # the same case in its own look (ceramic), the diameter in pixels
    assert main(["experiment", "--out", str(out2), "--case", "ceramic-steel", "--frames", "3",
                 "--diameter-px", "12"]) == 0
    assert tomllib.loads((out2 / "experiment.toml").read_text())["video"]["diameter_px"] == pytest.approx(12.0)
    # clear glass (a bright rim around the dark backdrop) is darker on average than matte white ceramic
    glass = cv2.imread(str(out / "light_ref.png"), cv2.IMREAD_GRAYSCALE).mean()
    ceramic = cv2.imread(str(out2 / "light_ref.png"), cv2.IMREAD_GRAYSCALE).mean()
    assert glass < 0.8 * ceramic, (glass, ceramic)
    # 10 given as metres is no bead: one line naming the px option
    assert main(["experiment", "--out", str(tmp_path / "x"), "--frames", "3", "--diameter", "10"]) == 2
