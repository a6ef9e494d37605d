"""Automatic free-surface and repose-angle detection (issue 4 item 2, --surface auto)."""

import math

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.geometry import Surface
from heapseg.imaging import detect_free_surface, measure_deposit
from fakebed import render_bed


@pytest.mark.parametrize("surf, seed", [((40.0, 40.0, 560.0, 200.0), 1),     # 17.1 deg
                                        ((30.0, 60.0, 570.0, 278.0), 2),     # 22.0 deg
                                        ((50.0, 90.0, 550.0, 243.0), 3)])    # 17.0 deg, brighter bg
def test_detected_angle_within_half_a_degree(surf, seed):
    img, _ = render_bed(0.4, shape=(300, 600), surface=surf, seed=seed, gradient=0.15, noise=3.0,
                        grey_bg=150.0 if seed == 3 else 110.0)
    s, alpha = detect_free_surface(img)
    true = Surface(*surf)
    assert abs(alpha - true.alpha_deg) < 0.5
    # the detected line runs along the tops of the uppermost beads: parallel to the truth,
    # within a bead diameter of it over the whole extent
    for x in np.linspace(true.x0 + 20, true.x1 - 20, 5):
        assert abs(s.y_at(x) - true.y_at(x)) < 9.0
    # its extent covers the inclined part of the surface
    assert s.x0 < true.x0 + 20 and s.x1 > true.x1 - 20


def test_auto_surface_box_and_reported_angle():
    surf = (40.0, 40.0, 560.0, 200.0)
    img, _ = render_bed(0.5, shape=(300, 600), surface=surf, seed=5)
    h, _ = render_bed(0.0, shape=(300, 600), surface=surf, seed=6)
    l, _ = render_bed(1.0, shape=(300, 600), surface=surf, seed=7)
    res = measure_deposit(img, h, l, surface="auto", below=15, height=60, columns=(60, 540))
    assert res.surface_source == "detected"
    assert abs(res.alpha_deg - math.degrees(math.atan2(160, 520))) < 0.5
    np.testing.assert_allclose(res.box[[0, 1], 0], [60, 540])
    assert res.to_json()["surface"] == res.surface.points


def test_uniform_image_has_no_surface():
    with pytest.raises(InputError, match="no particles|uniform"):
        detect_free_surface(np.full((200, 300), 90, np.uint8))
