"""Accuracy on ``synthetic`` deposit stills with exact truth (issue 4, "Accuracy it must reach").

Rendered shaded beads (steel / ceramic, glass, high-density ceramic), ±10 % size
spread, camera noise and blur, a 15 % illumination gradient plus a vignette.
The truth is the light fraction realised in each bin, counted from the beads
actually drawn (``synthetic.deposit``).
"""

import dataclasses

import numpy as np
import pytest

from heapseg.geometry import Surface
from heapseg.imaging import detect_free_surface, measure_deposit
from heapseg.synthetic.deposit import DepositScene, default_surface, make_deposit, realised_fraction
from heapseg.synthetic.render import RenderStyle

STYLE = dataclasses.replace(RenderStyle.experiment(), gradient=0.15)


def _scene(**kw):
    kw.setdefault("style", STYLE)
    return DepositScene(**kw)


def _errors(profile, truth):
    e = profile.c_light_raw.to_numpy() - np.asarray(truth, float)
    return float(np.sqrt(np.mean(e ** 2))), float(np.abs(e).max())


@pytest.fixture(scope="module")
def dep16():
    """The default segregated deposit (logistic profile) rendered as 16-bit."""
    return make_deposit(_scene(seed=7, style=dataclasses.replace(STYLE, bit_depth=16)))


def test_conditions_are_the_demanding_ones(dep16):
    s = dep16.scene
    assert s.size_spread == pytest.approx(0.10)
    assert s.render_style.gradient >= 0.15 and s.render_style.noise_sigma > 0
    assert dep16.image.dtype == np.uint16


def test_twenty_bin_profile_within_rms_003_max_008_of_the_realised_fraction(dep16):
    tr = dep16.truth
    res = measure_deposit(dep16.image, dep16.heavy_ref, dep16.light_ref, box=tr["box"], bins=20)
    np.testing.assert_allclose(res.profile.x_norm, tr["bin_centres"])
    rms, mx = _errors(res.profile, tr["light_fraction"])
    assert rms <= 0.03 and mx <= 0.08, (rms, mx)
    rms_a, mx_a = _errors(res.profile, tr["light_fraction_area"])
    assert rms_a <= 0.03 and mx_a <= 0.08, (rms_a, mx_a)
    # the same box given as surface + below + height
    s = Surface.from_points(tr["surface"])
    res2 = measure_deposit(dep16.image, dep16.heavy_ref, dep16.light_ref, surface=s,
                           below=tr["box"][0][1] - s.y0, height=tr["box"][3][1] - tr["box"][0][1])
    np.testing.assert_allclose(res2.box, tr["box"], atol=1e-9)
    np.testing.assert_allclose(res2.profile.c_light_raw, res.profile.c_light_raw, atol=1e-9)


def test_sixteen_bit_image_gives_the_same_profile_as_its_eight_bit_version(dep16):
    tr = dep16.truth

    def to8(a):
        return np.clip(np.rint(a / 257.0), 0, 255).astype(np.uint8)

    p16 = measure_deposit(dep16.image, dep16.heavy_ref, dep16.light_ref, box=tr["box"]).profile
    p8 = measure_deposit(to8(dep16.image), to8(dep16.heavy_ref), to8(dep16.light_ref), box=tr["box"]).profile
    # 8-bit rounding is 1/255 of full scale per pixel; averaged over thousands of pixels per bin
    np.testing.assert_allclose(p8.c_light_raw, p16.c_light_raw, atol=0.005)
    # and the same scene rendered directly at 8 bit
    d8 = make_deposit(dataclasses.replace(dep16.scene, style=STYLE))
    p8r = measure_deposit(d8.image, d8.heavy_ref, d8.light_ref, box=tr["box"]).profile
    np.testing.assert_allclose(p8r.c_light_raw, p16.c_light_raw, atol=0.01)


@pytest.mark.parametrize("alpha, light_material, seed", [(20.0, "ceramic", 1), (18.0, "glass", 2),
                                                        (21.0, "hd_ceramic", 3)])
def test_auto_surface_angle_within_0p2_degree_and_auto_box_profile(alpha, light_material, seed):
    dep = make_deposit(_scene(surface=default_surface(alpha_deg=alpha, top=35.0), light_material=light_material,
                              seed=seed, box_height=50.0))
    tr = dep.truth
    surf, a = detect_free_surface(dep.image)
    # measured: angle +0.117 / +0.042 / -0.010 deg; line 0.57-2.7 px below the truth at its
    # ends; downstream end -7 / +4 / 0 px from the wall (two more seeds: within 0.02 deg, 1.9 px)
    assert abs(a - tr["alpha_deg"]) < 0.2
    # the line lies on the tops of the uppermost beads (the truth's surface) within 0.4 bead
    true = Surface.from_points(tr["surface"])
    for x in (true.x0, true.x1):
        assert abs(surf.y_at(x) - true.y_at(x)) < 0.4 * tr["diameter_px"]
    assert surf.x1 == pytest.approx(true.x1, abs=tr["diameter_px"])       # the wall
    # the whole automatic chain: detected surface, box below it, compared with the truth
    # realised in that very box (counted from the drawn beads)
    below = tr["box"][0][1] - tr["surface"][0][1]
    res = measure_deposit(dep.image, dep.heavy_ref, dep.light_ref, surface="auto", below=below, height=50.0,
                          columns=(tr["box"][0][0], tr["box"][1][0]))
    frac, afrac, n, _ = realised_fraction(res.box, res.edges, dep.x, dep.y, dep.diameter, dep.light)
    rms, mx = _errors(res.profile, frac)
    assert rms <= 0.03 and mx <= 0.08, (rms, mx)


def test_uniform_fifty_fifty_bed_gives_one_half_in_every_bin():
    dep = make_deposit(_scene(seed=11), profile=0.5)
    tr = dep.truth
    prof = measure_deposit(dep.image, dep.heavy_ref, dep.light_ref, box=tr["box"], bins=20).profile
    n = np.asarray(tr["n_particles"], float)
    # every bin within the binomial scatter of its ~30 beads (3.5 sigma) of 0.5, and on its realised value
    assert np.all(np.abs(prof.c_light - 0.5) <= 3.5 * np.sqrt(0.25 / n) + 0.02)
    assert np.abs(prof.c_light_raw - np.asarray(tr["light_fraction"])).max() < 0.06
    assert abs(np.average(prof.c_light, weights=prof.n_px) - 0.5) < 0.03
    # no trend of the error across the box (the 15 % illumination gradient is calibrated out)
    slope = np.polyfit(prof.x_norm, prof.c_light_raw - np.asarray(tr["light_fraction"]), 1)[0]
    assert abs(slope) < 0.03


def test_heap_imaging_profile_on_heap_synth_deposit_output(tmp_path):
    """Issue 4 "done when": the CLI on `heap-synth deposit` files reproduces truth.json."""
    import json

    import pandas as pd

    from heapseg.imaging.cli import main as imaging_main
    from heapseg.synthetic.cli import main as synth_main

    syn = tmp_path / "syn"
    assert synth_main(["deposit", "--out", str(syn), "--seed", "5", "--bit-depth", "16", "--gradient", "0.15"]) == 0
    tr = json.loads((syn / "truth.json").read_text())["deposit"]
    box = ",".join(f"{v:.9g}" for p in tr["box"] for v in p)
    out = tmp_path / "out"
    assert imaging_main(["profile", str(syn / "deposit.png"), "--heavy-ref", str(syn / "heavy_ref.png"),
                         "--light-ref", str(syn / "light_ref.png"), "--box", box, "--bins", "20",
                         "--px-size", str(tr["px_size"]), "--out", str(out)]) == 0
    df = pd.read_csv(out / "deposit.csv")
    rms, mx = _errors(df, tr["light_fraction"])
    assert rms <= 0.03 and mx <= 0.08, (rms, mx)
    meta = json.loads((out / "deposit.json").read_text())
    assert meta["alpha_deg"] == pytest.approx(tr["alpha_deg"], abs=1e-6)
    assert meta["L_m"] == pytest.approx(tr["L_px"] * tr["px_size"], rel=1e-6)


def test_standard_error_matches_the_scatter_about_the_requested_profile():
    # the deposit is a random draw from the requested c_l(x): (measured - expected)/stderr ~ N(0, 1)
    z, ratio = [], []
    for seed in (21, 22, 23):
        dep = make_deposit(_scene(seed=seed))
        tr = dep.truth
        p = measure_deposit(dep.image, dep.heavy_ref, dep.light_ref, box=tr["box"]).profile
        e = np.asarray(tr["light_fraction_expected"])
        z += list((p.c_light_raw - e) / p.stderr)
        n = np.asarray(tr["n_particles"])
        ratio += list(p.stderr / np.sqrt(np.maximum(e * (1 - e), 1e-3) / n))
    # measured: RMS 1.13 over these 60 bins (1.01, 1.10, 1.27 per still; 0.82-1.37 over seeds
    # 21-26), median stderr / binomial 0.99 (0.91-1.05 per still).  An RMS of 60 unit normals
    # scatters by ~0.09: the bounds are ~3 of that either side of 1.1.
    rms_z = float(np.sqrt(np.mean(np.square(z))))
    assert 0.8 < rms_z < 1.4, rms_z
    assert 0.8 < float(np.median(ratio)) < 1.2, np.median(ratio)   # about the binomial error of the beads
