"""ptv.locate's fast path (numba kernels of ptv._kernels) against the straightforward
implementation (tests/reference/locate_reference.py: NumPy, OpenCV dilation, cKDTree) and against
the true bead positions of a rendered heap frame."""

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from heapseg.errors import InputError
from heapseg.geometry import Surface
from heapseg.ptv import _kernels as _peaks
from heapseg.ptv.locate import LocateParams, _percentile_or, locate_array, locate_frame
from reference.locate_reference import _ref_maxima, _ref_sym_votes, _reference_locate

D = 10.0


@pytest.fixture(scope="module")
def heap_frame():
    """One rendered frame of the default synthetic heap (1000x540, d = 10 px, ~2800 beads),
    its true bead centres, the strips the pipeline locates in and a static background."""
    from heapseg.synthetic.video import HeapVideo

    v = HeapVideo(n_frames=2, seed=5)
    st = list(v.states(0, 2))[1]
    img = v.render(st)
    from heapseg.ptv.tracker import _strips_for

    s = v.surface_at(1)
    s = s if isinstance(s, Surface) else Surface.from_points(s)
    strips = _strips_for(s, img.shape, D, 14, 3)
    rng = np.random.default_rng(1)
    bg = rng.normal(0, 3, img.shape).astype(np.float32)
    return img, np.c_[st.x, st.y], strips, bg


def _agree(a, b):
    """Fraction of reference features ``a`` with a feature of ``b`` within 0.01 px (and the
    same appearance), and the relative count difference."""
    assert list(a.columns) == list(b.columns) == ["x", "y", "mass", "appearance"]
    assert len(a) > 0
    if len(b) == 0:
        return 0.0, 1.0
    dd, ii = cKDTree(b[["x", "y"]].to_numpy()).query(a[["x", "y"]].to_numpy())
    same = (dd < 0.01) & np.isclose(a["appearance"].to_numpy(), b["appearance"].to_numpy()[ii], atol=1e-4)
    return same.mean(), abs(len(a) - len(b)) / len(a)


@pytest.mark.parametrize("polarity", ["bright", "dark", "both"])
def test_fast_path_equals_reference_in_strips(heap_frame, polarity):
    img, _, strips, bg = heap_frame
    lp = LocateParams(D, polarity=polarity)
    for background in (None, bg):
        a = _reference_locate(img, lp, background=background, strips=strips)
        b = locate_frame(img, lp, background=background, strips=strips)
        same, dn = _agree(a, b)
        assert len(a) > 500
        assert same >= 0.995 and dn <= 0.005, (polarity, background is None, same, dn)
        # the mass (the minimum-mass cut) and the order of the features are the reference's
        n = min(len(a), len(b))
        assert np.mean(np.isclose(a["mass"].to_numpy()[:n], b["mass"].to_numpy()[:n], rtol=1e-6)) >= 0.99
        # the array form is the same table
        arr = locate_array(img, lp, background=background, strips=strips)
        assert arr.shape == (len(b), 4) and arr.flags.c_contiguous and np.array_equal(arr, b.to_numpy())


@pytest.mark.parametrize("case", ["full", "crop+mask", "uint16", "float", "separation", "not-raw"])
def test_fast_path_equals_reference_windows(heap_frame, case):
    img, _, strips, _ = heap_frame
    lp = LocateParams(D)
    kw = {}
    if case == "crop+mask":
        mask = np.zeros(img.shape, bool)
        mask[100:400, 200:900] = True
        kw = dict(crop=(60, 450, 150, 950), mask=mask)
    elif case == "uint16":
        img = img.astype(np.uint16) * 200
    elif case == "float":
        img = img.astype(float) / 255.0
    elif case == "separation":  # a footprint wider than the border margin (r = 10 > 6)
        lp = LocateParams(D, separation=2 * D, percentile=30.0)
    elif case == "not-raw":
        lp = LocateParams(D, refine_raw=False, noise_size=0.0)
    a = _reference_locate(img, lp, **kw)
    b = locate_frame(img, lp, **kw)
    same, dn = _agree(a, b)
    assert same >= 0.995 and dn <= 0.005, (case, same, dn)
    if case == "crop+mask":
        assert b["x"].between(200, 900).all() and b["y"].between(100, 400).all()


def test_fast_path_finds_the_true_beads(heap_frame):
    """Against the truth: the beads of the band found, each once, sub-pixel centres."""
    img, xy, strips, _ = heap_frame
    f = locate_frame(img, LocateParams(D), strips=strips)
    dd, ii = cKDTree(xy).query(f[["x", "y"]].to_numpy())
    assert len(f) > 1500
    assert np.mean(dd < 0.3 * D) > 0.99                    # (almost) no false features
    assert len(np.unique(ii[dd < 0.3 * D])) == np.sum(dd < 0.3 * D)  # no bead twice
    assert np.median(dd) < 0.3                             # px, d = 10 px beads with noise and blur
    assert f[["x", "y", "mass", "appearance"]].dtypes.eq(np.float64).all()


def test_blank_frame_has_no_features():
    f = locate_frame(np.full((60, 80), 7, np.uint8), LocateParams(D), strips=[(0, 60, 0, 80, 0.0, 80.0)])
    assert len(f) == 0 and list(f.columns) == ["x", "y", "mass", "appearance"]
    assert locate_array(np.full((60, 80), 7, np.uint8), LocateParams(D)).shape == (0, 4)
    assert len(locate_frame(np.zeros((60, 80), np.uint8), LocateParams(D, polarity="both"))) == 0


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_percentile_is_numpys(dtype):
    rng = np.random.default_rng(0)
    for t in range(300):
        n = int(rng.integers(1, 3000))
        x = (rng.random(n) * 10 ** rng.uniform(-3, 3)).astype(dtype)
        if t % 3 == 0:
            x = np.round(x, 1).astype(dtype)  # heavy ties
        if t % 7 == 0:
            x[:] = x[0]
        for p in (5, 50, 90, 37.5):
            a, b = np.percentile(x, p), _percentile_or(x, p, None)
            assert a == b and a.dtype == b.dtype, (n, p, a, b)


@pytest.mark.parametrize("sep", [2.5, 7.0, 20.0])
def test_maxima_are_the_dilation_rule(sep):
    """Local maxima with plateaus (quantised values) and thresholds: the same pixels as
    OpenCV dilation + the k-d tree plateau rule of the reference."""
    import cv2

    from heapseg.ptv.locate import _footprint

    rng = np.random.default_rng(int(sep * 10))
    for t in range(20):
        h, w = rng.integers(15, 90, 2)
        img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
        img = np.round(img * rng.choice([20, 200, 5000])).astype(np.float32)  # plateaus
        thr = float(np.percentile(img, rng.uniform(0, 90)))
        margin = int(rng.integers(1, 8))
        ref = _ref_maxima(img, sep, margin, 50.0, thr)
        r, dy, dx, always = _footprint(sep)
        cand = np.empty(img.size, np.int64)
        nc = _peaks.candidates(img, np.float32(thr), margin, cand)
        rc = np.empty((nc, 2), np.int64)
        for alw in {always, True}:  # (the shortcut on ties, and the search always run)
            n = _peaks.maxima(img, cand, nc, margin, dy, dx, r, np.zeros(img.shape, np.uint8), rc, alw)
            assert np.array_equal(rc[:n], ref), (sep, t, alw)


def test_close_pairs_are_where_close():
    """Of two features closer than the separation the weaker is dropped (every pair, ties
    to the first), as the reference's cKDTree.query_pairs rule."""
    rng = np.random.default_rng(3)
    for t in range(30):
        n = int(rng.integers(0, 400))
        x, y = rng.uniform(0, 100, n), rng.uniform(0, 60, n)
        mass = np.round(rng.uniform(0, 5, n))  # ties
        sep = float(rng.choice([rng.uniform(0.5, 9), 1e-3, 0.0]))  # (tiny: coarser cells)
        if t % 5 == 0 and n:
            x[: n // 3], y[: n // 3] = x[0], y[0]  # coincident points
        keep = np.ones(n, bool)
        for i, j in sorted(cKDTree(np.c_[x, y]).query_pairs(sep)):
            keep[j if mass[i] >= mass[j] else i] = False
        assert np.array_equal(_peaks.close_pairs_keep(x, y, mass, sep), keep)


def test_box_mean_is_opencv_blur():
    """The integer box mean equals cv2.blur of the float image (BORDER_REFLECT), bit for bit."""
    import cv2

    rng = np.random.default_rng(4)
    for t in range(60):
        k = int(rng.choice([3, 5, 9, 11, 21]))
        h, w = rng.integers(k, 90, 2)
        dt = (np.uint8, np.uint16)[t % 2]
        u = rng.integers(0, np.iinfo(dt).max + 1, (h, 2 * w)).astype(dt)[:, ::2]  # a strided view
        out = np.empty(u.shape, np.float32)
        _peaks.box_mean(u, k, out)
        assert np.array_equal(out, cv2.blur(u.astype(np.float32), (k, k), borderType=cv2.BORDER_REFLECT)), (k, h, w, dt)


def test_symmetry_votes_are_numpys(heap_frame):
    """polarity "any"'s vote map (ptv._kernels.sym_votes) equals the NumPy bincount passes of
    the reference bit for bit: heap strips with and without a background, the frame's and
    lower edge thresholds, other radii, noise in 8 and 16 bits, and a frame without edges."""
    from heapseg.ptv.locate import _SYM_GRAD_FRAC, _sym_gradients, _sym_votes

    img, _, strips, bg = heap_frame
    rng = np.random.default_rng(6)
    cases = [(img[r0:r1, c0:c1], None if b is None else b[r0:r1, c0:c1])
             for r0, r1, c0, c1, _, _ in strips[:3] for b in (None, bg)]
    cases += [((rng.random((90, 130)) * 255).astype(np.uint8), None),
              ((rng.random((70, 110)) * 65535).astype(np.uint16), None), (np.zeros((40, 50), np.uint8), None)]
    for sub, b in cases:
        _, gx, gy, mag = _sym_gradients(sub, b, 1.0)
        for q in (99.0, 50.0):
            thr = max(_SYM_GRAD_FRAC * float(np.percentile(mag, q)), 1e-12)
            for rad in (0.5 * D, 3.37):
                assert np.array_equal(_sym_votes(gx, gy, mag, thr, rad), _ref_sym_votes(gx, gy, mag, thr, rad)), \
                    (sub.shape, sub.dtype, b is None, q, rad)


def test_threads_do_not_share_scratch(heap_frame):
    """The kernels release the GIL and the scratch buffers are per thread: frames located
    concurrently in threads give the sequential result."""
    from concurrent.futures import ThreadPoolExecutor

    img, _, strips, _ = heap_frame
    lp = LocateParams(D)
    imgs = [img, np.ascontiguousarray(img[:, ::-1]), np.ascontiguousarray(img[::-1]), 255 - img]
    seq = [locate_frame(im, lp, strips=strips) for im in imgs]
    with ThreadPoolExecutor(4) as ex:
        for _ in range(3):
            par = list(ex.map(lambda im: locate_frame(im, lp, strips=strips), imgs))
            for a, b in zip(seq, par):
                assert np.array_equal(a.to_numpy(), b.to_numpy())


def test_locate_frame_takes_trackpys_keyword_style_and_the_old_params():
    """``locate_frame(img, diameter_px, **options)`` as trackpy.locate(img, diameter, ...) is
    called; a LocateParams as second argument still works and gives the same features."""
    yy, xx = np.mgrid[0:80, 0:100]
    centres = [(20.3, 25.1), (52.7, 40.4), (80.2, 60.6)]
    img = sum(200 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 2.5 ** 2)) for x, y in centres)
    img = (img + 10).astype(np.uint8)
    a = locate_frame(img, 10.0, polarity="bright", separation=7.0)
    b = locate_frame(img, LocateParams(10.0, polarity="bright", separation=7.0))
    pd.testing.assert_frame_equal(a, b)
    got = sorted(zip(a.x.round(0), a.y.round(0)))
    assert got == sorted((round(x), round(y)) for x, y in centres)
    with pytest.raises(InputError, match="unknown option"):
        locate_frame(img, 10.0, minmass=5)
