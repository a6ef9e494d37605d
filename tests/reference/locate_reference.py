"""The straightforward implementation of :func:`heapseg.ptv.locate.locate_frame` (NumPy, OpenCV,
cKDTree): the oracle the numba kernels of :mod:`heapseg.ptv._kernels` are tested and benchmarked
against (``tests/test_ptv_locate.py``, ``benchmarks/bench_locate.py``).  Same arguments, same result.

It lived in the production module until the performance audit (issue 12); the package keeps
only the fast path.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd

from heapseg.ptv.locate import FEATURE_COLUMNS, LocateParams

__all__ = ["reference_locate", "ref_maxima", "_ref_sym_votes"]


def _ref_threshold(samples, vmax: float, percentile: float) -> float:
    """trackpy's local-maximum threshold: the ``percentile`` of the positive band-passed
    pixels (``samples``: a sub-sample of them), floored at 1e-6 of the maximum."""
    pos = samples[samples > 0]
    return max(float(np.percentile(pos, percentile)) if pos.size else 0.0, 1e-6 * vmax)


def _ref_maxima(bp: np.ndarray, sep: float, margin: int, percentile: float, thr: float | None = None) -> np.ndarray:
    """Integer (row, col) local maxima of ``bp`` at least ``sep/2`` apart (OpenCV dilation).

    The same rule as :func:`trackpy.find.grey_dilation` (a pixel equal to the maximum of
    a disc of diameter ``sep`` around it, above the ``percentile`` of the image), at a
    fraction of the cost.  ``thr`` overrides the percentile threshold (strips of a frame
    share the frame's).
    """
    import cv2
    from scipy.spatial import cKDTree

    r = max(1, int(sep) // 2)
    fp = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    dil = cv2.dilate(bp, fp)
    if thr is None:
        # as trackpy: the percentile of the positive band-passed pixels
        thr = _ref_threshold(bp[::2, ::2], float(bp.max()), percentile)
    cand = np.flatnonzero(bp.ravel() > thr)
    cand = cand[bp.ravel()[cand] == dil.ravel()[cand]]
    rr, cc = np.divmod(cand, bp.shape[1])
    inside = ((rr >= margin) & (rr < bp.shape[0] - margin) & (cc >= margin) & (cc < bp.shape[1] - margin))
    rc = np.c_[rr[inside], cc[inside]]
    if len(rc) > 1:  # flat tops give several equal maxima: keep one per plateau
        pairs = cKDTree(rc).query_pairs(r, output_type="ndarray")
        if len(pairs):
            drop = np.zeros(len(rc), bool)
            drop[np.maximum(pairs[:, 0], pairs[:, 1])] = True
            rc = rc[~drop]
    return rc


def _ref_dark_level(samples) -> np.float32:
    """Dark level of the smoothed raw image (its 5th percentile) for the centroids."""
    return np.float32(np.percentile(samples, 5))


def _ref_candidates(bp: np.ndarray, p: LocateParams, smooth: np.ndarray | None, thr: float | None = None,
                dark: np.float32 | None = None):
    """Refined centroids ``(cx, cy, mass, rc)`` of the maxima of ``bp`` (window coordinates).

    The centroid is taken on the lightly smoothed raw image above its dark level (``smooth``),
    not on the band-passed one: the box-mean background of the band pass includes the
    neighbours (static relative to a moving bead), which pulls centroids back and shrinks
    measured displacements by ~15 % in dense layers; the raw centroid follows the bead.
    """
    from trackpy.refine import refine_com_arr

    r = max(1, int(round(0.5 * p.diameter_px)))
    rc = _ref_maxima(bp, p.sep, r + 1, p.percentile, thr)
    if len(rc) == 0:
        z = np.zeros(0)
        return z, z, z, np.zeros((0, 2), int)
    if smooth is None:
        sm = bp
    else:
        sm = smooth - (_ref_dark_level(smooth[::4, ::4]) if dark is None else dark)
        np.maximum(sm, 0, out=sm)
        sm += np.float32(1e-3)  # never an all-zero window (numba refine divides by its mass)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = refine_com_arr(sm, sm, r, rc.astype(float), max_iterations=2, engine="numba", characterize=False)
    cy, cx = c[:, 0].copy(), c[:, 1].copy()  # (y, x, mass): trackpy's column order
    # a dim bead beside bright ones can be pulled towards them: keep the peak pixel then
    far = ~(np.hypot(cx - rc[:, 1], cy - rc[:, 0]) <= 0.2 * p.diameter_px)
    cx[far], cy[far] = rc[far, 1], rc[far, 0]
    # integrated brightness above the dark level (refine_com's mass): separates beads from noise
    return cx, cy, c[:, 2].copy(), rc


def _ref_select_idx(x, y, mass, p: LocateParams) -> np.ndarray:
    """Indices of the features kept: of refined features closer than the separation the
    stronger (trackpy's ``where_close``), then those above ``minmass_frac`` of the
    90th-percentile mass."""
    from scipy.spatial import cKDTree

    idx = np.arange(len(x))
    if len(x) > 1:
        pairs = cKDTree(np.c_[x, y]).query_pairs(p.sep, output_type="ndarray")
        if len(pairs):
            drop = np.zeros(len(x), bool)
            weak = np.where(mass[pairs[:, 0]] >= mass[pairs[:, 1]], pairs[:, 1], pairs[:, 0])
            drop[weak] = True
            idx = idx[~drop]
    m = mass[idx]
    # relative to the strong features (the 90th percentile), so that a frame mostly of
    # empty background does not lower the bar for noise
    ref = float(np.percentile(m, 90)) if len(m) else 0.0
    return idx[m > p.minmass_frac * ref]


def _ref_select(f: pd.DataFrame, p: LocateParams) -> pd.DataFrame:
    """:func:`_ref_select_idx` on a feature table."""
    keep = _ref_select_idx(f["x"].to_numpy(float), f["y"].to_numpy(float), f["mass"].to_numpy(float), p)
    return f.iloc[keep].reset_index(drop=True)


def _ref_locate_on(bp: np.ndarray, p: LocateParams, smooth: np.ndarray | None = None) -> pd.DataFrame:
    """Maxima of the band-passed image, centroids refined with :func:`trackpy.refine.refine_com`
    (see :func:`_ref_candidates`), close pairs and weak features dropped (:func:`_ref_select`)."""
    empty = pd.DataFrame(columns=["x", "y", "mass"])
    if not bp.size or float(bp.max()) <= 0:
        return empty
    cx, cy, mass, _ = _ref_candidates(bp, p, smooth)
    if len(cx) == 0:
        return empty
    return _ref_select(pd.DataFrame({"x": cx, "y": cy, "mass": mass}), p)


def _ref_merge_dark(bright: pd.DataFrame, dark: pd.DataFrame, dist: float) -> pd.DataFrame:
    """Bright features, plus the dark ones farther than ``dist`` from every bright one.

    In a dense layer the band-passed inverse image also peaks in the dark gaps between
    bright beads (about 0.58 d from three bead centres); a dark bead among bright ones
    has its bright neighbours a diameter away.
    """
    if len(dark) == 0 or len(bright) == 0:
        return bright if len(dark) == 0 else dark
    from scipy.spatial import cKDTree

    dd, _ = cKDTree(bright[["x", "y"]].to_numpy()).query(dark[["x", "y"]].to_numpy())
    return pd.concat([bright, dark[dd > dist]], ignore_index=True)


def _reference_locate(img: np.ndarray, params: LocateParams, background: np.ndarray | None = None,
                 crop: tuple | None = None, mask: np.ndarray | None = None,
                 strips: list | None = None) -> pd.DataFrame:
    """The straightforward implementation of :func:`locate_frame` (NumPy, OpenCV, cKDTree), kept
    as the reference its fast path is tested and benchmarked against: same arguments, same result."""
    if strips is not None:
        return _ref_locate_strips(img, params, background, strips, mask)
    r0 = c0 = 0
    if crop is not None:
        r0, r1, c0, c1 = crop
        img = img[r0:r1, c0:c1]
        if background is not None:
            background = background[r0:r1, c0:c1]
    f = img.astype(np.float32)
    if background is not None:
        f = f - background.astype(np.float32)
    import cv2

    parts = []
    smooth = cv2.GaussianBlur(f, (0, 0), params.noise_size) if params.noise_size > 0 else f
    box = int(round(params.diameter_px)) | 1
    bg = cv2.blur(f, (box, box), borderType=cv2.BORDER_REFLECT)
    if params.polarity in ("bright", "both"):
        bp = np.maximum(smooth - bg, 0)  # = bandpass(f): Gaussian minus box mean
        parts.append(_ref_locate_on(bp, params, smooth if params.refine_raw else None))
    if params.polarity in ("dark", "both"):
        bp = np.maximum(bg - smooth, 0)  # = bandpass(-f)
        parts.append(_ref_locate_on(bp, params, -smooth if params.refine_raw else None))
    feats = parts[0] if len(parts) == 1 else _ref_merge_dark(parts[0], parts[1], 0.8 * params.diameter_px)
    return _ref_finish(feats, smooth, r0, c0, mask)


def _ref_finish(feats, smooth, r0, c0, mask):
    """Appearance, full-frame coordinates and the mask of located features (window coordinates)."""
    if len(feats):
        f = smooth
        # appearance: the smoothed grey level at the centre (a Gaussian-weighted mean over
        # about the central third of the bead)
        xi = np.clip(np.rint(feats["x"].to_numpy(float)).astype(int), 0, f.shape[1] - 1)
        yi = np.clip(np.rint(feats["y"].to_numpy(float)).astype(int), 0, f.shape[0] - 1)
        feats = feats.assign(appearance=smooth[yi, xi].astype(float))
        feats["x"] = feats["x"].astype(float) + c0
        feats["y"] = feats["y"].astype(float) + r0
        if mask is not None:
            xi = np.clip(np.rint(feats["x"]).astype(int), 0, mask.shape[1] - 1)
            yi = np.clip(np.rint(feats["y"]).astype(int), 0, mask.shape[0] - 1)
            feats = feats[mask[yi, xi]]
    else:
        feats = pd.DataFrame(columns=FEATURE_COLUMNS)
    return feats[FEATURE_COLUMNS].reset_index(drop=True)


def _ref_locate_strips(img, params, background, strips, mask):
    """:func:`locate_frame` over column strips with shared thresholds (see ``strips`` there)."""
    import cv2

    box = int(round(params.diameter_px)) | 1
    win = []
    for r0, r1, c0, c1, lo, hi in strips:
        f = img[r0:r1, c0:c1].astype(np.float32)
        if background is not None:
            f = f - background[r0:r1, c0:c1].astype(np.float32)
        smooth = cv2.GaussianBlur(f, (0, 0), params.noise_size) if params.noise_size > 0 else f
        bg = cv2.blur(f, (box, box), borderType=cv2.BORDER_REFLECT)
        # the columns this strip owns (for the frame statistics: every pixel counted once)
        a, b = max(0, int(math.ceil(lo)) - c0), max(0, int(math.ceil(hi)) - c0)
        win.append((r0, c0, lo, hi, a, b, smooth, bg))
    parts = []
    for sign, pol in ((1, ("bright", "both")), (-1, ("dark", "both"))):
        if params.polarity not in pol:
            continue
        bps = [np.maximum(sm - bg, 0) if sign > 0 else np.maximum(bg - sm, 0) for *_, sm, bg in win]
        vmax = max((float(bp.max()) for bp in bps if bp.size), default=0.0)
        if vmax <= 0:
            parts.append(pd.DataFrame(columns=["x", "y", "mass", "_s"]))
            continue
        thr = _ref_threshold(np.concatenate([bp[::2, w[4]:w[5]:2].ravel() for bp, w in zip(bps, win)]),
                         vmax, params.percentile)
        dark = None
        if params.refine_raw:
            dark = _ref_dark_level(np.concatenate([(sign * w[6][::4, w[4]:w[5]:4]).ravel() for w in win]))
        fs = []
        for k, (bp, w) in enumerate(zip(bps, win)):
            r0, c0, lo, hi = w[:4]
            cx, cy, mass, _ = _ref_candidates(bp, params, sign * w[6] if params.refine_raw else None, thr, dark)
            x = cx + c0
            own = (x >= lo) & (x < hi)
            fs.append(np.c_[x[own], cy[own] + r0, mass[own], np.full(int(own.sum()), k)])
        a = np.concatenate(fs) if fs else np.zeros((0, 4))
        a = a[_ref_select_idx(a[:, 0], a[:, 1], a[:, 2], params)]
        parts.append(pd.DataFrame(a, columns=["x", "y", "mass", "_s"]))
    feats = parts[0] if len(parts) == 1 else _ref_merge_dark(parts[0], parts[1], 0.8 * params.diameter_px)
    if not len(feats):
        return pd.DataFrame(columns=FEATURE_COLUMNS)
    # appearance from each feature's own strip (window coordinates there)
    app = np.empty(len(feats))
    sidx = feats["_s"].to_numpy().astype(int)
    for k in np.unique(sidx):
        r0, c0, *_, sm, _bg = win[k]
        sel = sidx == k
        xi = np.clip(np.rint(feats["x"].to_numpy(float)[sel] - c0).astype(int), 0, sm.shape[1] - 1)
        yi = np.clip(np.rint(feats["y"].to_numpy(float)[sel] - r0).astype(int), 0, sm.shape[0] - 1)
        app[sel] = sm[yi, xi]
    feats = feats.assign(x=feats["x"].astype(float), y=feats["y"].astype(float), appearance=app)
    if mask is not None:
        xi = np.clip(np.rint(feats["x"]).astype(int), 0, mask.shape[1] - 1)
        yi = np.clip(np.rint(feats["y"]).astype(int), 0, mask.shape[0] - 1)
        feats = feats[mask[yi, xi]]
    return feats[FEATURE_COLUMNS].reset_index(drop=True)


reference_locate = _reference_locate
ref_maxima = _ref_maxima


def _ref_sym_votes(gx, gy, mag, thr, radius_px):
    """:func:`heapseg.ptv.locate._sym_votes` as NumPy: every edge pixel votes at 0.9 R and R
    both ways along its gradient, splatted bilinearly (one ``bincount`` per radius, direction
    and corner), then smoothed -- the oracle of :func:`heapseg.ptv._kernels.sym_votes`."""
    import cv2

    from heapseg.ptv.locate import _SYM_GRAD_FRAC, _SYM_SAT, _SYM_SCALES, _SYM_SIGMA

    h, w = mag.shape
    yy, xx = np.nonzero(mag > thr)
    m = mag[yy, xx]
    ux, uy = gx[yy, xx] / m, gy[yy, xx] / m
    sat = np.minimum(1.0, m / (thr * (_SYM_SAT / _SYM_GRAD_FRAC)))
    acc = np.zeros(h * w)
    for s in _SYM_SCALES:
        for sg in (1.0, -1.0):  # both ways along the gradient: no polarity
            px = xx + sg * s * radius_px * ux
            py = yy + sg * s * radius_px * uy
            x0 = np.floor(px).astype(np.intp)
            y0 = np.floor(py).astype(np.intp)
            fx, fy = px - x0, py - y0
            for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                               (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
                xi, yi = x0 + dx, y0 + dy
                ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
                acc += np.bincount(yi[ok] * w + xi[ok], (wt * sat)[ok], minlength=h * w)
    return cv2.GaussianBlur(acc.reshape(h, w).astype(np.float32), (0, 0), _SYM_SIGMA * radius_px)
