"""The deposit measurement end to end on imaging's own disc beds (exact truth counted from the drawing).

The accuracy tests on the ``synthetic`` package's rendered beads are in
``test_imaging_synthetic.py``; these use :mod:`fakebed` (tests/fakebed.py) (discs of two grey
levels drawn with cv2.circle, a 15 % illumination gradient, camera noise and a
±10 % size spread), so they check the method independently of that renderer.
"""

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.geometry import Surface
from heapseg.imaging import deposit_profile, measure_deposit
from fakebed import box_truth, render_bed

SHAPE = (300, 600)
SURF = (40.0, 40.0, 560.0, 200.0)
KW = dict(surface=SURF, below=12, height=70, bins=20)


def c_target(x):
    return 0.15 + 0.75 * np.asarray(x) ** 2


@pytest.fixture(scope="module")
def bed():
    img, lab = render_bed(c_target, shape=SHAPE, surface=SURF, seed=11)
    heavy, _ = render_bed(0.0, shape=SHAPE, surface=SURF, seed=12)
    light, _ = render_bed(1.0, shape=SHAPE, surface=SURF, seed=13)
    return img, lab, heavy, light


def test_profile_matches_the_drawn_light_fraction(bed):
    img, lab, heavy, light = bed
    res = measure_deposit(img, heavy, light, **KW)
    truth = box_truth(lab, res.box, res.edges)
    err = res.profile.c_light_raw.to_numpy() - truth
    rms, mx = np.sqrt(np.mean(err ** 2)), np.abs(err).max()
    assert rms <= 0.03 and mx <= 0.08, (rms, mx)
    # and it follows the requested trend (the realised fraction scatters about it)
    assert np.corrcoef(res.profile.c_light, c_target(res.profile.x_norm))[0, 1] > 0.95
    assert res.profile.c_light.between(0, 1).all()
    assert res.alpha_deg == pytest.approx(Surface(*SURF).alpha_deg)


def test_per_column_calibration_beats_mean_calibration_under_a_gradient(bed):
    img, lab, heavy, light = bed
    cols = measure_deposit(img, heavy, light, **KW)
    mean = measure_deposit(img, heavy, light, calibration="mean", **KW)
    truth = box_truth(lab, cols.box, cols.edges)
    e_cols = np.abs(cols.profile.c_light_raw - truth)
    e_mean = np.abs(mean.profile.c_light_raw - truth)
    # with a 15 % gradient the mean calibration is biased at the ends; per column it is not
    # (measured: RMS 0.035, max 0.089, ends 0.046 against RMS 0.008, max 0.029, ends 0.012)
    assert e_mean.iloc[[0, 1, -2, -1]].mean() > 2 * e_cols.iloc[[0, 1, -2, -1]].mean()
    rms_cols, rms_mean = np.sqrt(np.mean(e_cols ** 2)), np.sqrt(np.mean(e_mean ** 2))
    assert rms_cols < 0.015 and rms_mean > 2.5 * rms_cols, (rms_cols, rms_mean)


def test_uniform_fifty_fifty_bed_gives_one_half_in_every_bin():
    # beads alternate heavy/light along every lattice row: 50:50 in every bin without sampling scatter
    img, lab = render_bed(0.5, shape=SHAPE, surface=SURF, seed=21, alternate=True)
    heavy, _ = render_bed(0.0, shape=SHAPE, surface=SURF, seed=22)
    light, _ = render_bed(1.0, shape=SHAPE, surface=SURF, seed=23)
    res = measure_deposit(img, heavy, light, **KW)
    truth = box_truth(lab, res.box, res.edges)
    prof = res.profile
    assert np.abs(truth - 0.5).max() < 0.04
    assert np.abs(prof.c_light - 0.5).max() < 0.07
    assert np.abs(prof.c_light_raw - truth).max() < 0.04
    assert abs(np.average(prof.c_light, weights=prof.n_px) - 0.5) < 0.01


def test_sixteen_bit_image_gives_the_same_profile(bed):
    img, lab, heavy, light = bed
    p8 = deposit_profile(img, heavy, light, **KW)
    p16 = deposit_profile(img.astype(np.uint16) * 257, heavy.astype(np.uint16) * 257,
                          light.astype(np.uint16) * 257, **KW)
    np.testing.assert_allclose(p16.c_light_raw, p8.c_light_raw, atol=1e-6)
    np.testing.assert_allclose(p16.stderr, p8.stderr, atol=1e-6)


def test_colour_input_is_converted_to_grey(bed):
    img, lab, heavy, light = bed
    col = np.repeat(img[:, :, None], 3, axis=2)
    np.testing.assert_allclose(deposit_profile(col, heavy, light, **KW).c_light_raw,
                               deposit_profile(img, heavy, light, **KW).c_light_raw, atol=0.01)


def test_bin_width_in_metres_and_x_m(bed):
    img, lab, heavy, light = bed
    px = 3e-4
    L_m = Surface(*SURF).length * px
    df = deposit_profile(img, heavy, light, surface=SURF, below=12, height=70, bin_width=L_m / 10, px_size=px)
    assert len(df) == 10
    np.testing.assert_allclose(df.x_m, df.x_norm * L_m)
    assert df.n_px.sum() == pytest.approx(520 * 70, rel=0.01)


def test_bad_inputs_are_one_line_errors(bed):
    img, lab, heavy, light = bed
    with pytest.raises(InputError, match="same framing"):
        deposit_profile(img, heavy[:-10], light, **KW)
    with pytest.raises(InputError, match="outside"):
        deposit_profile(img, heavy, light, surface=SURF, below=12, height=200)
    with pytest.raises(InputError, match="no particles"):
        deposit_profile(np.full(SHAPE, 120, np.uint8), heavy, light, **KW)
    with pytest.raises(InputError, match="not clearly different"):
        deposit_profile(img, heavy, heavy, **KW)
    with pytest.raises(InputError, match="swapped"):
        deposit_profile(img, light, heavy, **KW)
    with pytest.raises(InputError, match="bins"):
        deposit_profile(img, heavy, light, surface=SURF, below=12, height=70, bins=5000)
    with pytest.raises(InputError, match="not both"):
        deposit_profile(img, heavy, light, box=[[40, 60], [500, 180], [500, 220], [40, 100]], surface=SURF)
    with pytest.raises(InputError, match="not found"):
        deposit_profile("/nonexistent/deposit.png", heavy, light, **KW)


def test_mixture_calibration_end_to_end(bed):
    img, lab, heavy, light = bed
    # images of uniform mixtures of known light fraction: 50:50 (alternating beads) and 25 % / 75 %
    mix50, lab50 = render_bed(0.5, shape=SHAPE, surface=SURF, seed=41, alternate=True)
    res0 = measure_deposit(img, heavy, light, **KW)
    res = measure_deposit(img, heavy, light, mixtures=[(mix50, 0.5)], **KW)
    cal = res.calibration
    assert cal.curve is not None and len(cal.mixtures) == 1
    # the grey response of discs is linear in the light area fraction: the fitted curve is
    # nearly the identity, and the profile barely moves
    grid = np.linspace(0, 1, 11)
    assert np.abs(cal.concentration(grid) - grid).max() < 0.05
    truth = box_truth(lab, res.box, res.edges)
    assert np.sqrt(np.mean((res.profile.c_light_raw - truth) ** 2)) <= 0.03
    assert np.abs(res.profile.c_light_raw - res0.profile.c_light_raw).max() < 0.05
    assert "curve" in res.to_json()["calibration"]
    with pytest.raises(InputError, match="wrong order"):
        measure_deposit(img, heavy, light, mixtures=[(mix50, 0.9), (render_bed(0.9, shape=SHAPE, surface=SURF,
                                                                                 seed=42)[0], 0.2)], **KW)
