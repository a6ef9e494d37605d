"""Box construction/validation and the affine rectification (issue 4 items 2-3)."""

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.geometry import Surface
from heapseg.imaging.box import box_from_corners, box_from_surface, check_box_in_image
from heapseg.imaging.rectify import box_rectifier

BOX = [[20.3, 30.7], [250.6, 110.2], [250.6, 150.9], [20.3, 71.4]]


def test_corners_map_to_rectangle_and_inverse_round_trips():
    b = box_from_corners(BOX)
    r = box_rectifier(b, oversample=2)
    assert r.width == int(np.ceil(230.3 * 2)) and r.height == int(np.ceil(40.7 * 2))
    u, v = r.to_strip(b[:, 0], b[:, 1])
    np.testing.assert_allclose(u, [-0.5, r.width - 0.5, r.width - 0.5, -0.5], atol=1e-3)
    np.testing.assert_allclose(v, [-0.5, -0.5, r.height - 0.5, r.height - 0.5], atol=1e-3)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0, 300, 20), rng.uniform(0, 200, 20)
    np.testing.assert_allclose(r.to_image(*r.to_strip(x, y)), (x, y), atol=1e-6)
    # a rectified column is one image column: u depends on x only (vertical box sides)
    assert abs(r.matrix[0, 1]) < 1e-9


@pytest.mark.parametrize("oversample", [1, 2, 3.5])
def test_rectified_samples_are_sub_pixel_exact_on_a_linear_image(oversample):
    # bilinear interpolation reproduces a linear field exactly: any error is the map's
    yy, xx = np.mgrid[0:200, 0:300].astype(float)
    img = 3 * xx + 2 * yy
    r = box_rectifier(box_from_corners(BOX), oversample=oversample)
    s = r.warp(img)
    v, u = np.mgrid[0:r.height, 0:r.width].astype(float)
    x, y = r.to_image(u, v)
    # 1e-3 grey levels on a 3 grey/px slope = 3e-4 px
    assert np.abs(s - (3 * x + 2 * y)).max() < 1e-3


def test_column_means_average_whole_columns_with_fractional_edges():
    # image columns alternate 0/100: the mean over a box spanning [20.25, 60.75] must be the
    # integral of the bilinear interpolant over exactly that span
    img = np.tile(np.where(np.arange(120) % 2 == 0, 0.0, 100.0), (80, 1))
    b = box_from_corners([[20.25, 10], [60.75, 10], [60.75, 50], [20.25, 50]])
    r = box_rectifier(b, oversample=8)
    xs = np.linspace(20.25, 60.75, 400001)
    exact = np.interp(xs, np.arange(120), img[0]).mean()
    assert r.warp(img).mean() == pytest.approx(exact, abs=0.05)


def test_box_validation_errors():
    with pytest.raises(InputError, match="vertical"):
        box_from_corners([[0, 0], [100, 40], [105, 80], [0, 40]])
    with pytest.raises(InputError, match="degenerate|reversed"):
        box_from_corners([[100, 0], [0, 40], [0, 80], [100, 40]])
    with pytest.raises(InputError, match="degenerate|upside"):
        box_from_corners([[0, 40], [100, 80], [100, 40], [0, 0]])
    with pytest.raises(InputError, match="parallel"):
        box_from_corners([[0, 0], [100, 40], [100, 90], [0, 40]])
    with pytest.raises(InputError, match="8 numbers"):
        box_from_corners([1, 2, 3])
    with pytest.raises(InputError, match="outside"):
        check_box_in_image(box_from_corners(BOX), (100, 300))
    check_box_in_image(box_from_corners(BOX), (200, 300))
    with pytest.raises(InputError, match="--below"):
        box_from_surface(Surface(0, 0, 100, 30), None, 20)


def test_box_from_surface_follows_the_surface():
    s = Surface(40, 50, 440, 190)
    b = box_from_surface(s, 10, 30)
    np.testing.assert_allclose(b, [[40, 60], [440, 200], [440, 230], [40, 90]])
    b2 = box_from_surface(s, 10, 30, columns=(140, 340))
    assert b2[0, 1] == pytest.approx(s.y_at(140) + 10)
