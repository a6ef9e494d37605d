"""Issue 16 wiring: the reference-trained species classifier in tracking and in ``heapseg run``.

A glass-steel synthetic heap video (``synthetic.looks`` "steel-clearglass-dark-frontal": clear
glass showing the dark backdrop through it, with a rim and a caustic, against steel) is tracked
with and without pure reference stills rendered in the same look (other beads, other backdrop
texture).  Truth: every tracked detection is matched to the nearest rendered bead centre.
"""

import json
import os
import warnings

import numpy as np
import pytest
from scipy.spatial import cKDTree

import heapseg
from heapseg.errors import InputError
from heapseg.ptv import track_frames
from heapseg.species import SpeciesWarning
from heapseg.synthetic.experiment import ExperimentSetup, write_experiment
from heapseg.synthetic.looks import LOOKS, look_style, render_pure
from heapseg.synthetic.video import HeapVideo

# one worker runs this module: its module fixtures render/track once, not once per worker
pytestmark = pytest.mark.xdist_group("species_wiring")

D = 10.0
LOOK = "steel-clearglass-dark-frontal"
SHAPE = (300, 360)
N = 30


@pytest.fixture(scope="module")
def glass_steel():
    lk = LOOKS[LOOK]
    video = HeapVideo.fitting(N, shape=SHAPE, diameter_px=D, us_inlet=4.0, delta=50.0, D=0.08, sd=1.0,
                              heavy_material=lk.heavy, light_material=lk.light,
                              style=look_style(LOOK, SHAPE, seed=101), seed=3)
    states = list(video.states(0, N))
    frames = np.stack([video.render(st) for st in states])
    heavy = render_pure(LOOK, "heavy", shape=SHAPE, seed=41)[0]
    light = render_pure(LOOK, "light", shape=SHAPE, seed=42)[0]
    return video, states, frames, heavy, light


def _matched(tracks, states):
    """(labelled species, true species) of the detections within 0.3 d of a rendered bead."""
    got, true = [], []
    for st in states:
        g = tracks[tracks["frame"] == st.frame]
        if not len(g):
            continue
        dd, j = cKDTree(np.c_[st.x, st.y]).query(g[["x", "y"]].to_numpy())
        m = dd < 0.3 * D
        got.append(g["species"].to_numpy()[m].astype(str))
        true.append(np.where(st.light[j[m]], "light", "heavy"))
    return np.concatenate(got), np.concatenate(true)


def _track(glass_steel, **kw):
    video, states, frames, heavy, light = glass_steel
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SpeciesWarning)
        t = track_frames(frames, D, surface=video.surface, polarity="both", workers=0, c0=0.5, **kw)
    return t, [w for w in caught if issubclass(w.category, SpeciesWarning)]


@pytest.mark.parametrize("every", [1, 3])
def test_references_label_the_tracked_glass_steel_beads(glass_steel, every):
    video, states, frames, heavy, light = glass_steel
    t, warned = _track(glass_steel, heavy_ref=heavy, light_ref=light, label_every=every)
    got, true = _matched(t, states)
    assert len(got) > 0.9 * len(t)           # the detections are beads
    assert np.mean(got == true) >= 0.97
    assert 0.3 < np.mean(true == "light") < 0.7  # both species are there to be told apart
    # "both" finds ~60 % of the clear-glass reference beads: the one warning is the count's
    assert [str(w.message).split(" (")[0] for w in warned] == \
        ["the light reference yields 62% of the heavy reference's bead density"], [str(w.message) for w in warned]
    sm = t.attrs["heapseg"]["species_model"]
    assert sm["kind"] == "references" and sm["cv_accuracy"] >= 0.97
    assert sm["n_train"]["heavy"] > 100 and sm["n_train"]["light"] > 100
    assert sm["reliability"] and sm["label_every"] == every
    # one label per track, and its calibrated probability of being light on every row
    assert (t.groupby("particle")["species"].nunique() == 1).all()
    assert (t.groupby("particle")["p_light"].nunique() == 1).all()
    np.testing.assert_array_equal(t["p_light"] > 0.5, t["species"] == "light")
    np.testing.assert_allclose(t["species_conf"], np.maximum(t["p_light"], 1 - t["p_light"]), atol=1e-4)


def test_without_references_the_wrong_labels_come_with_one_warning_line(glass_steel):
    video, states, frames, heavy, light = glass_steel
    t, warned = _track(glass_steel)
    got, true = _matched(t, states)
    assert np.mean(got == true) < 0.95        # the threshold fails on this look (issue 16) ...
    assert len(warned) == 1                   # ... and says so, in one line
    msg = str(warned[0].message)
    assert "\n" not in msg and "c0" in msg and "reference" in msg
    sm = t.attrs["heapseg"]["species_model"]
    assert sm["kind"] == "threshold" and sm["warning"] == msg and sm["checks"]["ok"] is False


def test_references_must_come_in_pairs(glass_steel):
    video, states, frames, heavy, light = glass_steel
    with pytest.raises(InputError, match="both"):
        track_frames(frames, D, surface=video.surface, workers=0, heavy_ref=heavy)


def test_heap_ptv_track_with_references_writes_the_accuracy(glass_steel, tmp_path, capsys):
    import cv2
    import tifffile

    from heapseg.ptv.cli import main

    video, states, frames, heavy, light = glass_steel
    tifffile.imwrite(tmp_path / "v.tif", frames)
    cv2.imwrite(str(tmp_path / "h.png"), heavy)
    cv2.imwrite(str(tmp_path / "l.png"), light)
    surf = ",".join(f"{v:g}" for v in video.surface)
    rc = main(["track", str(tmp_path / "v.tif"), "--diameter-px", "10", "--surface", surf, "--polarity", "both",
               "--workers", "0", "--heavy-ref", str(tmp_path / "h.png"), "--light-ref", str(tmp_path / "l.png"),
               "--out", str(tmp_path / "o")])
    assert rc == 0
    kin = json.loads((tmp_path / "o" / "kinematics.json").read_text())
    assert kin["species_model"]["cv_accuracy"] >= 0.97
    assert "cross-validated accuracy" in capsys.readouterr().out
    rc = main(["track", str(tmp_path / "v.tif"), "--diameter-px", "10", "--surface", surf, "--workers", "0",
               "--heavy-ref", str(tmp_path / "missing.png"), "--light-ref", str(tmp_path / "l.png"),
               "--out", str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert rc == 2 and "missing.png" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def synth_experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    write_experiment(out, ExperimentSetup(n_frames=30, seed=5), progress=False)
    return out


def test_heapseg_run_labels_with_the_deposit_references(synth_experiment, tmp_path):
    res = heapseg.run_experiment(synth_experiment / "experiment.toml", tmp_path / "r", fit=False,
                                 log=open(os.devnull, "w"))
    kin = json.loads((tmp_path / "r" / "ptv" / "kinematics.json").read_text())
    sm = kin["species_model"]
    assert sm["kind"] == "references" and sm["cv_accuracy"] >= 0.97
    # the labels against the experiment's exact trajectories
    import pandas as pd

    tracks, traj = res.tracks, pd.read_csv(synth_experiment / "trajectories.csv.gz")
    got, true = [], []
    for f, g in tracks.groupby("frame"):
        tt = traj[traj.frame == f]
        dd, j = cKDTree(tt[["x", "y"]].to_numpy()).query(g[["x", "y"]].to_numpy())
        m = dd < 3.0
        got.append(g["species"].to_numpy()[m].astype(str))
        true.append(tt["species"].to_numpy()[j[m]])
    assert np.mean(np.concatenate(got) == np.concatenate(true)) >= 0.97
    report = (tmp_path / "r" / "report.md").read_text()
    assert f"{100 * sm['cv_accuracy']:.2f} %" in report and "species labelling accuracy" in report


def test_video_references_in_the_toml_are_checked(synth_experiment, tmp_path):
    from heapseg.experiment import load_experiment

    toml = (synth_experiment / "experiment.toml").read_text()
    p = synth_experiment / "e_refs.toml"  # (beside the experiment's files: relative paths)
    p.write_text(toml.replace("[video]", '[video]\nheavy_ref = "nope.png"\nlight_ref = "light_ref.png"'))
    with pytest.raises(InputError, match=r"\[video\] heavy_ref.*nope.png"):
        load_experiment(p)
    p.write_text(toml.replace("[video]", '[video]\nheavy_ref = "light_ref.png"\nlight_ref = "heavy_ref.png"'))
    assert load_experiment(p).video is not None
    p.write_text(toml.replace("[video]", '[video]\nlight_ref = "light_ref.png"'))
    with pytest.raises(InputError, match="both heavy_ref and light_ref"):
        load_experiment(p)
    p.write_text(toml.replace("[video]", '[video]\nheavy_ref = "light_ref.png"\nlight_ref = "heavy_ref.png"'))
    from heapseg.chain import _species_refs

    h, lt = _species_refs(load_experiment(p))   # the [video] pair wins over the deposit's
    assert (h.name, lt.name) == ("light_ref.png", "heavy_ref.png")
    h, lt = _species_refs(load_experiment(synth_experiment / "experiment.toml"))
    assert (h.name, lt.name) == ("heavy_ref.png", "light_ref.png")


def test_report_shows_the_species_warning_without_references(tmp_path):
    from types import SimpleNamespace

    from heapseg.report import write_report

    (tmp_path / "ptv").mkdir()
    msg = "species labels without references may be wrong: the classes do not separate"
    (tmp_path / "ptv" / "kinematics.json").write_text(json.dumps(
        {"units": "px,frame", "species_model": {"kind": "threshold", "warning": msg, "checks": {"ok": False}}}))
    exp = SimpleNamespace(source="e.toml", name="x", px_size=None, fps=None, diameter=None, light="glass",
                          heavy="steel", density_ratio=None, c0=0.5)
    md = write_report(exp, tmp_path).read_text()
    assert msg in md and "no references" in md


def test_polarity_any_tracks_glass_as_well_as_steel(glass_steel):
    """The tracker with the polarity-free locator and references: glass beads are found as often
    as steel ones (the band-pass "both" misses a third or more of each on this look), and
    labelled right."""
    video, states, frames, heavy, light = glass_steel
    t = track_frames(frames, D, surface=video.surface, polarity="any", workers=0, c0=0.5,
                     heavy_ref=heavy, light_ref=light)
    got, true = _matched(t, states)
    assert np.mean(got == true) >= 0.97
    rec = {True: [], False: []}
    for st in states:
        g = t[t["frame"] == st.frame]
        if not len(g):
            continue
        dd, _ = cKDTree(g[["x", "y"]].to_numpy()).query(np.c_[st.x, st.y])
        near = dd < 1.5 * D  # the beads of the tracked band
        for sp in (True, False):
            rec[sp].append(np.mean(dd[near & (st.light == sp)] < 0.3 * D))
    glass, steel = np.mean(rec[True]), np.mean(rec[False])
    assert glass >= 0.8 and steel >= 0.8 and abs(glass - steel) <= 0.1, (glass, steel)
