"""Silent nonsense: physically implausible kinematics are warned about (heap-ptv track,
heapseg run) or, off by orders of magnitude, refused (heap-model compare); the checks are pure
functions of the summary (heapseg/sanity.py), tested here on the numbers the issue reports."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.model.cli import main as model_main
from heapseg.ptv.cli import main as ptv_main
from heapseg.sanity import (bead_spacing, gross_errors, kinematics_warnings, spacing_warning)

#: the clean 30-frame synthetic video's summary (px,frame), as heap-ptv track reports it
GOOD = {"units": "px,frame", "diameter": 10.0, "diameter_px": 10.0, "rise_velocity": 0.111, "delta": 78.35,
        "k": 2.25, "us_inlet": 4.17, "L": 1053.5, "q": 126.9, "D": 0.0085}


def _with(**kw):
    return {**GOOD, **kw}


def test_a_good_summary_is_not_questioned():
    assert kinematics_warnings(GOOD) == []
    si = {"units": "m,s", "px_size": 3e-4, "fps": 400.0, "diameter": 0.003, "diameter_px": 10.0, "delta": 0.024,
          "L": 0.40, "q": 0.0035, "D": 2.24e-6, "k": 2.3, "us_inlet": 0.37, "rise_velocity": 0.0087}
    assert kinematics_warnings(si) == [] and gross_errors(si) == []


@pytest.mark.parametrize("change, fragment", [
    ({"us_inlet": 2.3e-5, "rise_velocity": -2.5e-5, "L": float("nan")}, "barely move"),     # static video
    ({"us_inlet": 2.3e-5}, "static video"),
    ({"rise_velocity": -0.111}, "surface sinks"),                                            # time-reversed
    ({"k": -0.45}, "grows with depth"),
    ({"us_inlet": 8.4}, "more than half a bead diameter"),
    ({"delta": 22.7, "diameter": 30.0, "diameter_px": 30.0}, "bead diameters"),     # diameter_px x3: delta -71 %
    ({"delta": 700.0}, "bead diameters"),
    ({"D": 50.0}, "gamma_dot d^2"),
    ({"L": float("nan")}, "length L could not be measured"),                                 # line in the air
    ({"species_model": {"cv_accuracy": 0.58}}, "barely tells the references apart"),          # same references
])
def test_implausible_kinematics_are_named(change, fragment):
    msgs = kinematics_warnings(_with(**change))
    assert any(fragment in m for m in msgs), msgs
    assert all("\n" not in m for m in msgs)


def test_bead_spacing_against_diameter_px():
    g = np.stack(np.meshgrid(np.arange(20) * 10.0, np.arange(10) * 10.0), -1).reshape(-1, 2)  # 10 px lattice
    s = bead_spacing(g)
    assert s == pytest.approx(10.0)
    assert spacing_warning(s, 10.0) is None and spacing_warning(s, 13.0) is None
    assert "factor 1.5" in spacing_warning(s, 30.0)          # diameter_px 3x too large
    assert "factor 1.5" in spacing_warning(s, 3.3)           # 3x too small
    assert "background" in spacing_warning(25.0, 10.0)       # resting beads hidden by a --background
    assert bead_spacing(g[:5]) is None


@pytest.fixture(scope="module")
def kin_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("kin")
    base = {"units": "m,s", "delta": 0.024, "L": 0.40, "q": 0.0035, "D": 2.24e-6, "k": 2.3, "S_D": 2.9e-4,
            "diameter": 0.003}
    (d / "good.json").write_text(json.dumps(base))
    (d / "delta_mm.json").write_text(json.dumps({**base, "delta": 24.0}))
    (d / "delta_mm_nodiam.json").write_text(json.dumps({k: v for k, v in {**base, "delta": 24.0}.items()
                                                       if k != "diameter"}))
    x = (np.arange(20) + 0.5) / 20
    (d / "dep.csv").write_text("x_norm,c_light\n" + "".join(f"{v},{0.3 + 0.4 * v}\n" for v in x))
    return d


@pytest.mark.parametrize("name, code, fragments", [
    ("good.json", 0, ()),
    ("delta_mm.json", 2, ("delta = 24 m", "bead diameters", "units")),
    ("delta_mm_nodiam.json", 2, ("delta = 24 m", "deeper than the layer is long")),
])
def test_compare_refuses_a_unit_slip_in_kinematics(kin_files, tmp_path, capfd, name, code, fragments):
    rc = model_main(["compare", "--deposit", str(kin_files / "dep.csv"), "--kinematics", str(kin_files / name),
                     "--out", str(tmp_path / "o")])
    err = capfd.readouterr().err
    assert rc == code, err
    if code == 2:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and all(f in lines[0] for f in fragments), err
        assert not (tmp_path / "o").exists()


def test_gross_errors_directly():
    with pytest.raises(AssertionError):
        assert gross_errors({"units": "m,s", "delta": 0.024, "L": 0.4, "diameter": 0.003})
    assert gross_errors({"units": "m,s", "delta": 0.024, "L": 0.4, "D": 2.2, "q": 0.0035})   # D in mm^2/s


def _one_line_refusal(capfd, rc, *fragments):
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert all(f in lines[0] for f in fragments), lines[0]
    assert "Traceback" not in err


def test_predict_refuses_a_layer_deeper_than_the_heap(tmp_path, capfd):
    rc = model_main(["predict", "--density-ratio", "3.04", "--diameter", "0.003", "--feed-rate", "0.0035",
                     "--diffusivity", "2.24e-6", "--length", "0.4", "--depth", "4", "--out", str(tmp_path / "o")])
    _one_line_refusal(capfd, rc, "--depth 4 m", "--length 0.4 m")
    assert not (tmp_path / "o").exists()


def test_ptv_segregation_refuses_a_density_ratio_below_one(tmp_path, capfd):
    _one_line_refusal(capfd, ptv_main(["segregation", str(tmp_path), "--density-ratio", "0.5"]),
                      "--density-ratio = 0.5 < 1")


def test_ptv_track_refuses_a_surface_line_0_01_px_long(tmp_path, capfd):
    v = tmp_path / "v.avi"
    v.write_bytes(b"\0" * 100)
    out = tmp_path / "o"
    rc = ptv_main(["track", str(v), "--diameter-px", "10", "--surface", "100,80,100.01,80", "--workers", "0",
                   "--out", str(out)])
    _one_line_refusal(capfd, rc, "--surface line is 0.01 px long")
    assert not out.exists()


# --- input paths: FIFO, permission, over-long --------------------------------------------------

def _track(path, out):
    return ["track", str(path), "--diameter-px", "10", "--surface", "auto", "--workers", "0", "--out", str(out)]


def test_a_fifo_as_the_video_is_refused_not_hung(tmp_path, capfd):
    fifo = tmp_path / "video.avi"
    os.mkfifo(fifo)
    _one_line_refusal(capfd, ptv_main(_track(fifo, tmp_path / "o")), "is a FIFO", "regular file")
    assert not (tmp_path / "o").exists()


def test_permission_denied_is_not_called_not_a_video(tmp_path, capfd, monkeypatch):
    """(root reads everything: the open is made to raise PermissionError as it would for a user)"""
    import heapseg.inputs as inputs

    v = tmp_path / "video.avi"
    v.write_bytes(b"RIFF....AVI ")

    def denied(p):
        raise PermissionError(13, "Permission denied", str(p))

    monkeypatch.setattr(inputs, "_open_probe", denied)
    _one_line_refusal(capfd, ptv_main(_track(v, tmp_path / "o")), "video: permission denied", "video.avi")
    assert inputs.permission_message("image", "x.png") == \
        "image: permission denied: cannot read x.png (check the file's owner and mode)"


def test_a_5000_character_path_is_a_user_error(tmp_path, capfd):
    long = tmp_path / ("a" * 5000 + ".avi")
    _one_line_refusal(capfd, ptv_main(_track(long, tmp_path / "o")), "video", "too long")
    long2 = tmp_path / "/".join(["b" * 200] * 25) / "v.png"
    from heapseg.imaging.cli import main as imaging_main

    rc = imaging_main(["profile", str(long2), "--heavy-ref", str(long2), "--light-ref", str(long2),
                       "--box", "0,0,1,0,1,1,0,1", "--out", str(tmp_path / "o2")])
    err = capfd.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "internal error" not in err, err
