"""Species labels from pure references and without them (issue 16), on looks held out of tuning.

The classifier (heapseg.species) was developed on synthetic.looks.TUNING_LOOKS only; the
HELD_OUT_LOOKS (clear glass over bright and dark backdrops, frontal and oblique light, a
dark-banded ceramic against a plain one, a dotted coloured bead against oblique steel) test it.
Truth: every rendered bead's species; located beads are matched to the nearest true centre.
"""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from heapseg.errors import InputError
from heapseg import species as S
from heapseg.ptv import train_from_references
from heapseg.ptv.locate import LocateParams, locate_array, locate_frame
from heapseg.synthetic.looks import (HELD_OUT_LOOKS, LOOK_MATERIALS, LOOKS, TUNING_LOOKS, look_style,
                                     make_backdrop, render_mixed, render_pure)
from heapseg.synthetic.render import MATERIALS, RenderStyle, light_direction, render_frame

D = 10.0
# The locator of the videos with these looks: polarity "any" (centres of radial symmetry).  The
# bright/dark band-pass locator ("both") finds 12-50 % of the clear-glass beads (a bright rim
# around the backdrop, not a blob) and, over a bright backdrop, takes the gaps for beads
# (docs/species.md).  Its settings were chosen on render seed 21; the tests use seed 31.
LP = LocateParams(D, polarity="any")
SEED = 31


def test_tuning_and_held_out_split():
    assert set(TUNING_LOOKS) | set(HELD_OUT_LOOKS) == set(LOOKS)
    assert not set(TUNING_LOOKS) & set(HELD_OUT_LOOKS)
    assert len(HELD_OUT_LOOKS) >= 4
    # the headline pair of the paper (Fig. 10 top) is in both sets, in different guises
    assert any(LOOKS[k].light == "clear_glass" for k in HELD_OUT_LOOKS)
    assert any(LOOKS[k].light == "clear_glass" for k in TUNING_LOOKS)


@functools.lru_cache(maxsize=None)
def _refs(look):
    return render_pure(look, "heavy", seed=11), render_pure(look, "light", seed=12)


@functools.lru_cache(maxsize=None)
def _mixed(look, seed=21, c_light=0.5):
    return render_mixed(look, seed=seed, c_light=c_light)


def _interior(img, x, y, m=D):
    return (x > m) & (x < img.shape[1] - 1 - m) & (y > m) & (y < img.shape[0] - 1 - m)


def _true_features(img, x, y, seed, shifted=True):
    """Features at the true centres plus a localisation error of 0.05 d (sigma)."""
    rng = np.random.default_rng(seed)
    keep = _interior(img, x, y)
    xx = x[keep] + 0.05 * D * rng.standard_normal(keep.sum())
    yy = y[keep] + 0.05 * D * rng.standard_normal(keep.sum())
    f = S.features_shifted(img, xx, yy, D) if shifted else S.features_at(img, xx, yy, D)
    return f, keep


@functools.lru_cache(maxsize=None)
def _located(look, seed=SEED):
    """Mixed frame located with the video's locator; features and truth of the matched beads."""
    img, x, y, lt = _mixed(look, seed)
    a = locate_array(img, LP)
    dd, j = cKDTree(np.c_[x, y]).query(a[:, :2])
    ok = (dd < 0.3 * D) & _interior(img, a[:, 0], a[:, 1])
    return img, a[ok], lt[j[ok]]


@functools.lru_cache(maxsize=None)
def _trained(look):
    (h, *_), (l, *_) = _refs(look)
    return train_from_references(h, l, D, locate_params=LP)


# --- the new looks -----------------------------------------------------------------

def test_paper_looks_use_no_extra_terms():
    # the four looks of the paper keep the original shading model (the extra terms are off)
    assert not any(m.has_extras for m in MATERIALS.values())
    assert LOOK_MATERIALS["clear_glass"].has_extras


def _one_bead(mat_name, style, x=20.3, y=19.6, d=24.0, seed=0, ids=None):
    if mat_name not in style.materials:
        style = style.with_(materials=dict(LOOK_MATERIALS))
    return render_frame((40, 40), [x], [y], d, True, light_material=mat_name, style=style, rng=seed,
                        ids=ids).astype(float)


def test_clear_glass_caustic_lies_opposite_the_light():
    # light from the upper left (azimuth 225 deg: -x, -y); the caustic is a bright spot on the
    # lower right half of the bead, the highlight towards the light
    az = 225.0
    st = RenderStyle(light_dir=light_direction(az, 45.0))
    img = _one_bead("clear_glass", st)
    mat = LOOK_MATERIALS["clear_glass"]
    from dataclasses import replace

    no_caustic = _one_bead("clear_glass", st.with_(materials={**LOOK_MATERIALS,
                                                              "clear_glass": replace(mat, caustic=0.0)}))
    diff = img - no_caustic
    yy, xx = np.mgrid[0:40, 0:40]
    w = np.clip(diff, 0, None)
    cx, cy = (w * xx).sum() / w.sum() - 20.3, (w * yy).sum() / w.sum() - 19.6
    lx, ly, _ = light_direction(az, 45.0)
    # offset -0.6 R (l_x, l_y) with R = 12 px (pixel-centre rendering blurs it by < 0.5 px)
    assert cx == pytest.approx(-0.6 * 12 * lx, abs=0.6)
    assert cy == pytest.approx(-0.6 * 12 * ly, abs=0.6)
    assert cx * lx + cy * ly < 0


def test_clear_glass_shows_its_backdrop():
    dark = look_style("steel-clearglass-dark-frontal", (40, 40), noise_sigma=0.0, blur_sigma=0.0,
                      gradient=0.0, vignette=0.0, albedo_jitter=0.0)
    bright = dark.with_(background=0.7, backdrop=np.full((40, 40), 0.7, np.float32))
    a = _one_bead("clear_glass", dark)
    b = _one_bead("clear_glass", bright)
    ring = (np.hypot(*np.mgrid[0:40, 0:40][::-1] - np.array([20.3, 19.6])[:, None, None]) < 6)
    # transmits 0.75 of the backdrop: the bead's centre is brighter by ~0.75 * (0.7 - bg)
    gain = (b[ring].mean() - a[ring].mean()) / 255.0 / (0.7 - dark.background)
    assert gain == pytest.approx(0.75, abs=0.08)
    # a steel bead does not transmit: the backdrop does not change it (inside its disc)
    s_dark = render_frame((40, 40), [20.3], [19.6], 24.0, False, style=dark, rng=0).astype(float)
    s_bright = render_frame((40, 40), [20.3], [19.6], 24.0, False, style=bright, rng=0).astype(float)
    assert np.abs(s_bright[ring] - s_dark[ring]).max() <= 1


def test_backdrop_texture_seen_inverted_through_the_lens():
    # a backdrop bright on the left half only: through a ball lens (refract < 0) the bead's left
    # part shows the right (dark) side, the reverse of what lies around it
    st = RenderStyle(background=0.0)
    bd = np.zeros((40, 40), np.float32)
    bd[:, :20] = 0.8
    img = _one_bead("clear_glass", st.with_(backdrop=bd))
    left = img[17:23, 12:17].mean()
    right = img[17:23, 24:29].mean()
    assert right > left + 40  # grey levels (8 bit)
    assert img[5, 2] == pytest.approx(0.8 * 255, abs=1)  # around the bead: the backdrop itself


def test_marked_bead_has_a_dark_band_and_texture_is_fixed_per_bead():
    st = RenderStyle()
    plain = _one_bead("ceramic", st)
    marked = _one_bead("marked_ceramic", st)
    inside = np.hypot(*np.mgrid[0:40, 0:40][::-1] - np.array([20.3, 19.6])[:, None, None]) < 9
    dark = (plain - marked)[inside]
    # a band of half-width 0.22 R through the centre: about 2 * 0.22 / pi ~ 14-30 % of the disc, darkened by ~0.6
    frac = np.mean(dark > 0.3 * plain[inside])
    assert 0.1 < frac < 0.45
    # with persistent ids the pattern is the same in every frame, and differs between beads
    g = LOOK_MATERIALS["clear_glass"]
    assert g.texture > 0
    a = _one_bead("clear_glass", st, ids=[7], seed=1)
    b = _one_bead("clear_glass", st, ids=[7], seed=2)
    c = _one_bead("clear_glass", st, ids=[8], seed=1)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_backdrop_shape_is_checked():
    with pytest.raises(InputError, match="backdrop"):
        render_frame((30, 30), [10.0], [10.0], 8.0, True, style=RenderStyle(backdrop=np.zeros((5, 5))))
    assert make_backdrop((20, 30), 0.3, 0.1, seed=1).shape == (20, 30)


# --- features ------------------------------------------------------------------------

def test_features_of_a_uniform_image_and_bit_depth():
    img = np.full((40, 40), 100, np.uint8)
    f = S.features_at(img, [20.0, 15.5], [20.0, 18.2], D)
    assert f.shape == (2, len(S.FEATURE_NAMES))
    np.testing.assert_allclose(f[:, :7], 100 / 255, atol=1e-6)  # profile, percentiles
    np.testing.assert_allclose(f[:, 7:], 0.0, atol=1e-6)        # std, texture, asymmetry
    img8 = _mixed("steel-glass")[0]
    f8 = S.features_at(img8, [40.0, 80.3], [40.0, 60.7], D)
    f16 = S.features_at(img8.astype(np.uint16) * 257, [40.0, 80.3], [40.0, 60.7], D)
    np.testing.assert_allclose(f16, f8, atol=1e-5)
    with pytest.raises(InputError):
        S.features_at(img8, [1.0, 2.0], [1.0], D)


# --- with references ---------------------------------------------------------------

@pytest.mark.parametrize("look", list(LOOKS))
def test_references_label_every_look_at_the_bead_centres(look):
    """>= 97 % correct on every look (held out or not) from the pure references, beads at their
    centres with a 0.05 d localisation error."""
    (h, hx, hy), (l, lx, ly) = _refs(look)
    clf = S.fit_classifier(_true_features(h, hx, hy, 1)[0], _true_features(l, lx, ly, 2)[0], D)
    assert clf.cv_accuracy >= 0.97
    accs = []
    for seed in (21, 22):
        img, x, y, lt = _mixed(look, seed)
        f, keep = _true_features(img, x, y, seed)
        lab, conf = clf.predict(f)
        accs.append(np.mean((lab == "light") == lt[keep]))
        assert np.all((conf >= 0.5) & (conf <= clf.max_conf))
    assert min(accs) >= 0.97, accs


GLASS_LOOKS = tuple(k for k in LOOKS if LOOKS[k].light in ("clear_glass", "glass"))


@pytest.mark.parametrize("look", GLASS_LOOKS)
def test_locator_finds_glass_as_well_as_steel(look):
    """Polarity "any" finds >= 95 % of the glass beads (rims around the backdrop) and of the
    beads of the other species under frontal light (>= 85 % under oblique light, where a dark
    steel bead's shadowed side has no edge), with few detections off the beads; the band-pass
    "both" locator finds 12-50 % of the glass on the same beds."""
    img, x, y, lt = _mixed(look, SEED)
    inside = _interior(img, x, y)
    rec = {}
    for pol in ("any", "both"):
        a = locate_array(img, LocateParams(D, polarity=pol))
        dd, _ = cKDTree(a[:, :2]).query(np.c_[x, y])
        rec[pol] = (np.mean(dd[inside & ~lt] < 0.3 * D), np.mean(dd[inside & lt] < 0.3 * D))
        if pol == "any":
            dd, _ = cKDTree(np.c_[x, y]).query(a[:, :2])
            off = np.mean(dd[_interior(img, a[:, 0], a[:, 1])] >= 0.3 * D)
    heavy, light = rec["any"]
    frontal = LOOKS[look].elevation_deg == 90.0
    assert light >= 0.95, rec
    assert heavy >= (0.95 if frontal else 0.85), rec
    assert off <= (0.08 if frontal else 0.3), off
    assert light >= rec["both"][1], rec


def test_polarity_any_in_strips_and_with_a_background_finds_what_the_whole_frame_does():
    # the tracker locates column strips of the band (ptv.locate.band_strips), with margins
    img, x, y, lt = _mixed("steel-clearglass-bright-oblique", SEED)
    bg = np.full(img.shape, 20.0, np.float32)
    h, w = img.shape
    m = int(2 * D)
    strips = [(0, h, 0, w // 2 + m, 0.0, float(w // 2)), (10, h, w // 2 - m, w, float(w // 2), float(w))]
    whole = locate_array(img, LP, background=bg)
    parts = locate_array(img, LP, background=bg, strips=strips)
    right = parts[:, 0] >= w // 2
    assert np.all(parts[right, 1] >= 10 + 0.5 * D)   # (the second strip starts at row 10)
    inside = whole[:, 1] > 10 + 2 * D
    dd, _ = cKDTree(parts[:, :2]).query(whole[inside, :2])
    assert np.mean(dd < 0.01) >= 0.97
    n_parts = int(np.sum(parts[:, 1] > 10 + 2 * D))
    assert abs(n_parts - int(inside.sum())) <= 0.03 * n_parts + 3


def test_polarity_any_on_an_empty_textured_backdrop_needs_the_background():
    """Above a bed (the heap's free surface), a textured backdrop has bead-sized blobs that the
    polarity-free locator finds; with the static background subtracted it finds none there,
    and still the beads."""
    from heapseg.synthetic.looks import _look
    from heapseg.synthetic.packing import pack_discs

    lk, shape = _look("steel-clearglass-bright-frontal"), (150, 300)
    p = pack_discs((D / 2, D / 2, shape[1] - D / 2, shape[0] - D / 2), D, rng=SEED)
    keep = p.y > 60                                   # rows 0-60: only the backdrop
    x, y, dia = p.x[keep], p.y[keep], p.diameter[keep]
    lt = np.random.default_rng(SEED).random(len(x)) < 0.5
    style = look_style(lk, shape, seed=SEED + 1000)
    img = render_frame(shape, x, y, dia, lt, heavy_material=lk.heavy, light_material=lk.light, style=style, rng=1)
    bg = np.mean([render_frame(shape, x[:0], y[:0], dia[:0], lt[:0], heavy_material=lk.heavy,
                               light_material=lk.light, style=style, rng=s).astype(float) for s in range(4)], axis=0)
    beads = _interior(img, x, y) & (y > 60 + D)
    for bgi, empty_ok in ((None, False), (bg, True)):
        a = locate_array(img, LP, background=bgi)
        empty = int(np.sum(a[:, 1] < 60 - D))
        assert (empty == 0) == empty_ok, empty
        dd, _ = cKDTree(a[:, :2]).query(np.c_[x, y])
        assert np.mean(dd[beads] < 0.3 * D) >= 0.9


@pytest.mark.parametrize("look", list(LOOKS))
def test_references_label_located_beads(look):
    """The whole chain on every look, tuning and held out: references located like the video,
    >= 97 % right on the located beads."""
    clf = _trained(look)
    assert clf.cv_accuracy >= 0.97
    assert min(clf.n_train) >= 100
    img, a, truth = _located(look)
    assert len(a) >= 100
    lab, conf = clf.predict(S.features_shifted(img, a[:, 0], a[:, 1], D))
    assert np.mean((lab == "light") == truth) >= 0.97


def test_confidence_is_calibrated_on_held_out_looks():
    """Pooled over the held-out looks (located beads, where the locator also fails), no
    confidence bin is more confident than its accuracy allows, and 0.99+ means >= 99 %."""
    conf, cor = [], []
    for look in HELD_OUT_LOOKS:
        clf = _trained(look)
        img, a, truth = _located(look)
        lab, c = clf.predict(S.features_shifted(img, a[:, 0], a[:, 1], D))
        conf.append(c)
        cor.append((lab == "light") == truth)
    conf, cor = np.concatenate(conf), np.concatenate(cor)
    table = S.reliability_table(conf, cor)
    for row in table:
        if row["n"] >= 30:
            c = row["mean_conf"]
            # binomial: accuracy below the claimed confidence by more than 3 sigma + 1 % = overconfident
            assert row["accuracy"] >= c - 3 * math.sqrt(c * (1 - c) / row["n"]) - 0.01, row
    hi = conf >= 0.99
    assert hi.sum() >= 200 and cor[hi].mean() >= 0.99
    # reference beads out of fold: the same table on the training data
    rel = _trained("steel-clearglass-bright-frontal").meta["reliability"]
    assert sum(r["n"] for r in rel) == sum(_trained("steel-clearglass-bright-frontal").n_train)


def test_indistinguishable_references_give_honest_chance_labels():
    # two references of the same look: nothing separates them; cross-validation says so and
    # the calibrated confidence stays near 0.5
    h1, *_ = render_pure("steel-ceramic", "light", seed=31)
    h2, *_ = render_pure("steel-ceramic", "light", seed=32)
    clf = train_from_references(h1, h2, D)
    assert 0.3 <= clf.cv_accuracy <= 0.7
    img, x, y, _ = _mixed("steel-ceramic")
    _, conf = clf.predict(S.features_shifted(img, x[_interior(img, x, y)], y[_interior(img, x, y)], D))
    assert np.median(conf) < 0.7


def test_train_from_reference_files_and_videos(tmp_path):
    import cv2

    (h, *_), (l, *_) = _refs("steel-ceramic")
    cv2.imwrite(str(tmp_path / "heavy.png"), h)
    cv2.imwrite(str(tmp_path / "light.png"), l)
    a = train_from_references(tmp_path / "heavy.png", str(tmp_path / "light.png"), D)
    b = train_from_references(h, l, D)
    assert a.n_train == b.n_train and a.cv_accuracy == b.cv_accuracy
    # a short video (a stack of frames): more beads
    h2, *_ = render_pure("steel-ceramic", "heavy", seed=13)
    c = train_from_references(np.stack([h, h2]), [l], D)
    assert c.n_train[0] > b.n_train[0] and c.n_train[1] == b.n_train[1]
    d = c.to_dict()
    assert d["kind"] == "references" and d["cv_accuracy"] >= 0.97 and d["features"] == list(S.FEATURE_NAMES)
    with pytest.raises(InputError, match="not found"):
        train_from_references(tmp_path / "missing.png", l, D)
    with pytest.raises(InputError, match="beads found"):
        train_from_references(np.zeros((40, 40), np.uint8), l, D)


# --- without references ------------------------------------------------------------

def _unsup(f, **kw):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        clf, checks = S.learn_unsupervised(f, diameter_px=D, **kw)
    msgs = [str(m.message) for m in w if issubclass(m.category, S.SpeciesWarning)]
    assert all("\n" not in m for m in msgs)
    assert len(msgs) == len(checks["problems"])
    return clf, checks, msgs


@pytest.mark.parametrize("look", list(LOOKS))
def test_unsupervised_is_right_or_warns(look):
    """Without references: >= 95 % correct, or a one-line SpeciesWarning naming the problem."""
    for seed in (SEED, SEED + 1):
        img, a, truth = _located(look, seed)
        f = S.features_at(img, a[:, 0], a[:, 1], D)
        # which class is light, left to the brightness rule: named as unverified, priced in
        clf, checks, msgs = _unsup(f, c0=0.5)
        assert any("unverified" in m for m in msgs)
        _, conf = clf.predict(f)
        # (the rule held on 10 of the 13 looks: on the others every label is swapped, so no
        # label may claim more than 0.7)
        assert conf.max() <= S.IDENTITY_PRIOR + 1e-9
        # the caller says which species is the brighter (as the experimenter knows): now the
        # separation and c0 checks alone must catch what goes wrong
        lum = f[:, :3].mean(axis=1)
        bright = "light" if lum[truth].mean() > lum[~truth].mean() else "heavy"
        clf, checks, msgs = _unsup(f, c0=0.5, bright=bright)
        lab, conf = clf.predict(f)
        acc = np.mean((lab == "light") == truth)
        assert acc >= 0.95 or msgs, (look, acc)
        if not msgs:  # calibrated when nothing is flagged
            assert conf.mean() <= acc + 0.02, (look, conf.mean(), acc)


@pytest.mark.parametrize("look, equal", [("steel-clearglass-dark-frontal", True),
                                         ("steel-clearglass-dark-oblique", True),
                                         ("steel-ceramic", False), ("steel-glass", False),
                                         ("steel-clearglass-bright-oblique", False)])
def test_unsupervised_says_when_brightness_cannot_tell_which_class_is_light(look, equal):
    """Clear glass over a dark backdrop is about as bright as steel (and the rule 'brighter =
    light' swaps every label there): one line says the identity cannot be told by brightness;
    where the classes differ in brightness it stays quiet (and the rule holds)."""
    img, a, truth = _located(look)
    f = S.features_at(img, a[:, 0], a[:, 1], D)
    clf, checks, msgs = _unsup(f)
    hit = [m for m in msgs if "cannot be told by brightness" in m]
    assert len(hit) == (1 if equal else 0), msgs
    assert (checks["brightness_d"] < 2.0) == equal
    assert checks["brightness_ok"] is (not equal)
    if not equal:  # and the rule holds there
        lab, _ = clf.predict(f)
        assert np.mean((lab == "light") == truth) >= 0.95
    # a c0 far from 1/2 settles the identity instead: no brightness problem then
    _, checks, msgs = _unsup(f, c0=0.25)
    assert not [m for m in msgs if "cannot be told by brightness" in m]


def test_unsupervised_flags_the_issue_failure():
    # the issue: "89 % labelled light, truth 50 %, confidence 0.999".  A bed whose beads are
    # nearly all one species labelled against c0 = 0.5: the fraction check fails
    img, x, y, lt = render_mixed("steel-ceramic", c_light=0.9, seed=5)
    f, keep = _true_features(img, x, y, 5, shifted=False)
    with pytest.warns(S.SpeciesWarning, match="disagrees with c0"):
        clf, checks = S.learn_unsupervised(f, c0=0.5, bright="light")
    assert checks["c0_ok"] is False and checks["light_fraction"] > 0.8
    # a pure bed: one class, nothing separates
    (h, hx, hy), _ = _refs("steel-ceramic")
    f, _ = _true_features(h, hx, hy, 3, shifted=False)
    with pytest.warns(S.SpeciesWarning, match="do not separate"):
        _, checks = S.learn_unsupervised(f, bright="light")
    assert not checks["separated"]


def test_unsupervised_identity_from_c0_and_from_the_caller():
    # clear glass over a dark backdrop under frontal light is darker than steel: the
    # brightness rule names the classes the wrong way round.  A feed with c0 = 0.25 settles it.
    img, x, y, lt = render_mixed("steel-clearglass-dark-frontal", c_light=0.25, seed=8)
    f, keep = _true_features(img, x, y, 8, shifted=False)
    truth = lt[keep]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        clf, checks = S.learn_unsupervised(f, c0=0.25)
    assert checks["identity_verified"] and checks["identity"].startswith("from c0")
    assert checks["ok"] and not [m for m in w if issubclass(m.category, S.SpeciesWarning)]
    lab, conf = clf.predict(f)
    assert np.mean((lab == "light") == truth) >= 0.95
    # 50:50 and no word from the caller: unverified, warned, and the confidence says so
    img, x, y, lt = _mixed("steel-clearglass-dark-frontal")
    f, keep = _true_features(img, x, y, 9, shifted=False)
    with pytest.warns(S.SpeciesWarning, match="unverified"):
        clf, checks = S.learn_unsupervised(f, c0=0.5)
    _, conf = clf.predict(f)
    assert conf.max() <= 0.7 + 1e-9
    # the caller knows the glass is the darker bead here
    with warnings.catch_warnings():
        warnings.simplefilter("error", S.SpeciesWarning)
        clf, checks = S.learn_unsupervised(f, c0=0.5, bright="heavy")
    lab, conf = clf.predict(f)
    assert np.mean((lab == "light") == lt[keep]) >= 0.95 and conf.max() > 0.9


# --- applying it to frames and tracks -------------------------------------------------

def test_label_frame_and_label_tracks():
    clf = _trained("steel-clearglass-dark-frontal")
    frames = [_mixed("steel-clearglass-dark-frontal", s)[0] for s in (21, 22)]
    feats = [locate_frame(img, LP) for img in frames]
    out = S.label_frame(frames[0], feats[0], clf)
    assert list(out.columns[:4]) == list(feats[0].columns)
    assert set(out["species"]) <= {"heavy", "light"}
    np.testing.assert_allclose(out["species_conf"], np.where(out["p_light"] > 0.5, out["p_light"],
                                                             1 - out["p_light"]))
    lab, conf = clf.predict(S.features_shifted(frames[0], feats[0]["x"], feats[0]["y"], D))
    assert np.array_equal(out["species"].to_numpy(), lab)
    tracks = pd.concat([f.assign(frame=i, particle=np.arange(len(f))) for i, f in enumerate(feats)],
                       ignore_index=True)
    lt = S.label_tracks(tracks, frames, clf)
    np.testing.assert_allclose(lt.loc[lt["frame"] == 0, "species_conf"].to_numpy(), out["species_conf"].to_numpy())
    assert lt["species"].notna().all()
    # frames it does not hold keep no label
    part = S.label_tracks(tracks, {1: frames[1]}, clf)
    assert part.loc[part["frame"] == 0, "species"].isna().all()
    assert part.loc[part["frame"] == 1, "species"].notna().all()
    empty = S.label_frame(frames[0], feats[0].iloc[:0], clf)
    assert len(empty) == 0 and "species" in empty
    with pytest.raises(InputError, match="column"):
        S.label_frame(frames[0], pd.DataFrame({"a": [1.0]}), clf)


def test_label_positions_and_track_label_draws():
    clf = _trained("steel-ceramic")
    img, x, y, lt = _mixed("steel-ceramic")
    keep = _interior(img, x, y)
    lab, conf, p = S.label_positions(img, x[keep], y[keep], clf)
    assert np.mean((lab == "light") == lt[keep]) >= 0.97
    np.testing.assert_allclose(conf, np.maximum(p, 1 - p))
    # a tracks table of two frames of the same beads; per-track probability is the mean of the rows
    tr = pd.DataFrame({"frame": np.r_[np.zeros(keep.sum()), np.ones(keep.sum())].astype(int),
                       "particle": np.r_[np.arange(keep.sum()), np.arange(keep.sum())],
                       "x": np.r_[x[keep], x[keep]], "y": np.r_[y[keep], y[keep]]})
    lab_t = S.label_tracks(tr, [img, img], clf)
    pt = S.track_p_light(lab_t)
    np.testing.assert_allclose(pt.to_numpy(), p)
    # draws: the same label on every row of a track, light as often as p says
    draws = np.array([(S.draw_track_species(lab_t, rng=k).groupby("particle")["species"].first() == "light")
                      .to_numpy() for k in range(40)])
    one = S.draw_track_species(lab_t, rng=0)
    assert (one.groupby("particle")["species"].nunique() == 1).all()
    # uncertain tracks flip between draws, confident ones do not
    flip = draws.mean(axis=0)
    sure = (p > 0.995) | (p < 0.005)
    minority = np.where(p[sure] > 0.5, 1 - flip[sure], flip[sure])
    assert minority.mean() <= 0.01           # expected <= 0.005
    unsure = (p > 0.2) & (p < 0.8)
    if unsure.any():
        assert np.all((flip[unsure] > 0) & (flip[unsure] < 1))  # P(no flip in 40) < 1e-4
    assert abs(flip.mean() - p.mean()) < 0.02
    with pytest.raises(InputError, match="p_light"):
        S.track_p_light(tr)


def test_segregation_of_a_glass_steel_video_with_reference_labels():
    """S_D of a glass-steel video with segregation (set S_D = 1 px = 0.1 d, the paper's
    glass-steel ratio), the exact trajectories labelled by the reference-trained classifier from
    the rendered frames: the same S_D as with the true labels, within 25 % of the set value,
    light up and heavy down.  (The full chain with tracking: benchmarks/species_sd.py.)"""
    from test_ptv_segregation import truth_tracks

    from heapseg.segregation import measure_segregation
    from heapseg.synthetic.video import HeapVideo

    look = "steel-clearglass-dark-frontal"
    lk = LOOKS[look]
    shape, n0, n1 = (360, 400), 200, 450
    video = HeapVideo.fitting(n1, shape=shape, x1=1200.0, diameter_px=D, us_inlet=4.0, delta=60.0, D=0.08,
                              sd=1.0, heavy_material=lk.heavy, light_material=lk.light,
                              style=look_style(look, shape, seed=101), seed=3)
    df, kin = truth_tracks(video, start=n0)
    # what a camera sees: bead centres inside the frame
    df = df[(df["x"] >= 0) & (df["x"] <= shape[1] - 1) & (df["y"] >= 0) & (df["y"] <= shape[0] - 1)]
    heavy = [render_pure(look, "heavy", shape=shape, seed=41)[0]]
    light = [render_pure(look, "light", shape=shape, seed=42)[0]]
    clf = train_from_references(heavy, light, D, locate_params=LP)
    # every 5th frame labelled (as a tracker may), one label per track from its labelled rows
    frames = {st.frame: video.render(st) for st in video.states(n0, n1) if st.frame % 5 == 0}
    rel = S.track_species(S.label_tracks(df.drop(columns=["species", "species_conf"]), frames, clf))
    rel = rel[rel["species"].notna()]   # tracks seen on no labelled frame
    assert len(rel) >= 0.97 * len(df)
    assert np.mean(rel["species"].to_numpy() == df.loc[rel.index, "species"].to_numpy()) >= 0.99
    true = measure_segregation(df, kin, n_boot=20, warn=False, c_feed=0.5)
    mine = measure_segregation(rel, kin, n_boot=20, warn=False, c_feed=0.5)
    assert mine.sd_light > 0 > mine.sd_heavy
    assert mine.sd == pytest.approx(true.sd, rel=0.05)
    assert mine.sd == pytest.approx(1.0, rel=0.25)
