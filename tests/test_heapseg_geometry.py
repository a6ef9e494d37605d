"""Surface frame round trip and box construction."""

import math

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.geometry import Surface, box_below_surface, box_x_norm


def test_surface_frame_round_trip_and_signs():
    s = Surface(100, 50, 900, 50 + 800 * math.tan(math.radians(20)))
    assert s.alpha_deg == pytest.approx(20)
    xs, zs = s.to_surface(s.x1, s.y1)
    assert xs == pytest.approx(s.length) and zs == pytest.approx(0, abs=1e-9)
    # a point straight below the upstream point is inside the heap: z < 0
    _, z = s.to_surface(100, 80)
    assert z == pytest.approx(-30 * math.cos(s.alpha))
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 1000, 50), rng.uniform(0, 500, 50)
    np.testing.assert_allclose(s.to_image(*s.to_surface(x, y)), (x, y), atol=1e-9)


def test_box_below_surface_is_parallel_and_vertical():
    s = Surface(0, 0, 100, 40)
    box = box_below_surface(s, below=10, height=20)
    assert box[0, 0] == box[3, 0] and box[1, 0] == box[2, 0]
    assert (box[1, 1] - box[0, 1]) / (box[1, 0] - box[0, 0]) == pytest.approx(0.4)
    np.testing.assert_allclose(box_x_norm(box, [0, 50, 100]), [0, 0.5, 1])
    with pytest.raises(InputError):
        box_below_surface(s, below=10, height=0)
    with pytest.raises(InputError):
        Surface(10, 0, 5, 0)
