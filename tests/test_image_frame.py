"""Any granular video, tracked in the image frame (``surface=None`` / ``--surface none``)."""

import json

import numpy as np
import pandas as pd
import pytest

from heapseg.errors import InputError
from heapseg.ptv import track, track_frames
from heapseg.ptv.cli import main as ptv_main
from heapseg.ptv.image_frame import NOT_MEASURED, image_field
from heapseg.ptv.run import rebin

#: the cell of discs.mp4 (inner edges of its frame, read off a PNG of frame 0), image pixels
DISCS_ROI = "190,30,1085,30,1085,815,190,815"

#: discs whose centre lies in the cell on frame 0 of discs.mp4, counted by hand (see the test)
DISCS_HAND_COUNT = 72


def _drifting_discs(n_frames=8, shape=(120, 160), d=10.0, step=(1.5, -0.5), seed=3):
    """Bright discs on a dark field, all moving by ``step`` px per frame (x right, y down)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    gx, gy = np.meshgrid(np.arange(20, shape[1] - 30, 2 * d), np.arange(20, shape[0] - 20, 2 * d))
    x0 = gx.ravel() + rng.uniform(-2, 2, gx.size)
    y0 = gy.ravel() + rng.uniform(-2, 2, gy.size)
    frames = []
    for k in range(n_frames):
        img = np.full(shape, 20.0)
        for x, y in zip(x0 + k * step[0], y0 + k * step[1]):
            img += 180 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * (d / 4) ** 2))
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return np.array(frames), len(x0)


def test_image_frame_tracks_the_whole_frame_and_the_field_has_the_drift():
    frames, n = _drifting_discs()
    t = track_frames(frames, 10.0, surface=None, polarity="bright", workers=0)
    assert t.attrs["heapseg"]["frame"] == "image"
    assert t["xs"].isna().all() and t["zs"].isna().all()  # no surface frame without a heap
    # every disc, at every depth of the frame (no band below a surface), followed in every frame
    assert t[t.frame == 0].shape[0] == n
    assert t.groupby("particle").size().eq(len(frames)).sum() == n
    res, rows = image_field([t], t.attrs["heapseg"], 4.0)
    f = res.field
    u = np.average(f["u"], weights=f["n"])
    v = np.average(f["v"], weights=f["n"])
    assert u == pytest.approx(1.5, abs=0.05) and v == pytest.approx(-0.5, abs=0.05)  # px/frame, y down
    assert rows == len(t) and res.to_dict()["heap_kinematics"] == NOT_MEASURED


def test_image_frame_cli_writes_tracks_and_field_and_says_heap_kinematics_are_not_measured(tmp_path, capsys):
    import tifffile

    frames, n = _drifting_discs()
    tifffile.imwrite(tmp_path / "v.tif", frames)
    out = tmp_path / "out"
    assert ptv_main(["track", str(tmp_path / "v.tif"), "--diameter-px", "10", "--surface", "none",
                     "--polarity", "bright", "--workers", "0", "--fps", "100", "--px-size", "1e-4",
                     "--out", str(out)]) == 0
    assert "heap kinematics not measured" in capsys.readouterr().out
    s = json.loads((out / "kinematics.json").read_text())
    assert s["frame"] == "image" and "not measured" in s["heap_kinematics"] and "delta" not in s
    assert s["n_tracks"] == n
    f = pd.read_csv(out / "image_field.csv")
    # 1.5 px/frame at 1e-4 m/px and 100 frames/s: 0.015 m/s along x; -0.005 m/s down the image
    assert np.average(f["u"], weights=f["n"]) == pytest.approx(0.015, rel=0.05)
    assert np.average(f["v"], weights=f["n"]) == pytest.approx(-0.005, rel=0.1)
    assert len(pd.read_parquet(out / "tracks.parquet")) == n * len(frames)
    with pytest.raises(InputError, match="image frame"):
        rebin(out)


def test_discs_mp4_tracks_in_the_image_frame_and_finds_the_hand_counted_discs(shared_data, tmp_path):
    """discs.mp4 (a real quasi-2D packing of bidisperse discs, ~90 and ~110 px across).

    The hand count: frame 0 saved as a PNG and viewed with a 100 px grid; each disc whose
    centre lies inside the cell (the inner edges of its frame, ``DISCS_ROI``) was marked with
    a numbered dot by eye, row by row from the top, and the marked image viewed again to check
    that every disc has one dot and no dot two discs: 72 discs, of which 6 along the left wall
    are partly hidden behind the frame (their centres still inside the cell).  The locator
    (``polarity any``, diameter 95 px) finds 74 on that frame: all 72 and two dots in the
    voids of the packing.  Tolerance: +-5 % of the hand count (68 to 76 discs).
    """
    out = tmp_path / "discs"
    assert ptv_main(["track", str(shared_data / "discs.mp4"), "--diameter-px", "95", "--surface", "none",
                     "--roi", DISCS_ROI, "--frames", "0:6", "--polarity", "any", "--workers", "0",
                     "--bin-x", "1", "--out", str(out)]) == 0
    t = pd.read_parquet(out / "tracks.parquet")
    n0 = int((t.frame == 0).sum())
    assert abs(n0 - DISCS_HAND_COUNT) <= 0.05 * DISCS_HAND_COUNT, n0
    roi = np.array([float(a) for a in DISCS_ROI.split(",")]).reshape(-1, 2)
    assert t.x.between(roi[:, 0].min(), roi[:, 0].max()).all()  # nothing outside the cell
    assert t.y.between(roi[:, 1].min(), roi[:, 1].max()).all()
    s = json.loads((out / "kinematics.json").read_text())
    assert s["frame"] == "image" and s["roi"] == roi.tolist()
    # a nearly static packing: the mean frame-to-frame speed is well below a pixel per frame
    f = pd.read_csv(out / "image_field.csv")
    assert np.hypot(np.average(f.u, weights=f.n), np.average(f.v, weights=f.n)) < 0.5
