"""Locating particles in one frame with trackpy, and labelling their species.

Each frame is (optionally) background-subtracted and cropped to the flowing-layer
mask (or to column strips of the band around the surface), band-passed (an OpenCV
Gaussian of ``noise_size`` minus a box mean of one diameter, the same filter as
:func:`trackpy.bandpass` but several times faster); local maxima follow the rule of
:func:`trackpy.find.grey_dilation` (a pixel equal to the maximum of a disc of
diameter ``separation`` around it, above a percentile of the band-passed image) and
are refined to sub-pixel centroids as by trackpy's numba :func:`trackpy.refine.refine_com_arr`
(the same kernel, bit for bit, cached on disk: :func:`ptv._kernels.refine_com`).
Bright particles (ceramic, glass) are local maxima of the band-passed image; dark
steel beads (dark with a small specular highlight) are local maxima of the
band-passed *inverse* image, where the blurred highlight is a small dip that
:func:`trackpy.locate`'s centroid refinement averages over.  ``polarity="both"``
locates on both and merges features closer than half a diameter.
``polarity="any"`` does not assume a polarity: the centres are the peaks of a radial-symmetry
vote of the edges (:func:`symmetry_map`), for beads that are neither a bright nor a dark blob
(clear glass: a bright rim around what lies behind it; beads over a bright backdrop).

The per-pixel passes (box mean, band pass with the frame statistics' samples, local-maximum
test, plateaus, centroid image, close pairs) run in the numba kernels of :mod:`ptv._kernels`;
the same algorithm written with whole-array NumPy/OpenCV/cKDTree operations is the test
oracle ``tests/reference/locate_reference.py`` (same result; ``benchmarks/bench_locate.py``
measures both, and ``trackpy.locate`` on the same strips).

The species of a feature comes from its appearance: the smoothed grey level at its
rounded centre (a Gaussian-weighted mean over about the central third of the bead),
split in two classes by a threshold learned from the data (:func:`learn_species`: Otsu,
refined by a two-Gaussian fit, whose posterior is the confidence).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd

from heapseg.errors import InputError, check_positive
from heapseg.ptv import _kernels

__all__ = ["POLARITIES", "FEATURE_COLUMNS", "LocateParams", "locate_frame", "locate_array", "symmetry_map",
           "band_strips"]

#: The values of :attr:`LocateParams.polarity`.
POLARITIES = ("bright", "dark", "both", "any")

#: ``x, y``: centre (raw-image centroid); ``mass`` (band-passed); ``appearance``: the species feature.
FEATURE_COLUMNS = ["x", "y", "mass", "appearance"]
_COLUMNS_INDEX = pd.Index(FEATURE_COLUMNS)  # (immutable, shared: building it costs 3/4 of a DataFrame)


@dataclass(frozen=True)
class LocateParams:
    """How to find particles in a frame.

    Parameters
    ----------
    diameter_px : float
        Particle diameter in pixels (the trackpy feature size is the next odd integer).
    polarity : {"bright", "dark", "both", "any"}
        Bright particles, dark particles, or both: bright features plus dark ones at
        least 0.8 d from any bright one (dark beads darker than the background among
        bright ones).  Under frontal light steel beads are grey with a central highlight,
        brighter than the gaps, and ``"bright"`` finds both species.  ``"any"``: no
        polarity, the centres of radial symmetry of the edges (:func:`symmetry_map`):
        clear glass (a bright rim, the backdrop inside), beads over a bright backdrop
        (where ``"both"`` takes the bright gaps for beads).  ``minmass_frac``,
        ``noise_size``, ``percentile`` and ``refine_raw`` do not apply to it.
    minmass_frac : float
        Features with a band-passed mass below this fraction of the 90th percentile
        of the frame's masses are discarded (noise, gaps between beads).
    noise_size : float
        Gaussian smoothing (pixels) of the band pass.
    separation : float or None
        Minimum separation of features, pixels (default 0.7 diameter: dense layers).
    percentile : float
        trackpy's local-maximum percentile threshold.
    refine_raw : bool
        Final centroid on the smoothed raw image (unbiased displacements in dense
        layers) rather than on the band-passed one.
    """

    diameter_px: float
    polarity: str = "bright"
    minmass_frac: float = 0.08
    noise_size: float = 1.0
    separation: float | None = None
    percentile: float = 50.0
    refine_raw: bool = True

    def __post_init__(self):
        check_positive(self.diameter_px, "diameter_px")
        if self.diameter_px < 2:
            raise InputError(f"diameter_px must be >= 2 pixels, got {self.diameter_px}")
        if self.polarity not in POLARITIES:
            raise InputError(f"polarity must be bright, dark, both or any, got {self.polarity!r}")

    @property
    def size(self) -> int:
        """Odd integer feature diameter for trackpy."""
        s = int(math.ceil(self.diameter_px))
        return s if s % 2 else s + 1

    @property
    def sep(self) -> float:
        return 0.7 * self.diameter_px if self.separation is None else float(self.separation)


def _locate_params(diameter_px, options: dict) -> tuple[LocateParams, dict]:
    """``LocateParams`` from trackpy-style ``locate_frame(img, diameter_px, **options)`` (or
    the ``LocateParams`` given as second argument); the other keywords pass through."""
    names = {f.name for f in dataclasses.fields(LocateParams)} - {"diameter_px"}
    given = {k: options.pop(k) for k in list(options) if k in names}
    if isinstance(diameter_px, LocateParams):
        return (dataclasses.replace(diameter_px, **given) if given else diameter_px), options
    return LocateParams(float(diameter_px), **given), options


def locate_frame(img: np.ndarray, diameter_px, background: np.ndarray | None = None,
                 crop: tuple | None = None, mask: np.ndarray | None = None,
                 strips: list | None = None, **options) -> pd.DataFrame:
    """Locate particles in one grey frame, in trackpy's style.

    ``locate_frame(img, 11, polarity="any", separation=8)``.

    Parameters
    ----------
    img : ndarray
        Grey frame (uint8, uint16 or float).
    diameter_px : float or LocateParams
        Particle diameter in pixels (as ``trackpy.locate(img, diameter)``); a
        :class:`LocateParams` is accepted too (the earlier signature).
    **options
        Any :class:`LocateParams` field: ``polarity``, ``minmass_frac``, ``noise_size``,
        ``separation``, ``percentile``, ``refine_raw``.
    background : ndarray, optional
        Static background (same shape) subtracted first (|I - B| is not taken:
        the sign carries the bright/dark information).
    crop : (r0, r1, c0, c1), optional
        Only this window of the frame is processed (coordinates stay those of
        the full frame).
    mask : ndarray of bool, optional
        Features whose centre falls outside ``mask`` (full-frame shape) are dropped.
    strips : list of (r0, r1, c0, c1, x_lo, x_hi), optional
        Instead of ``crop``: process these windows (from :func:`band_strips`, column
        strips of a tilted band each cropped to its own rows) and keep from each the
        features with ``x_lo <= x < x_hi``.  The thresholds (local-maximum percentile,
        dark level, minimum mass) and the separation rule are the frame's, taken over
        the strips together, so a feature is found as in one window covering them all.

    Returns
    -------
    DataFrame with ``x, y`` (pixels, full frame), ``mass`` and ``appearance``
    (the smoothed grey level at the rounded centre: the species feature).

    Notes
    -----
    The steps are those of the straightforward NumPy/OpenCV implementation
    (``tests/reference/locate_reference.py``, the oracle of the tests and benchmarks),
    with the whole-array passes fused in the numba kernels of :mod:`ptv._kernels`; the
    result is the same.
    """
    params, rest = _locate_params(diameter_px, options)
    if rest:
        raise InputError(f"locate_frame: unknown option(s) {', '.join(sorted(rest))} "
                         f"(LocateParams fields: polarity, minmass_frac, noise_size, separation, percentile, "
                         f"refine_raw)")
    feats = _locate_windows(img, params, background, _windows(img, crop, strips), mask)
    if not feats.shape[1]:
        return pd.DataFrame(columns=FEATURE_COLUMNS)
    # one float64 block, each column contiguous
    return pd.DataFrame(np.ascontiguousarray(feats).T, columns=_COLUMNS_INDEX, copy=False)


def locate_array(img: np.ndarray, params: LocateParams, background: np.ndarray | None = None,
                 crop: tuple | None = None, mask: np.ndarray | None = None,
                 strips: list | None = None) -> np.ndarray:
    """:func:`locate_frame` as an ``(n, 4)`` float64 array, without building a DataFrame.

    For streaming pipelines; the columns are ``x, y, mass, appearance`` (:data:`FEATURE_COLUMNS`).

    Parameters
    ----------
    img : ndarray
        Grey frame.
    params : LocateParams
        Locator settings.
    background : ndarray, optional
        Static background subtracted first.
    crop : tuple, optional
        ``(r0, r1, c0, c1)``: locate in this window only.
    mask : ndarray of bool, optional
        Pixels where beads may be found.
    strips : list, optional
        Windows of :func:`band_strips`.

    Returns
    -------
    ndarray
        ``(n, 4)``: x, y (image pixels), mass, appearance.
    """
    return np.ascontiguousarray(_locate_windows(img, params, background, _windows(img, crop, strips), mask).T)


def _windows(img, crop, strips) -> list:
    """The windows of :func:`_locate_windows`: ``strips``, or one window (``crop`` or the
    frame) owning all its columns."""
    if strips is not None:
        return strips
    rows, cols = img.shape[:2]
    r0, r1, c0, c1 = (0, rows, 0, cols) if crop is None else (int(v) for v in crop)
    r0, c0 = max(0, r0), max(0, c0)
    r1, c1 = min(rows, max(r0, r1)), min(cols, max(c0, c1))
    return [(r0, r1, c0, c1, float(c0), float(c1))]


@functools.lru_cache(maxsize=16)
def _footprint(sep: float):
    """Radius, (dy, dx) offsets of the local-maximum disc of diameter ``sep`` (OpenCV's
    elliptic structuring element, as the reference's ``cv2.dilate``) and whether the
    plateau search must always run (the radius-``r`` disc is not inside that footprint)."""
    import cv2

    r = max(1, int(sep) // 2)
    fp = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)).astype(bool)
    dy, dx = np.nonzero(fp)
    dy, dx = dy - r, dx - r
    keep = (dy != 0) | (dx != 0)
    # nearest first: a pixel on a slope fails at its first (larger) neighbour
    order = np.argsort(dy[keep] ** 2 + dx[keep] ** 2, kind="stable")
    # is the plateau disc (radius r) inside the footprint?  then two maxima closer than r are equal
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    inside = bool(np.all(fp[yy ** 2 + xx ** 2 <= r * r]))
    return r, dy[keep][order].astype(np.int64), dx[keep][order].astype(np.int64), not inside


@functools.lru_cache(maxsize=16)
def _com_mask(rad: int):
    """The centroid disc of :func:`ptv._kernels.refine_com` (trackpy's ``binary_mask``)."""
    return _kernels.com_mask(rad)


def _percentile_or(x: np.ndarray, p: float, default):
    """``np.percentile(x, p)`` (linear method, in ``x``'s dtype) bit for bit, from one
    :func:`numpy.partition` of the two order statistics it interpolates (``np.percentile``
    itself costs 5-20x more on these samples: ``benchmarks/bench_locate.py --kernels``);
    ``default`` for an empty ``x``."""
    n = x.size
    if n == 0:
        return default
    v = (n - 1) * np.true_divide(p, 100)
    k = int(np.floor(v))
    g = float(v - k)
    k1 = min(k + 1, n - 1)
    part = np.partition(x, [k, k1] if k1 > k else k)
    a, b = x.dtype.type(part[k]), x.dtype.type(part[k1])
    d = b - a  # NumPy's _lerp, in the sample's dtype
    return b - d * (1 - g) if g >= 0.5 else a + d * g


_SCRATCH = threading.local()


class _Scratch:
    """Scratch arrays of one window shape: the float image, smoothed image, box mean,
    band pass, centroid image (float32), candidate indices (int64) and plateau marks
    (uint8, zeroed; :func:`ptv._kernels.maxima` leaves them zeroed)."""

    def __init__(self, shape):
        self.shape = shape
        self.f, self.smooth, self.bg, self.bp, self.ri = (np.empty(shape, np.float32) for _ in range(5))
        self.cand = np.empty(shape[0] * shape[1], np.int64)
        self.mark = np.zeros(shape, np.uint8)


def _scratch(k: int, shape: tuple) -> _Scratch:
    """Window ``k``'s scratch arrays of this thread, reused from frame to frame while its
    shape holds (fresh arrays of a few hundred kB cost page faults every frame)."""
    d = getattr(_SCRATCH, "d", None)
    if d is None:
        d = _SCRATCH.d = {}
    sc = d.get(k)
    if sc is None or sc.shape != shape:
        sc = d[k] = _Scratch(shape)
    return sc


def _locate_windows(img, params, background, strips, mask):
    """:func:`locate_frame` over windows ``(r0, r1, c0, c1, x_lo, x_hi)`` with the frame's
    thresholds (see ``strips`` there): a ``(4, n)`` float64 array, rows :data:`FEATURE_COLUMNS`."""
    import cv2

    p = params
    if p.polarity == "any":
        return _locate_symmetric(img, p, background, strips, mask)
    box = int(round(p.diameter_px)) | 1
    rad = max(1, int(round(0.5 * p.diameter_px)))  # centroid radius; border margin rad + 1
    fr, fdy, fdx, always = _footprint(p.sep)
    signs = [sg for sg, pol in ((1, ("bright", "both")), (-1, ("dark", "both"))) if p.polarity in pol]
    geo = []
    for k, (r0, r1, c0, c1, lo, hi) in enumerate(strips):
        h, w = img[r0:r1, c0:c1].shape[:2]
        if h and w:
            # the columns this strip owns (for the frame statistics: every pixel counted once)
            a = min(w, max(0, int(math.ceil(lo)) - c0))
            b = min(w, max(0, int(math.ceil(hi)) - c0))
            geo.append((k, r0, r1, c0, c1, lo, hi, a, b))
    npos = sum(((r1 - r0 + 1) // 2) * ((b - a + 1) // 2) for _k, r0, r1, _c0, _c1, _lo, _hi, a, b in geo)
    nsamp = sum(((r1 - r0 + 3) // 4) * ((b - a + 3) // 4) for _k, r0, r1, _c0, _c1, _lo, _hi, a, b in geo)
    pos = np.empty(npos, np.float32)
    samp = np.empty(nsamp, np.float32)
    win = []
    first = [0.0, 0, 0]  # vmax, n_pos, n_samp of the first polarity's band pass
    for k, r0, r1, c0, c1, lo, hi, a, b in geo:
        src = img[r0:r1, c0:c1]
        sc = _scratch(k, src.shape)
        f = sc.f
        np.copyto(f, src, casting="unsafe")  # = astype(float32)
        if background is not None:
            f -= background[r0:r1, c0:c1].astype(np.float32, copy=False)
        smooth = f
        if p.noise_size > 0:
            smooth = cv2.GaussianBlur(f, (0, 0), p.noise_size, dst=sc.smooth)
        bg = sc.bg
        if background is None and src.dtype in (np.uint8, np.uint16) and min(src.shape) >= box:
            _kernels.box_mean(src, box, bg)  # = the cv2.blur below, bit for bit, twice as fast
        else:
            cv2.blur(f, (box, box), dst=bg, borderType=cv2.BORDER_REFLECT)
        if signs:  # the first polarity's band pass now, while the window is in the cache
            vm, first[1], first[2] = _kernels.band_pass(smooth, bg, signs[0], a, b, sc.bp, pos, first[1], samp, first[2])
            first[0] = max(first[0], float(vm))
        win.append((r0, c0, lo, hi, a, b, smooth, bg, sc))
    parts = []
    for sign in signs:
        # band pass of every window, with the frame's samples for the thresholds
        bps = [w[-1].bp for w in win]
        if sign == signs[0]:
            vmax, n_pos, n_samp = first
        else:
            n_pos = n_samp = 0
            vmax = 0.0
            for (r0, c0, lo, hi, a, b, sm, bg, sc), bp in zip(win, bps):
                vm, n_pos, n_samp = _kernels.band_pass(sm, bg, sign, a, b, bp, pos, n_pos, samp, n_samp)
                vmax = max(vmax, float(vm))
        if vmax <= 0:
            parts.append(np.zeros((4, 0)))
            continue
        # as trackpy: the percentile of the positive band-passed pixels, floored at 1e-6 max
        thr = max(float(_percentile_or(pos[:n_pos], p.percentile, 0.0)), 1e-6 * vmax)
        # the dark level of the smoothed raw image (its 5th percentile) for the centroids
        dark = np.float32(_percentile_or(samp[:n_samp], 5, 0.0))
        # (compared in float32, as NumPy compares a float32 array with a Python float)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a = _window_features(bps, win, p, sign, np.float32(thr), dark, rad, (fr, fdy, fdx, always))
        n = a.shape[1]
        if n:
            # of refined features closer than the separation the stronger (trackpy's where_close),
            # then those above minmass_frac of the 90th-percentile mass (of the strong features:
            # a frame mostly of empty background does not lower the bar for noise)
            a = a[:, _kernels.close_pairs_keep(a[0], a[1], a[2], float(p.sep))]
            ref = float(_percentile_or(a[2], 90, 0.0))
            a = a[:, a[2] > p.minmass_frac * ref]
        parts.append(a)
    feats = parts[0] if len(parts) == 1 else _merge_dark(parts[0], parts[1], 0.8 * p.diameter_px)
    if mask is not None and feats.shape[1]:
        xi = np.clip(np.rint(feats[0]).astype(np.intp), 0, mask.shape[1] - 1)
        yi = np.clip(np.rint(feats[1]).astype(np.intp), 0, mask.shape[0] - 1)
        feats = feats[:, mask[yi, xi]]
    return feats


def _window_features(bps, win, p, sign, thr, dark, rad, footprint) -> np.ndarray:
    """Features of every window, one window at a time (its arrays still in the cache): local
    maxima of its band pass above ``thr``, centroids by :func:`ptv._kernels.refine_com` (trackpy's
    :func:`trackpy.refine.refine_com_arr`),
    the features it owns.  Returns rows x, y, mass, appearance (full frame), windows in order."""
    fr, fdy, fdx, always = footprint
    my, mx = _com_mask(rad)
    out = []
    for bp, (r0, c0, lo, hi, _a, _b, sm, _bg, sc) in zip(bps, win):
        nc = _kernels.candidates(bp, thr, rad + 1, sc.cand)
        rc = np.empty((nc, 2), np.int64)
        n = _kernels.maxima(bp, sc.cand, nc, rad + 1, fdy, fdx, fr, sc.mark, rc, always)
        if not n:
            continue
        rc = rc[:n]
        if p.refine_raw:
            # centroids on the smoothed raw image above its dark level, not the band-passed
            # one: the box-mean background of the band pass includes the neighbours (static
            # relative to a moving bead), which pulls centroids back and shrinks displacements
            # by ~15 % in dense layers; the raw centroid follows the bead
            ri = sc.ri
            _kernels.refine_image(sm, sign, dark, ri)
        else:
            ri = bp
        # trackpy's refine_com_arr(ri, ri, rad, rc, max_iterations=2, engine="numba",
        # characterize=False), bit for bit, from a kernel cached on disk
        c = np.empty((n, 3))
        _kernels.refine_com(ri, rad, rc, 2, 0.6, my, mx, c)
        # appearance: the smoothed grey level at the rounded centre (a Gaussian-weighted
        # mean over about the central third of the bead), from the feature's own window
        f = np.empty((4, n))
        out.append(f[:, :_kernels.collect(c, rc, r0, c0, float(lo), float(hi), 0.2 * p.diameter_px, sm, f, 0)])
    return np.concatenate(out, axis=1) if out else np.zeros((4, 0))


# --- polarity "any": centres of radial symmetry -------------------------------------

#: Vote radii of :func:`symmetry_map`, in units of the bead radius.
_SYM_SCALES = (0.9, 1.0)
_SYM_GRAD_FRAC = 0.05   # edge pixels: gradient above this fraction of the 99th percentile
_SYM_MIN_GRAD = 0.004   # ... and above this fraction of the image's full scale per pixel
_SYM_SIGMA = 0.25       # smoothing of the votes, in bead radii
_SYM_PEAK_FRAC = 0.3    # peaks above this fraction of the 90th percentile of the frame's peaks
_SYM_SAT = 0.25         # a vote weighs min(1, gradient / (this fraction of the 99th percentile))


def _sym_gradients(img, background, noise_size):
    import cv2

    f = img.astype(np.float32)
    if background is not None:
        f = f - background.astype(np.float32, copy=False)
    if noise_size > 0:
        f = cv2.GaussianBlur(f, (0, 0), noise_size)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    return f, gx, gy, np.hypot(gx, gy)


def _sym_votes(gx, gy, mag, thr, radius_px):
    """The vote map of :func:`symmetry_map` from gradients, edge threshold ``thr`` (the
    weights saturate at ``thr * _SYM_SAT / _SYM_GRAD_FRAC``).

    The votes are summed by :func:`ptv._kernels.sym_votes`, bit for bit the NumPy passes of
    ``tests/reference/locate_reference.py`` (one ``bincount`` per vote radius, direction and
    splat corner) at a fraction of their cost; the step lengths and thresholds are rounded
    to float32 here as NumPy rounds a Python float beside the float32 gradients."""
    import cv2

    h, w = mag.shape
    steps = np.array([sg * s * radius_px for s in _SYM_SCALES for sg in (1.0, -1.0)], np.float32)
    acc = _kernels.sym_votes(gx, gy, mag, np.float32(thr), np.float32(thr * (_SYM_SAT / _SYM_GRAD_FRAC)), steps)
    return cv2.GaussianBlur(acc.reshape(h, w).astype(np.float32), (0, 0), _SYM_SIGMA * radius_px)


def symmetry_map(img: np.ndarray, diameter_px: float, background: np.ndarray | None = None,
                 noise_size: float = 1.0) -> np.ndarray:
    """Radial-symmetry vote map of a grey frame: high at the centres of round beads of any look.

    Every edge pixel (gradient magnitude above 5 % of the frame's 99th percentile, after a
    Gaussian of ``noise_size``) casts one vote at 0.9 R and at R (R = d/2) along its gradient,
    *both ways* (a fast radial-symmetry transform, Loy & Zelinsky 2003, with orientation votes
    only and no polarity), splatted bilinearly and smoothed by a Gaussian of R/4.  A bead's
    outline -- dark steel against bright gaps, a bright ceramic disc, or the bright rim of a
    clear glass bead around the backdrop it shows -- votes for its centre; the gaps between
    beads get few votes.  Counting votes, not gradient magnitude, makes a faint bead next to
    bright ones peak as high as they do.

    Parameters
    ----------
    img : ndarray
        Grey frame.
    diameter_px : float
        Bead diameter, pixels.
    background : ndarray, optional
        Static background subtracted first.
    noise_size : float
        Gaussian smoothing before the gradients, pixels.

    Returns
    -------
    ndarray
        The vote map, the frame's shape.
    """
    d = check_positive(diameter_px, "diameter_px")
    _f, gx, gy, mag = _sym_gradients(np.asarray(img), background, noise_size)
    thr = _SYM_GRAD_FRAC * float(np.percentile(mag, 99)) if mag.size else 0.0
    return _sym_votes(gx, gy, mag, max(thr, 1e-12), 0.5 * d)


def _full_scale_of(img: np.ndarray) -> float:
    """The grey level of white: the integer type's maximum, 1 for a normalised float image."""
    if np.issubdtype(img.dtype, np.integer):
        return float(np.iinfo(img.dtype).max)
    top = float(np.nanmax(img)) if img.size else 1.0
    return 1.0 if top <= 1.0 else top


def _locate_symmetric(img, p, background, strips, mask):
    """:func:`_locate_windows` for ``polarity="any"``: peaks of :func:`symmetry_map` in each
    window (the edge threshold and the peak threshold are the frame's, over the windows
    together), sub-pixel by a parabola through the peak and its four neighbours; ``mass`` is
    the vote at the peak, ``appearance`` the grey level at the rounded centre smoothed by a
    Gaussian of 0.2 d."""
    import cv2

    rad = max(1, int(round(0.5 * p.diameter_px)))
    fr = max(1, int(p.sep) // 2)
    foot = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * fr + 1, 2 * fr + 1))
    grads = []
    for r0, r1, c0, c1, lo, hi in strips:
        sub = img[r0:r1, c0:c1]
        if sub.size == 0:
            continue
        bg = None if background is None else background[r0:r1, c0:c1]
        grads.append(((r0, c0, lo, hi), sub, bg, _sym_gradients(sub, bg, p.noise_size)))
    if not grads:
        return np.zeros((4, 0))
    allmag = np.concatenate([g[3][3].ravel() for g in grads])
    # an edge is a gradient of at least _SYM_MIN_GRAD of full scale per pixel: a frame
    # without contrast (flat, or noise only) has no bead outlines to vote
    thr = max(_SYM_GRAD_FRAC * float(np.percentile(allmag, 99)), _SYM_MIN_GRAD * _full_scale_of(img), 1e-12)
    scale = np.float32(1.0)  # appearance in the image's units, as the other polarities
    out = []
    for (r0, c0, lo, hi), sub, bg, (f, gx, gy, mag) in grads:
        S = _sym_votes(gx, gy, mag, thr, 0.5 * p.diameter_px)
        h, w = S.shape
        peak = (S >= cv2.dilate(S, foot)) & (S > 0)
        m = rad + 1  # border margin, as the other polarities
        peak[:m] = False
        peak[h - m:] = False
        peak[:, :m] = False
        peak[:, w - m:] = False
        yy, xx = np.nonzero(peak)
        c, lft, rgt = S[yy, xx], S[yy, xx - 1], S[yy, xx + 1]
        up, dn = S[yy - 1, xx], S[yy + 1, xx]
        with np.errstate(divide="ignore", invalid="ignore"):
            ox = np.clip(0.5 * (lft - rgt) / np.minimum(lft - 2 * c + rgt, -1e-12), -0.5, 0.5)
            oy = np.clip(0.5 * (up - dn) / np.minimum(up - 2 * c + dn, -1e-12), -0.5, 0.5)
        x = xx + ox + c0
        y = yy + oy + r0
        own = (x >= lo) & (x < hi)
        raw = sub.astype(np.float32) if bg is None else sub.astype(np.float32) - bg.astype(np.float32)
        app = cv2.GaussianBlur(raw, (0, 0), 0.2 * p.diameter_px)[yy, xx] * scale
        out.append(np.vstack([x, y, c, app])[:, own])
    feats = np.concatenate(out, axis=1)
    if feats.shape[1]:
        ref = float(np.percentile(feats[2], 90))
        feats = feats[:, feats[2] > _SYM_PEAK_FRAC * ref]
    if mask is not None and feats.shape[1]:
        xi = np.clip(np.rint(feats[0]).astype(np.intp), 0, mask.shape[1] - 1)
        yi = np.clip(np.rint(feats[1]).astype(np.intp), 0, mask.shape[0] - 1)
        feats = feats[:, mask[yi, xi]]
    return feats.astype(np.float64)


def _merge_dark(bright: np.ndarray, dark: np.ndarray, dist: float) -> np.ndarray:
    """Bright features, plus the dark ones farther than ``dist`` from every bright one
    (arrays of rows ``x, y, ...``, one column a feature).

    In a dense layer the band-passed inverse image also peaks in the dark gaps between
    bright beads (about 0.58 d from three bead centres); a dark bead among bright ones
    has its bright neighbours a diameter away.
    """
    if dark.shape[1] == 0 or bright.shape[1] == 0:
        return bright if dark.shape[1] == 0 else dark
    from scipy.spatial import cKDTree

    dd, _ = cKDTree(bright[:2].T).query(dark[:2].T)
    return np.concatenate([bright, dark[:, dd > dist]], axis=1)


def band_strips(surface, shape, zmin: float, zmax: float, xmin: float, xmax: float,
                n: int, margin: float) -> list:
    """Column strips covering the band ``zmin <= zs <= zmax, xmin <= xs <= xmax`` of a surface.

    The band (a parallelogram in the image) is cut into ``n`` strips of equal width in image
    x; each strip's window is the band's rows over the strip's columns, widened by ``margin``
    pixels on every side (so that filters and centroids of the features the strip owns see the
    same pixels as in an uncut window).

    Parameters
    ----------
    surface : Surface
        The free surface line.
    shape : (rows, cols)
        Frame shape.
    zmin, zmax : float
        The band's extent normal to the surface, pixels (z = 0 on the surface, up positive).
    xmin, xmax : float
        Its extent along the surface from the upstream point, pixels.
    n : int
        Number of strips.
    margin : float
        Pixels added around each window.

    Returns
    -------
    list of tuple
        ``[(r0, r1, c0, c1, x_lo, x_hi), ...]`` for :func:`locate_frame`, or ``[]`` when the
        band misses the frame.
    """
    rows, cols = shape
    # the band's outline in the image, sampled every pixel
    per = []
    for (xa, za), (xb, zb) in (((xmin, zmin), (xmax, zmin)), ((xmax, zmin), (xmax, zmax)),
                               ((xmax, zmax), (xmin, zmax)), ((xmin, zmax), (xmin, zmin))):
        m = int(math.ceil(math.hypot(xb - xa, zb - za))) + 2
        t = np.linspace(0.0, 1.0, m)
        per.append(surface.to_image(xa + t * (xb - xa), za + t * (zb - za)))
    x = np.concatenate([q[0] for q in per])
    y = np.concatenate([q[1] for q in per])
    lo, hi = max(0.0, float(x.min())), min(float(cols), float(x.max()))
    if hi - lo < 1 or y.max() < 0 or y.min() >= rows:
        return []
    edges = np.linspace(lo, hi, max(1, int(n)) + 1)
    edges[-1] = cols if hi >= cols - 1 else hi  # the last strip owns up to the frame edge
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (x >= a - margin) & (x <= b + margin)
        if not sel.any():
            continue
        r0 = int(max(0, math.floor(y[sel].min() - margin)))
        r1 = int(min(rows, math.ceil(y[sel].max() + margin)))
        c0 = int(max(0, math.floor(a - margin)))
        c1 = int(min(cols, math.ceil(b + margin)))
        if r1 - r0 >= 3 and c1 - c0 >= 3:
            out.append((r0, r1, c0, c1, float(a), float(b)))
    return out


# --- species ---------------------------------------------------------------------


