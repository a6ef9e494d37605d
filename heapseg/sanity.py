"""Physical-magnitude checks of a kinematics summary (``kinematics.json``), as the TOML's are checked.

Pure functions of the summary dict (and of bead positions or a frame): each returns messages, the
callers decide what to do with them (``heap-ptv track`` and ``heapseg run`` warn, ``heap-model
compare`` refuses what is off by orders of magnitude).  The expectations are the paper's
(Xiao et al. 2016, section 3): a flowing layer a few diameters deep (7-8.5 d measured, accepted
2-30 d); D ~ 0.01-0.1 gamma_dot d^2 (accepted a decade either side); a surface that rises; a
streamwise velocity that falls with depth (k > 0); beads that move a measurable fraction of a
pixel, but less than half a diameter, per frame; located beads spaced about one diameter apart
(within a factor :data:`SPACING_FACTOR` of ``diameter_px``); a species classifier that tells
the references apart.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

from heapseg.frames import open_video, to_grey
from heapseg.io import read_image

__all__ = ["DELTA_D", "D_RATIO", "SPACING_FACTOR", "MIN_US_PX", "BACKGROUND_CORRELATION", "kinematics_warnings",
           "gross_errors", "bead_spacing", "spacing_warning", "bead_period", "period_warning", "background_warning",
           "track_folder_warnings"]

#: accepted flowing-layer depth, in bead diameters (the paper: 7-8.5)
DELTA_D = (2.0, 30.0)
#: accepted D / (gamma_dot d^2) (the paper's 0.01-0.1, a decade either side)
D_RATIO = (1e-3, 1.0)
#: the located beads' median nearest-neighbour spacing must lie within this factor of diameter_px
SPACING_FACTOR = 1.5
#: a surface velocity below this many pixels per frame is no measurable flow
MIN_US_PX = 0.02
#: a --background whose bead-scale texture correlates this well with a frame's was taken from the video
BACKGROUND_CORRELATION = 0.8
#: lowest cross-validated accuracy of a reference-trained species classifier taken without a word
MIN_CV_ACCURACY = 0.8


def _f(s: dict, key: str):
    v = s.get(key)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _units(s: dict):
    """(length unit, time unit, px per length unit or None, frames per time unit or None)."""
    if s.get("units") == "m,s":
        px, fps = _f(s, "px_size"), _f(s, "fps")
        return "m", "s", (1.0 / px if px else None), fps
    return "px", "frame", 1.0, 1.0


def _ratios(s: dict):
    d = _f(s, "diameter")
    delta, us, k, D = _f(s, "delta"), _f(s, "us_inlet"), _f(s, "k"), _f(s, "D")
    out = {}
    if d and d > 0 and delta is not None:
        out["delta_d"] = delta / d
    if d and delta and delta > 0 and us is not None and k and k > 0 and D is not None and us > 0:
        # the layer's mean shear rate: gamma_dot = (k/delta) u (eq. 3.1) averaged over 0 < x < L, -delta < z < 0
        gamma = us * (1.0 - math.exp(-k)) / (2.0 * delta)
        out["D_ratio"] = D / (gamma * d * d)
    return out


def kinematics_warnings(s: dict) -> list[str]:
    """What in a kinematics summary is physically implausible (one sentence each)."""
    lu, tu, px_per, fps = _units(s)
    msgs = []
    us, rise, k, delta, L = _f(s, "us_inlet"), _f(s, "rise_velocity"), _f(s, "k"), _f(s, "delta"), _f(s, "L")
    us_px = None
    if us is not None and px_per and fps:
        us_px = us * px_per / fps
    dpx = _f(s, "diameter_px")
    if us_px is not None and abs(us_px) < MIN_US_PX:
        msgs.append(f"the beads barely move: surface velocity u_s = {us:.3g} {lu}/{tu} is {abs(us_px):.2g} px per "
                    f"frame (< {MIN_US_PX:g}): no measurable flow -- a static video or still frames?")
    elif us_px is not None and dpx and abs(us_px) > 0.5 * dpx:
        in_px = "" if lu == "px" else f" is {abs(us_px):.3g} px per frame"
        msgs.append(f"surface velocity u_s = {us:.3g} {lu}/{tu}{in_px}, more than half a bead diameter "
                    f"({dpx:g} px) per frame: frames cannot be linked reliably at this frame rate")
    if rise is not None and rise <= 0:
        msgs.append(f"the heap surface sinks (rise velocity {rise:.3g} {lu}/{tu} <= 0): a filling heap rises -- "
                    f"a time-reversed video, a surface line off the heap, or a --background taken from the video?")
    if k is not None and k <= 0:
        msgs.append(f"the streamwise velocity grows with depth (k = {k:.3g} <= 0): the flowing layer is not "
                    f"where the surface line says, or the flow runs uphill (time-reversed video?)")
    if L is None and "L" in s:
        msgs.append("the flowing-layer length L could not be measured (u_s does not fall to zero along the "
                    "surface): no flow, or a surface line that misses the heap")
    elif delta is None and "delta" in s:
        msgs.append("the flowing-layer depth delta could not be measured (no velocity profile decays below the "
                    "surface line): a surface line above the heap, or too few tracks")
    r = _ratios(s)
    if "delta_d" in r and not DELTA_D[0] <= r["delta_d"] <= DELTA_D[1]:
        msgs.append(f"flowing-layer depth delta = {delta:.3g} {lu} is {r['delta_d']:.3g} bead diameters (expected "
                    f"{DELTA_D[0]:g}-{DELTA_D[1]:g}; 7-8.5 in the paper): check diameter_px and the surface line")
    if "D_ratio" in r and not D_RATIO[0] <= r["D_ratio"] <= D_RATIO[1]:
        msgs.append(f"D = {_f(s, 'D'):.3g} {lu}^2/{tu} is {r['D_ratio']:.2g} gamma_dot d^2 with the layer's mean shear rate (expected 0.01-0.1, "
                    f"accepted {D_RATIO[0]:g}-{D_RATIO[1]:g})")
    sm = s.get("species_model") or {}
    acc = sm.get("cv_accuracy") if isinstance(sm, dict) else None
    if isinstance(acc, (int, float)) and math.isfinite(acc) and acc < MIN_CV_ACCURACY:
        msgs.append(f"the species classifier barely tells the references apart (cross-validated accuracy "
                    f"{acc:.2f}, 0.5 is chance; below {MIN_CV_ACCURACY:g}): are the heavy and light references "
                    f"different beads?")
    return msgs


def gross_errors(s: dict, path="kinematics") -> list[str]:
    """Magnitudes off by orders of magnitude (a unit slip): each a reason to refuse the summary."""
    lu, tu, _, _ = _units(s)
    msgs = []
    delta, L, D, q = _f(s, "delta"), _f(s, "L"), _f(s, "D"), _f(s, "q")
    r = _ratios(s)
    if "delta_d" in r and not 0.5 <= r["delta_d"] <= 300:
        msgs.append(f"{path}: delta = {delta:.4g} {lu} is {r['delta_d']:.3g} bead diameters (a flowing layer is a "
                    f"few diameters deep): is it in the file's units ({s.get('units')})?")
    if delta and L and delta > L:
        msgs.append(f"{path}: delta = {delta:.4g} {lu} is deeper than the layer is long (L = {L:.4g} {lu}): "
                    f"are both in the file's units ({s.get('units')})?")
    if "D_ratio" in r and not 1e-5 <= r["D_ratio"] <= 100:
        msgs.append(f"{path}: D = {D:.4g} {lu}^2/{tu} is {r['D_ratio']:.2g} gamma_dot d^2 (expected 0.01-0.1): "
                    f"is it in the file's units ({s.get('units')})?")
    if s.get("units") == "m,s":
        for key, val, lo, hi, unit in (("delta", delta, 1e-4, 0.5, "m"), ("L", L, 0.01, 20.0, "m"),
                                       ("q", q, 1e-6, 1.0, "m^2/s"), ("D", D, 1e-9, 1e-3, "m^2/s")):
            if val is not None and not lo <= val <= hi:
                msgs.append(f"{path}: {key} = {val:.4g} {unit} is not plausible for a lab heap (expected "
                            f"{lo:g}-{hi:g} {unit}): a value in mm or mm^2/s in a \"m,s\" file?")
    return msgs


def bead_spacing(xy) -> float | None:
    """Median nearest-neighbour distance of points ``xy`` (n, 2), or None for fewer than 10."""
    xy = np.asarray(xy, float)
    xy = xy[np.isfinite(xy).all(axis=1)] if xy.ndim == 2 else xy
    if xy.ndim != 2 or len(xy) < 10:
        return None
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(xy).query(xy, k=2)
    return float(np.median(dist[:, 1]))


def _size_ratio(length, diameter_px) -> float | None:
    """``length / diameter_px`` when it lies outside a factor :data:`SPACING_FACTOR`, else None."""
    if length is None or not diameter_px:
        return None
    ratio = length / float(diameter_px)
    return None if 1.0 / SPACING_FACTOR <= ratio <= SPACING_FACTOR else ratio


def spacing_warning(spacing, diameter_px, what="--diameter-px") -> str | None:
    """A sentence when the located beads' spacing disagrees with diameter_px by more than the factor."""
    ratio = _size_ratio(spacing, diameter_px)
    if ratio is None:
        return None
    return (f"the located beads are {spacing:.3g} px apart (median nearest neighbour) but {what} is "
            f"{float(diameter_px):g} px (ratio {ratio:.2g}, accepted within a factor {SPACING_FACTOR:g}): the "
            f"bead size is wrong, or a --background taken from the video hides resting beads")


def _high_pass(img, diameter_px: float) -> np.ndarray:
    """The frame without its lighting and its large features (Gaussian sigma 3 diameters removed)."""
    img = np.asarray(img, float)
    return img - gaussian_filter(img, max(5.0, 3.0 * float(diameter_px)))


def bead_period(frame, diameter_px: float) -> float | None:
    """Distance (px) at which a frame's grey-level texture repeats: the bead spacing of a packed bed.

    The first maximum, after its first minimum, of the radially averaged autocorrelation of the
    high-passed frame, searched out to 4 ``diameter_px`` (so diameter_px only bounds the search);
    None when the autocorrelation shows no such maximum (no packed beads, or features of
    many sizes).
    """
    d = _high_pass(frame, diameter_px)
    if d.ndim != 2 or min(d.shape) < 16:
        return None
    power = np.abs(np.fft.rfft2(d, s=[2 * n for n in d.shape])) ** 2      # zero padded: no wrap-around
    ac = np.fft.irfft2(power)
    rmax = int(min(4.0 * float(diameter_px), min(d.shape) / 3.0))
    if rmax < 4 or not ac[0, 0] > 0:
        return None
    yy, xx = np.mgrid[-rmax:rmax + 1, 0:rmax + 1]
    r = np.rint(np.hypot(yy, xx)).astype(int)
    m = r <= rmax
    prof = np.bincount(r[m], ac[yy % ac.shape[0], xx][m], rmax + 1) / np.bincount(r[m], minlength=rmax + 1)
    prof = prof / prof[0]
    i = 1
    while i < rmax and prof[i + 1] < prof[i]:
        i += 1
    j = i
    while j < rmax and prof[j + 1] >= prof[j]:
        j += 1
    if j >= rmax or prof[j] - prof[i] < 0.02:
        return None
    return float(j)


def period_warning(period, diameter_px, what="--diameter-px") -> str | None:
    """A sentence when the frames' bead period disagrees with diameter_px by more than :data:`SPACING_FACTOR`."""
    ratio = _size_ratio(period, diameter_px)
    if ratio is None:
        return None
    return (f"the frames' bead texture repeats every {period:.3g} px (autocorrelation) but {what} is "
            f"{float(diameter_px):g} px (ratio {ratio:.2g}, accepted within a factor {SPACING_FACTOR:g}): "
            f"check the bead size in pixels")


def background_warning(background, frame, diameter_px: float, what="--background") -> str | None:
    """A sentence when the background has the frame's beads in it (taken from the video, not the empty cell)."""
    b, f = np.asarray(background, float), np.asarray(frame, float)
    if b.shape != f.shape:
        return None
    hb, hf = _high_pass(b, diameter_px).ravel(), _high_pass(f, diameter_px).ravel()
    if not (np.std(hb) > 0 and np.std(hf) > 0):
        return None
    rho = float(np.corrcoef(hb, hf)[0, 1])
    if rho < BACKGROUND_CORRELATION:
        return None
    return (f"{what} holds the video's beads (its bead-scale texture correlates {rho:.2f} with the first frame's): "
            f"a background is the empty cell; one taken from the video hides the resting beads")


def _first_frame(video):
    """The first frame of a video (grey float), or None if it cannot be read."""
    try:
        v = open_video(video, "0:1")
        for _, img in v.frames():
            return np.asarray(img, float)
    except Exception:  # noqa: BLE001 -- the track ran on it; an unreadable first frame only skips the check
        return None
    return None


def _first_frames_rows(path: Path, n_frames: int):
    """``frame, x, y`` of the first ``n_frames`` frames of a frame-ordered ``tracks.parquet``,
    read batch by batch until they are complete (not the whole table of a long video)."""
    import pandas as pd  # lazy: pandas and pyarrow only for a track folder's check
    import pyarrow.parquet as pq

    parts, seen = [], set()
    for batch in pq.ParquetFile(path).iter_batches(batch_size=65_536, columns=["frame", "x", "y"]):
        df = batch.to_pandas()
        parts.append(df)
        seen.update(np.unique(df["frame"]).tolist())
        if len(seen) > n_frames:  # the next frame has begun: the first n_frames are complete
            break
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=["frame", "x", "y"])


def track_folder_warnings(folder, n_frames: int = 3, video=None, background=None) -> list[str]:
    """:func:`kinematics_warnings` of ``folder/kinematics.json``, the spacing check of the beads of its
    first ``n_frames`` frames (``tracks.parquet``) and, given the ``video`` (and the ``background``
    image) it was tracked from, the bead-period and background checks of its first frame;
    unreadable files give no message."""
    folder = Path(folder)
    try:
        s = json.loads((folder / "kinematics.json").read_text())
    except (OSError, ValueError):
        return []
    msgs = kinematics_warnings(s)
    dpx = _f(s, "diameter_px")
    frame = _first_frame(video) if video is not None and dpx else None
    if frame is not None:
        w = period_warning(bead_period(frame, dpx), dpx)
        if w:
            msgs.append(w)
        if background is not None:
            try:
                w = background_warning(to_grey(read_image(background, "background")), frame, dpx)
            except Exception:  # noqa: BLE001 -- the track read it; an unreadable file only skips the check
                w = None
            if w:
                msgs.append(w)
    try:
        t = _first_frames_rows(folder / "tracks.parquet", n_frames)
    except Exception:  # noqa: BLE001 -- no tracks, no check
        return msgs
    if len(t):
        spacings = [bead_spacing(g[["x", "y"]].to_numpy()) for _, g in
                    t[t.frame.isin(np.unique(t.frame)[:n_frames])].groupby("frame")]
        spacings = [v for v in spacings if v is not None]
        w = spacing_warning(float(np.median(spacings)) if spacings else None, dpx)
        if w and not any(m.startswith("the frames' bead texture") for m in msgs):
            msgs.append(w)
    return msgs
