"""ptv._kernels.refine_com (the centroid refinement cached on disk) against its oracle,
trackpy's numba refine_com_arr: bit for bit on the features ptv.locate really refines, and
on hostile images (features at the border, off-centre starts that move the disc, plateaus,
long iteration counts)."""

import numpy as np
import pytest

from heapseg.ptv import _kernels as _peaks
from heapseg.ptv.locate import LocateParams, locate_array

trackpy_refine = pytest.importorskip("trackpy.refine")


def _trackpy(image, radius, coords, iters):
    return trackpy_refine.refine_com_arr(image, image, radius, coords.astype(float), max_iterations=iters,
                                         engine="numba", characterize=False)


def _ours(image, radius, coords, iters):
    my, mx = _peaks.com_mask(radius)
    out = np.empty((len(coords), 3))
    _peaks.refine_com(image, radius, coords, iters, 0.6, my, mx, out)
    return out


def test_mask_is_trackpys():
    from trackpy.masks import binary_mask

    for r in (1, 2, 3, 5, 6, 9):
        my, mx = _peaks.com_mask(r)
        want = np.asarray(binary_mask(r, 2).nonzero(), np.int16)
        assert np.array_equal(my, want[0]) and np.array_equal(mx, want[1])


@pytest.mark.parametrize("polarity", ["bright", "both"])
def test_located_features_bit_for_bit(monkeypatch, polarity):
    """Every call locate_array makes on a rendered heap frame (band-passed and raw centroid
    images; the whole frame and two strips) gives exactly trackpy's centroids and masses."""
    from heapseg.synthetic.video import HeapVideo

    v = HeapVideo(shape=(300, 600), n_frames=2, seed=3)
    img = v.render(list(v.states(0, 2))[1])
    calls = []
    real = _peaks.refine_com

    def spy(image, radius, coords, iters, thresh, my, mx, out):
        real(image, radius, coords, iters, thresh, my, mx, out)
        calls.append((image.copy(), radius, coords.copy(), iters, thresh, out.copy()))

    monkeypatch.setattr(_peaks, "refine_com", spy)
    strips = [(20, 300, 0, 320, 0.0, 300.0), (0, 280, 280, 600, 300.0, 600.0)]
    for refine_raw, st in ((True, None), (False, None), (True, strips)):
        f = locate_array(img, LocateParams(10.0, polarity=polarity, refine_raw=refine_raw), strips=st)
        assert f.shape[0] > 300  # beads found
    assert len(calls) >= 2
    n = 0
    for image, radius, coords, iters, thresh, out in calls:
        assert iters == 2 and thresh == 0.6 and image.dtype == np.float32
        want = _trackpy(image, radius, coords, iters)
        assert np.array_equal(out, want)  # bit for bit
        n += len(coords)
    assert n > 1000


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("iters", [1, 2, 10])
def test_hostile_images_bit_for_bit(dtype, iters):
    """Random lumpy images, starts anywhere a disc fits (touching every border), starts a few
    pixels off the blob (the disc walks, and is clamped at the border), flat plateaus."""
    rng = np.random.default_rng(11)
    h, w = 61, 83
    yy, xx = np.mgrid[:h, :w]
    img = rng.random((h, w)) * 0.2
    for _ in range(25):
        cy, cx, s = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(1.5, 4)
        img += np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * s * s))
    img[20:30, 40:52] = 2.0  # a plateau
    img = img.astype(dtype)
    for radius in (2, 4, 5):
        ys = np.arange(radius, h - radius)
        xs = np.arange(radius, w - radius)
        coords = np.array([(y, x) for y in ys[::3] for x in xs[::3]] +
                          [(radius, radius), (h - radius - 1, w - radius - 1), (radius, w - radius - 1)], np.int64)
        got, want = _ours(img, radius, coords, iters), _trackpy(img, radius, coords, iters)
        assert np.array_equal(got, want), (radius, np.abs(got - want).max())
        if iters > 1:  # the walk happened: some centroids are more than a pixel from their start
            assert np.any(np.abs(got[:, :2] - coords).max(axis=1) > 1.0)


def test_empty():
    img = np.ones((20, 20), np.float32)
    assert _ours(img, 3, np.zeros((0, 2), np.int64), 2).shape == (0, 3)
