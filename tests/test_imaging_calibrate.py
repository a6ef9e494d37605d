"""Grey-level calibration and binning (issue 4 items 4-5)."""

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.imaging.calibrate import fit_mixtures, two_point
from heapseg.imaging.profile import column_weights, make_bin_edges, profile_table


def _columns(c, gain, phi=0.88, i_heavy=40.0, i_light=200.0, bg=100.0):
    """Mean column grey of a bed: packing fraction phi of beads, gaps showing bg, times a lighting gain."""
    return gain * (phi * (c * i_light + (1 - c) * i_heavy) + (1 - phi) * bg)


def test_per_column_calibration_cancels_an_illumination_gradient():
    x = (np.arange(400) + 0.5) / 400
    gain = 1 + 0.15 * (x - 0.5) + 0.1 * (x - 0.5) ** 2          # 15 % gradient plus a vignette
    c_true = 0.2 + 0.6 * x
    cal = two_point(_columns(0.0, gain), _columns(1.0, gain), ref_smooth=0.0)
    np.testing.assert_allclose(cal.concentration(cal.normalise(_columns(c_true, gain))), c_true, atol=1e-12)
    # the mean-only calibration cannot: it is off by the gradient (several percent at the ends)
    mean = two_point(_columns(0.0, gain), _columns(1.0, gain), mode="mean")
    err = np.abs(mean.normalise(_columns(c_true, gain)) - c_true).max()
    assert err > 0.03
    # smoothing the references leaves a smooth gradient intact (to 1e-3 in c)
    sm = two_point(_columns(0.0, gain), _columns(1.0, gain), ref_smooth=0.02)
    assert np.abs(sm.normalise(_columns(c_true, gain)) - c_true).max() < 2e-3


def test_references_not_clearly_different_or_swapped_are_errors():
    h = np.full(50, 100.0)
    with pytest.raises(InputError, match="not clearly different"):
        two_point(h, h * 1.01)
    with pytest.raises(InputError, match="swapped"):
        two_point(h * 2, h)
    cal = two_point(h * 2, h, light_darker=True)       # allowed when said so
    assert cal.normalise(np.array([150.0]))[0] == pytest.approx(0.5)
    # references equal over part of the box: an error for the bins there
    l = np.full(400, 200.0)
    l[100:140] = 101.0
    cal = two_point(np.full(400, 100.0), l, ref_smooth=0.0)
    with pytest.raises(InputError, match="not clearly different in bin 5"):
        profile_table(np.full((10, 400), 150.0), cal, make_bin_edges(20), box_height_px=10, box_width_px=400,
                      length_px=400)


def test_mixture_curve_recovers_a_nonlinear_response_and_rejects_wrong_order():
    # a detector with a saturating response: s = f(c) nonlinear; mixtures at 0.25, 0.5, 0.75
    cs = np.array([0.25, 0.5, 0.75])
    f = lambda c: c + 0.3 * c * (1 - c)                 # noqa: E731
    cal = two_point(np.full(10, 50.0), np.full(10, 150.0), mode="mean")
    cal2 = fit_mixtures(cal, [(f(c), c, 50 + 100 * f(c)) for c in cs])
    grid = np.linspace(0, 1, 11)
    np.testing.assert_allclose(cal2.concentration(f(grid)), grid, atol=0.01)
    assert cal2.fit_rms < 0.01 and cal2.summary()["curve"]
    with pytest.raises(InputError, match="wrong order"):
        fit_mixtures(cal, [(0.7, 0.25, 0), (0.3, 0.75, 0)])
    with pytest.raises(InputError, match="between 0 and 1"):
        fit_mixtures(cal, [(0.5, 1.2, 0)])


def test_bins_and_weights():
    edges = make_bin_edges(20)
    assert len(edges) == 21 and edges[0] == 0 and edges[-1] == 1
    w = column_weights(333, edges)                      # 333 columns do not divide into 20 bins
    np.testing.assert_allclose(w.sum(axis=0), 1.0)      # each column counted once in total
    np.testing.assert_allclose(w.sum(axis=1), 333 / 20)
    e = make_bin_edges(bin_width=0.02, length_m=0.4)
    assert len(e) == 21
    for bad in (dict(bins=0), dict(bins=2.5), dict(bin_width=-1, length_m=1), dict(bin_width=0.01),
                dict(bin_width=5.0, length_m=0.4), dict(bins=500, n_cols_px=100)):
        with pytest.raises(InputError):
            make_bin_edges(**bad)


def test_profile_table_of_a_known_strip():
    rng = np.random.default_rng(0)
    width = 400
    x = (np.arange(width) + 0.5) / width
    s = np.tile(0.1 + 0.8 * x, (64, 1)) + rng.normal(0, 0.05, (64, width))
    cal = two_point(np.zeros(width), np.ones(width), ref_smooth=0)
    df = profile_table(s, cal, make_bin_edges(10), box_height_px=32, box_width_px=200, length_px=210,
                       px_size=1e-3)
    assert list(df.columns) == ["x_norm", "c_light", "c_light_raw", "stderr", "n_px", "x_m"]
    np.testing.assert_allclose(df.c_light_raw, 0.1 + 0.8 * df.x_norm, atol=4 * 0.05 / np.sqrt(64 * 40))
    assert (df.n_px == 32 * 20).all()
    np.testing.assert_allclose(df.x_m, df.x_norm * 0.21)
    # the slab standard error estimates the true scatter of the bin means (white noise here)
    expected = 0.05 / np.sqrt(64 * 40)
    assert df.stderr.mean() == pytest.approx(expected, rel=0.35)
