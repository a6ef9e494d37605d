"""``polarity="auto"`` (the default) finds clear glass: it chooses the radial-symmetry locator
("any") where the blob locator ("bright") misses glass beads, on the references or on the
first frames, keeps "bright" for ceramic-steel, and says which; a reference whose bead
count is far below the other's gets a warning.  Truth: the exact bead centres of the
synthetic video (trajectories.csv.gz), not the locator's own counts."""

import warnings

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from heapseg.experiment import load_experiment
from heapseg.frames import open_video
from heapseg.ptv import TrackParams, track_frames, train_species
from heapseg.ptv.locate import LocateParams, locate_array
from heapseg.ptv.polarity import choose_polarity
from heapseg.ptv.references import _ref_frames
from heapseg.species import SpeciesWarning
from heapseg.synthetic.experiment import ExperimentSetup, write_experiment

D = 10.0


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    root = tmp_path_factory.mktemp("polarity")
    for case in ("glass-steel", "ceramic-steel"):
        write_experiment(root / case, ExperimentSetup(case=case, n_frames=4, seed=1, warmup=0), progress=False)
    return root


def _found(img, polarity, truth):
    """Fraction of the true bead centres with a located feature within 0.3 d."""
    a = locate_array(img, LocateParams(D, polarity=polarity))
    dist, _ = cKDTree(a[:, :2]).query(truth[["x", "y"]].to_numpy())
    return float(np.mean(dist < 0.3 * D))


def _frame0(folder):
    v = open_video(folder / "video.avi")
    return next(iter(v.frames()))[1]


@pytest.mark.parametrize("case, want", [("glass-steel", "any"), ("ceramic-steel", "bright")])
def test_auto_chooses_the_locator_that_finds_the_beads(cases, case, want):
    folder = cases / case
    refs = [_ref_frames(folder / f, 1) for f in ("heavy_ref.png", "light_ref.png")]
    on_refs = choose_polarity(D, heavy_ref=refs[0], light_ref=refs[1])
    on_frames = choose_polarity(D, frames=[_frame0(folder)])
    assert (on_refs.polarity, on_refs.basis) == (want, "references"), on_refs.reason
    assert (on_frames.polarity, on_frames.basis) == (want, "frames"), on_frames.reason
    assert f"-> {want}" in on_refs.reason
    # the truth: the chosen locator finds the light beads of the flowing layer in frame 0
    t = pd.read_csv(folder / "trajectories.csv.gz")
    light = t[(t.frame == 0) & (t.species == "light") & (t.flowing == 1)]
    found = {p: _found(_frame0(folder), p, light) for p in ("bright", "any")}
    assert found[want] > 0.9, found
    if want == "any":      # the blob locator misses clear glass: what auto is for
        assert found["bright"] < 0.8, found


def test_track_frames_default_is_auto_and_records_the_choice(cases):
    folder = cases / "glass-steel"
    t = track_frames(folder / "video.avi", D, workers=0, heavy_ref=folder / "heavy_ref.png",
                     light_ref=folder / "light_ref.png")
    pol = t.attrs["heapseg"]["polarity"]
    assert pol["polarity"] == "any" and pol["basis"] == "references"
    assert pol["counts"]["any"]["light"] > 1.5 * pol["counts"]["bright"]["light"]


def test_a_reference_with_far_fewer_beads_is_warned_about(cases):
    folder = cases / "glass-steel"
    h, lt = folder / "heavy_ref.png", folder / "light_ref.png"
    with pytest.warns(SpeciesWarning, match="light reference yields .* misses light beads"):
        train_species(h, lt, TrackParams(D, polarity="bright"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SpeciesWarning)
        train_species(h, lt, TrackParams(D, polarity="any"))


def test_generated_tomls_name_the_right_polarity(cases):
    assert load_experiment(cases / "glass-steel" / "experiment.toml").video.polarity == "any"
    assert load_experiment(cases / "ceramic-steel" / "experiment.toml").video.polarity == "auto"
    assert TrackParams(D).polarity == "auto"


def test_roi_drops_the_detections_outside_the_polygon(cases):
    """A region of interest (image pixels): every tracked row lies inside it, and the beads
    inside are still found (the counts against the unmasked run in the same polygon)."""
    folder = cases / "ceramic-steel"
    roi = ((0.0, 0.0), (600.0, 0.0), (600.0, 720.0), (0.0, 720.0))
    full = track_frames(folder / "video.avi", D, workers=0)
    part = track_frames(folder / "video.avi", D, workers=0, roi=roi)
    assert part.x.max() <= 600.0 and len(part) > 0
    inside = full[full.x < 600.0 - 2 * D]     # away from the cut (links near it may differ)
    near = part[part.x < 600.0 - 2 * D]
    assert abs(len(near) - len(inside)) <= 0.02 * len(inside), (len(near), len(inside))


@pytest.mark.slow  # two 40-frame tracks (~40 s): the measurement of docs/validation.md
def test_glass_steel_kinematics_auto_against_the_old_default_bright(tmp_path):
    """heap-synth experiment --case glass-steel (40 frames, seed 0), tracked with its references:
    the default (auto -> any) measures delta and D near the truth (delta 0.024 m, D 2.24e-6
    m^2/s, from truth.json); the old default bright, missing glass beads, measures both low."""
    import json

    from heapseg.ptv import track

    root = tmp_path / "gs"
    write_experiment(root, ExperimentSetup(case="glass-steel"), progress=False)
    exp = load_experiment(root / "experiment.toml")
    truth = json.loads((root / "truth.json").read_text())["video"]
    delta_true, d_true = truth["si"]["delta"], truth["si"]["D"]
    kin = {}
    for pol in ("auto", "bright"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # (D's lower-bound and bright's reference-count warnings)
            kin[pol] = track(exp.video.path, 10.0, tmp_path / pol, surface=exp.video.surface, fps=exp.fps,
                             px_size=exp.px_size, params=TrackParams(10.0, polarity=pol),
                             heavy_ref=root / "heavy_ref.png", light_ref=root / "light_ref.png",
                             progress=False).summary
    assert kin["auto"]["polarity"]["polarity"] == "any"  # so auto tracks exactly as "any" by hand
    assert kin["auto"]["delta"] == pytest.approx(delta_true, rel=0.15)
    assert kin["auto"]["D"] == pytest.approx(d_true, rel=0.15)  # +13 % (40 frames, warmed flow)
    assert kin["bright"]["delta"] < 0.95 * kin["auto"]["delta"]
    # bright misses half the glass beads: its D is further from the truth than auto's
    assert abs(kin["bright"]["D"] / d_true - 1) > abs(kin["auto"]["D"] / d_true - 1), (kin["bright"]["D"], kin["auto"]["D"])
