"""Issue 16 item 4: the segregation interval includes the labelling uncertainty.

Tracks from the segregation simulator of ``test_ptv_segregation`` (set S_D = 0.4 px, exact
species known).  Labels are degraded as a calibrated labeller would degrade them: each track's
label is flipped with probability 0.2, independently of its species and motion, and its
``p_light`` says so (0.8 for a track labelled light, 0.2 for one labelled heavy: the
probability under equal priors, which is how ``species`` reports it).
"""

import numpy as np
import pandas as pd
import pytest

from heapseg.segregation import measure_segregation
from test_ptv_segregation import simulate_tracks

# one worker runs this module: its module fixtures render/track once, not once per worker
pytestmark = pytest.mark.xdist_group("species_interval")

N_BOOT = 100


@pytest.fixture(scope="module")
def runs():
    df, kin = simulate_tracks(3000, sd=0.4, seed=1)
    is_light = df["species"].to_numpy() == "light"
    pids = df["particle"].unique()
    flip_t = pd.Series(np.random.default_rng(5).random(len(pids)) < 0.2, index=pids)
    flip = flip_t.reindex(df["particle"]).to_numpy()
    lab = np.where(flip, ~is_light, is_light)
    degraded = df.assign(species=np.where(lab, "light", "heavy"), species_conf=0.8)
    kw = dict(n_boot=N_BOOT, c_feed=0.5, warn=False)
    return {
        "exact": measure_segregation(df, kin, **kw),
        # the same true labels, stated with near certainty in p_light
        "confident": measure_segregation(df.assign(p_light=np.where(is_light, 0.999, 0.001)), kin, **kw),
        # the degraded labels, without p_light: taken as certain
        "hard": measure_segregation(degraded, kin, **kw),
        # the degraded labels with their calibrated p_light
        "soft": measure_segregation(degraded.assign(p_light=np.where(lab, 0.8, 0.2)), kin, **kw),
        "flip_rate": float(flip_t.mean()),
    }


def _width(r):
    return r.sd_ci[1] - r.sd_ci[0]


def test_uncertain_labels_widen_the_interval_and_it_still_covers_the_truth(runs):
    ex, soft, hard = runs["exact"], runs["soft"], runs["hard"]
    assert 0.15 < runs["flip_rate"] < 0.25
    assert ex.sd == pytest.approx(0.4, rel=0.12)
    # the estimate is still that of the labels; the interval spans the labels' uncertainty
    assert soft.sd == hard.sd
    assert soft.label_error == pytest.approx(0.2, abs=1e-6)
    # wider: the labels carry less information than exact ones
    assert _width(soft) > 1.3 * _width(ex)
    # and around the truth: the set S_D and what the exact labels measure
    assert soft.sd_ci[0] < 0.4 < soft.sd_ci[1]
    assert soft.sd_ci[0] < ex.sd < soft.sd_ci[1]
    # the estimate corrected for the stated uncertainty is the exact labels' one
    assert soft.sd_corrected == pytest.approx(ex.sd, rel=0.15)
    assert soft.sd_light > 0 > soft.sd_heavy


def test_degraded_labels_taken_as_certain_miss_the_truth(runs):
    # what the interval had before p_light: 20 % wrong labels pull S_D down by ~40 % and the
    # interval, as narrow as with exact labels, excludes the truth
    hard = runs["hard"]
    assert hard.sd < 0.75 * runs["exact"].sd
    assert hard.sd_ci[1] < 0.4


def test_confident_labels_leave_the_interval_unchanged(runs):
    ex, conf = runs["exact"], runs["confident"]
    assert conf.sd == ex.sd
    assert conf.sd_corrected == pytest.approx(ex.sd, rel=0.02)
    assert _width(conf) == pytest.approx(_width(ex), rel=0.1)
    assert np.isnan(ex.sd_corrected) and ex.label_error == 0.0


def test_hard_labels_give_the_estimator_of_hard_labels():
    # p_light of 0/1 is the same as no p_light (no soft path)
    df, kin = simulate_tracks(600, sd=0.4, seed=3)
    a = measure_segregation(df, kin, n_boot=20, warn=False, c_feed=0.5)
    b = measure_segregation(df.assign(p_light=np.where(df["species"] == "light", 1.0, 0.0)), kin,
                            n_boot=20, warn=False, c_feed=0.5)
    assert a.sd == b.sd and a.sd_ci == b.sd_ci


def test_mostly_sure_labels_with_an_unsure_few_keep_the_interval_bounded():
    """Labels as a reference classifier gives them on a real video: most tracks sure, 30 %
    unsure (confidence 0.55-0.9, wrong with probability 1 - confidence), on the exact walks of
    ``exact_walks`` with strong segregation (S_D = 2 px: downstream bins are all light).  Where
    one species is rare its deconvolved mean is worth few samples; weighted as if its labels
    were sure, those bins made the label-probability estimator's replicates scatter without
    bound (here the interval reached down to 0.73 px around 1.9; on a tracked DEM video
    it ran from -0.003 to 1.10 mm around 0.23 mm).  Weighted by their own variance the
    interval is the labels' spread: from the hard labels' pulled-down estimate (1.46) to the
    corrected one, which is the exact labels' (measured 1.89 against 1.89)."""
    from exact_walks import heap_walks, layer_kinematics

    tr, truth = heap_walks(n=6000, frames=1000, D=0.05, tau=0.0, sd=2.0, noise=0.1, us0=2.0, seed=4, start=400)
    kin = layer_kinematics(truth)
    is_light = (tr["species"] == "light").to_numpy()
    pids = tr["particle"].unique()
    rng = np.random.default_rng(11)
    conf_t = pd.Series(np.where(rng.random(len(pids)) < 0.3, rng.uniform(0.55, 0.9, len(pids)), 0.995), index=pids)
    wrong_t = pd.Series(rng.random(len(pids)) > conf_t.to_numpy(), index=pids)
    conf, wrong = conf_t.reindex(tr["particle"]).to_numpy(), wrong_t.reindex(tr["particle"]).to_numpy()
    lab = np.where(wrong, ~is_light, is_light)
    kw = dict(n_boot=N_BOOT, c_feed=0.5, warn=False)
    ex = measure_segregation(tr, kin, **kw)
    soft = measure_segregation(tr.assign(species=np.where(lab, "light", "heavy"),
                                         p_light=np.where(lab, conf, 1 - conf)), kin, **kw)
    assert float(soft.bins["c_light"].max()) > 0.95            # the rare-species bins are there
    assert soft.sd_corrected == pytest.approx(ex.sd, rel=0.05)
    assert soft.sd_ci[0] > 0.6 * ex.sd and soft.sd_ci[1] > ex.sd
    assert _width(soft) < 5.0 * _width(ex)
