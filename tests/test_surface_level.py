"""Where z = 0 is, from the tracked grains' detected heights (kinematics.surface_level).

The oracle is the construction: detected heights are drawn around known top-layer centres
(the top of the beads at z = 0, centres half a diameter below, each species' centroid
shifted by a known offset), so the offset to find is known exactly."""

from types import SimpleNamespace

import numpy as np
import pytest

from heapseg.kinematics import surface_level

D = 8.0
SIGMA = 0.6      # location noise, px


def _acc(heights_by_species):
    he = np.arange(-3.0, 1.5 + 1e-9, 0.05) * D
    h = np.zeros((2, he.size - 1))
    for c, z in enumerate(heights_by_species):
        h[c] = np.histogram(z, he)[0]
    return SimpleNamespace(d=D, he=he, h=h, _species={"light": 0, "heavy": 1})


def _layers(rng, n_per_layer, shift, layers=(0, 1, 2)):
    """Detected heights of rows of beads: centres at -(j + 1/2) d (row j), moved by ``shift``."""
    return np.concatenate([rng.normal(-(j + 0.5) * D + shift, SIGMA + 0.25 * D * (j > 0), n)
                           for j, n in zip(layers, n_per_layer)])


def test_mixed_top_gives_the_mean_of_the_species_shifts():
    rng = np.random.default_rng(1)
    light = _layers(rng, (3000, 3000, 3000), shift=+1.0)
    heavy = _layers(rng, (3000, 3000, 3000), shift=-0.6)
    lev = surface_level(_acc([light, heavy]))
    assert lev["by_species"]["light"] == pytest.approx(1.0 + 1.2 * SIGMA, abs=0.5)
    assert lev["by_species"]["heavy"] == pytest.approx(-0.6 + 1.2 * SIGMA, abs=0.5)
    assert lev["offset"] == pytest.approx(0.2 + 1.2 * SIGMA, abs=0.4)
    assert lev["used"] == ["heavy", "light"]


def test_a_species_that_does_not_reach_the_top_is_left_out():
    """A segregated top: light in the top row, heavy only from the second row down, and dark
    gaps between the top beads detected above the surface and called heavy.  z = 0 follows
    the light top layer; the heavy 'top layer' (a diameter low) and the gaps are not used."""
    rng = np.random.default_rng(2)
    light = _layers(rng, (6000, 2000, 1500), shift=+0.7)
    heavy = np.concatenate([_layers(rng, (300, 4000, 4000), shift=0.0),
                            rng.uniform(-0.25 * D, 0.5 * D, 1500)])      # the gaps, above the surface
    lev = surface_level(_acc([light, heavy]))
    assert lev["used"] == ["light"]
    assert lev["offset"] == pytest.approx(0.7 + 1.2 * SIGMA, abs=0.5)
    # with every species counted by its detections (the former rule), z = 0 moved by > d/4
    tot = {k: v for k, v in zip(("light", "heavy"), (light.size, heavy.size))}
    pooled = sum(lev["by_species"][k] * tot[k] for k in tot) / sum(tot.values())
    assert abs(pooled - lev["offset"]) > 0.25 * D
