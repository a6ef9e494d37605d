"""Renderer: sub-pixel centres, anti-aliased area, oblique-light shift, bit depths, determinism."""

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.synthetic.render import (MATERIALS, Material, RenderStyle, centroid_offset, highlight_offset,
                              light_direction, optics_truth, render_frame, render_particles)

SHAPE = (200, 320)
WIN = 8  # half window (px) for the centroid; particles sit 30 px apart


def _isolated(seed=3, n=60):
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(10) * 30 + 20, np.arange(6) * 30 + 20)
    x = gx.ravel() + rng.uniform(-0.5, 0.5, n)
    y = gy.ravel() + rng.uniform(-0.5, 0.5, n)
    d = rng.uniform(9.0, 11.0, n)  # the paper's +-10 % about 10 px
    return x, y, d


def _centroids(img, x, y, background):
    """Ordinary intensity centroid of (I - background) in a window round each bead."""
    out = []
    for cx, cy in zip(x, y):
        i0, j0 = int(round(cy)), int(round(cx))
        win = img[i0 - WIN:i0 + WIN + 1, j0 - WIN:j0 + WIN + 1].astype(float) - background
        yy, xx = np.mgrid[i0 - WIN:i0 + WIN + 1, j0 - WIN:j0 + WIN + 1]
        out.append(((win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()))
    return np.array(out)


@pytest.mark.parametrize("ss", [1, 2])
@pytest.mark.parametrize("material", ["ceramic", "steel", "glass", "hd_ceramic"])
def test_frontal_centroid_within_0p1_px(material, ss):
    x, y, d = _isolated()
    style = RenderStyle(supersample=ss)
    img = render_frame(SHAPE, x, y, d, True, light_material=material, style=style)
    c = _centroids(img, x, y, style.background * 255)
    err = np.hypot(c[:, 0] - x, c[:, 1] - y)
    assert err.max() < 0.03, err.max()  # issue: within 0.1 px; measured 0.006-0.025 px (glass, ss 1)
    assert centroid_offset(10.0, material, style) == pytest.approx((0.0, 0.0), abs=1e-9)


@pytest.mark.parametrize("material", ["ceramic", "steel", "hd_ceramic", "glass"])
def test_oblique_light_shift_matches_truth(material):
    x, y, d = _isolated(seed=5)
    style = RenderStyle(light_dir=light_direction(azimuth_deg=200, elevation_deg=45), bit_depth=16)
    img = render_frame(SHAPE, x, y, d, True, light_material=material, style=style)
    c = _centroids(img, x, y, style.background * 65535)
    off = np.array([centroid_offset(di, material, style) for di in d])
    # light from the left and a little above: the centroid moves left and up
    assert np.all(off[:, 0] < -0.1) and np.all(off[:, 1] < 0)
    measured = c - np.c_[x, y]
    assert np.abs(measured - off).max() < 0.03      # measured 0.020-0.027 px
    # and the shift is real: ignoring it would be off by more than the tolerance
    assert np.abs(measured).max(axis=0)[0] > 0.1
    # the truth section written beside images states the same shift (per diameter)
    t = optics_truth(style, "steel", material, 10.0)
    assert t["centroid_offset_px"]["light"] == pytest.approx(list(centroid_offset(10.0, material, style)))
    np.testing.assert_allclose(np.array(t["centroid_offset_per_diameter"]["light"]) * d[:, None], off, rtol=1e-9)


def test_centroid_offset_scales_with_diameter():
    style = RenderStyle(light_dir=light_direction(270, 60))
    a = centroid_offset(10.0, "ceramic", style)
    b = centroid_offset(20.0, "ceramic", style)
    assert b[1] == pytest.approx(2 * a[1], rel=1e-3) and a[1] < 0
    hx, hy = highlight_offset(10.0, style)
    # Blinn half vector of light at 60 deg elevation from above: 15 deg off axis
    assert hx == pytest.approx(0, abs=1e-12) and hy == pytest.approx(-5 * np.sin(np.radians(15)), rel=1e-9)


@pytest.mark.parametrize("ss", [1, 3])
def test_antialiased_area_equals_disc_area(ss):
    flat = Material(albedo=1.0, ambient=1.0, specular=0.0, shininess=1.0)
    style = RenderStyle(background=0.0, materials={"flat": flat, "steel": MATERIALS["steel"]}, supersample=ss)
    x, y, d = _isolated(seed=7)
    scene = render_particles(SHAPE, x, y, d, True, light_material="flat", style=style)
    area = [scene[int(round(cy)) - WIN:int(round(cy)) + WIN + 1, int(round(cx)) - WIN:int(round(cx)) + WIN + 1].sum()
            for cx, cy in zip(x, y)]
    np.testing.assert_allclose(area, np.pi * (d / 2) ** 2, rtol=0.01)


def test_species_look():
    """Steel dark with a bright centre spot, ceramic bright, glass bright ring round a greyer centre."""
    x, y, d = np.array([20.0, 50.0, 80.0]), np.array([20.0, 20.0, 20.0]), 14.0
    img = render_frame((40, 100), x, y, d, [False, True, True], light_material="ceramic").astype(float)
    steel, ceramic = img[13:28, 13:28], img[13:28, 43:58]
    assert steel.mean() < 0.5 * ceramic.mean()
    assert img[20, 20] > 200 and img[20, 23] < 80  # small specular spot
    g = render_frame((40, 100), x, y, d, True, light_material="glass").astype(float)
    row = g[20, 43:58]  # centre at index 7; R = 7 px, ring peak at r = 0.87 R ~ 6 px
    ring, grey, spot = max(row[1], row[13]), min(row[4], row[10]), row[7]
    assert ring > 1.5 * grey and spot > 1.5 * grey and grey > 2 * 0.06 * 255


def test_bit_depths_consistent():
    x, y, d = _isolated()
    for style in (RenderStyle(), RenderStyle.experiment()):
        a = render_frame(SHAPE, x, y, d, x > 150, style=style.with_(bit_depth=8), rng=11)
        b = render_frame(SHAPE, x, y, d, x > 150, style=style.with_(bit_depth=16), rng=11)
        assert a.dtype == np.uint8 and b.dtype == np.uint16
        assert np.abs(b / 257.0 - a).max() <= 0.5 + 1e-9


def test_same_seed_same_bytes():
    x, y, d = _isolated()
    style = RenderStyle.experiment()
    a = render_frame(SHAPE, x, y, d, x > 150, style=style, rng=42)
    b = render_frame(SHAPE, x, y, d, x > 150, style=style, rng=42)
    c = render_frame(SHAPE, x, y, d, x > 150, style=style, rng=43)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


def test_edges_and_bad_input():
    # beads partly outside the frame are clipped, not wrapped
    img = render_frame((20, 20), [-3.0, 19.5], [10.0, 25.0], 10.0, True, style=RenderStyle(background=0))
    assert img[:, 0].max() > 100  # the part of the left bead inside the frame (x <= 2)
    assert img[:, 3:].max() == 0  # nothing wraps round; the bead below the frame is invisible
    with pytest.raises(InputError, match="heavy_material"):
        render_frame((10, 10), [5], [5], 4, False, heavy_material="gold")
    with pytest.raises(InputError, match="bit_depth"):
        RenderStyle(bit_depth=12)
    with pytest.raises(InputError, match="diameter"):
        render_frame((10, 10), [5], [5], -1, False)
    with pytest.raises(InputError, match="light_dir"):
        RenderStyle(light_dir=(0, 0, -1))
