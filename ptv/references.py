"""The pure heavy and light reference images: their beads located with the video's locator,
their appearance features measured, and the species classifier trained on them (paper §2b)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from heapseg.errors import InputError
from heapseg.frames import first_frames, open_video, to_grey
from heapseg.io import read_image
from heapseg.ptv.locate import LocateParams, locate_array
from heapseg.species.classifier import SpeciesClassifier, fit_classifier
from heapseg.species.features import (
    FEATURE_NAMES,
    SHIFTS,
    features_at,
    features_shifted,
)

_STILL_EXT = {".png", ".jpg", ".jpeg", ".bmp"}



def _ref_frames(ref, max_frames: int) -> list[np.ndarray]:
    """Frames of a reference: a 2D array, a sequence of 2D arrays, an image file or a video."""
    if isinstance(ref, (str, Path)):
        p = Path(ref)
        if not p.exists():
            raise InputError(f"reference image not found: {p}")
        if p.is_file() and p.suffix.lower() in _STILL_EXT:
            return [to_grey(read_image(p, "reference image"))]

        return first_frames(open_video(p), max_frames)
    a = np.asarray(ref) if not isinstance(ref, (list, tuple)) else None
    if a is not None and a.ndim == 2:
        return [a]
    if a is not None and a.ndim == 3:
        return list(a[:max_frames])
    frames = [np.asarray(r) for r in list(ref)[:max_frames]]
    if not frames or any(fr.ndim != 2 for fr in frames):
        raise InputError("a reference must be a grey image, a stack or list of them, or a path")
    return frames



def reference_features(ref, diameter_px: float, locate_params=None, background=None, max_frames: int = 10,
                       edge: float = 1.0, shifts=SHIFTS) -> np.ndarray:
    """Locate the beads of a pure reference and measure their appearance features.

    The same locator as the video's finds the beads.  Beads closer than ``edge``
    diameters to the image border are left out (their features are partly outside
    the image).

    Parameters
    ----------
    ref : ndarray, sequence of ndarray, str or Path
        A grey image, a stack or list of frames, or a path to an image or video.
    diameter_px : float
        Bead diameter, pixels.
    locate_params : LocateParams, optional
        Locator settings (default ``LocateParams(diameter_px)``).
    background : ndarray, optional
        Static background subtracted before locating.
    max_frames : int
        At most this many frames of a reference video are used.
    edge : float
        Margin to the image border, in diameters.
    shifts : sequence of (float, float) or None
        Sub-pixel offsets at which the features are measured (:data:`SHIFTS`);
        None: at the located centres only.

    Returns
    -------
    features : ndarray
        :func:`heapseg.species.features_shifted`, shape ``(n, len(shifts), F)``, or
        :func:`heapseg.species.features_at`, shape ``(n, F)``, when ``shifts`` is None;
        ``F = len(FEATURE_NAMES)``.
    """
    lp = locate_params if locate_params is not None else LocateParams(diameter_px)
    out = []
    for img in _ref_frames(ref, max_frames):
        a = locate_array(img, lp, background=background)
        h, w = img.shape[:2]
        m = edge * diameter_px
        keep = (a[:, 0] >= m) & (a[:, 0] <= w - 1 - m) & (a[:, 1] >= m) & (a[:, 1] <= h - 1 - m)
        a = a[keep]
        if shifts is None:
            out.append(features_at(img, a[:, 0], a[:, 1], diameter_px))
        else:
            out.append(features_shifted(img, a[:, 0], a[:, 1], diameter_px, shifts))
    if not out:
        return np.zeros((0, len(FEATURE_NAMES)) if shifts is None else (0, len(shifts), len(FEATURE_NAMES)))
    return np.concatenate(out)


def train_from_references(heavy_ref, light_ref, diameter_px: float, *, locate_params=None, background=None,
                          k: int = 5, shrink: float = 0.2, max_frames: int = 10, seed: int = 0) -> SpeciesClassifier:
    """Species classifier from images of a pure heavy and a pure light bed.

    Parameters
    ----------
    heavy_ref, light_ref :
        Each a grey image (2D array), a stack or list of frames (a short video), or a
        path to an image or video.  Same lighting and bead size as the video.
    diameter_px : float
        Bead diameter, pixels.
    locate_params : ptv.locate.LocateParams, optional
        The locator settings the video is tracked with (default ``LocateParams(diameter_px)``).
    background : ndarray, optional
        Static background subtracted before locating (as for the video).
    k, shrink, seed :
        See :func:`fit_classifier`.
    max_frames : int
        At most this many frames of a reference video are used.

    Returns
    -------
    SpeciesClassifier
        With ``cv_accuracy`` (k-fold) and the out-of-fold reliability table in ``meta``.
    """
    fh = reference_features(heavy_ref, diameter_px, locate_params, background, max_frames)
    fl = reference_features(light_ref, diameter_px, locate_params, background, max_frames)
    return fit_classifier(fh, fl, diameter_px, k=k, shrink=shrink, seed=seed)
