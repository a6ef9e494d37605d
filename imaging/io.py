"""Reading heap images: stills, and videos or image stacks averaged frame by frame.

Every reader returns a 2-D ``float64`` array of grey levels in the file's own
units (0-255 for 8-bit, 0-65535 for 16-bit): the linear calibration of
:mod:`imaging.calibrate` cancels the scale, so 8- and 16-bit versions of one
picture give the same profile.  Colour is converted to grey with OpenCV's
luminance weights (colour arrays are taken as OpenCV's BGR order).

A video (any container OpenCV's ``VideoCapture`` opens), a multi-page TIFF or a
folder of numbered images is averaged over its frames, which are read one at a
time (memory stays flat however long the recording).  This is how the paper
measures the deposit "during steady filling": the bed is static, so the mean
frame is the bed with the camera noise averaged out.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from heapseg.errors import InputError

__all__ = ["GreyImage", "read_grey", "as_grey", "iter_frames", "VIDEO_SUFFIXES", "IMAGE_SUFFIXES"]

VIDEO_SUFFIXES = {".avi", ".mp4", ".mov", ".mkv", ".wmv", ".mpg", ".mpeg", ".m4v", ".webm", ".cine"}
IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".pnm", ".webp", ".jp2"}


@dataclass(frozen=True)
class GreyImage:
    """A grey image and where it came from.

    Attributes
    ----------
    data : ndarray, float64, (rows, cols)
        Grey levels (mean over frames for a video or stack).
    source : str
        File name, or ``"<array>"``.
    bit_depth : int
        Bits per sample of the input (8, 16, 32 or 64 for float arrays).
    n_frames : int
        Number of frames averaged (1 for a still).
    """

    data: np.ndarray
    source: str
    bit_depth: int
    n_frames: int


def _to_grey(a: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        if a.dtype not in (np.uint8, np.uint16, np.float32):
            a = a.astype(np.float32)
        a = cv2.cvtColor(a, code)
    if a.ndim != 2:
        raise InputError(f"{what}: expected a 2-D grey or colour image, got an array of shape {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise InputError(f"{what}: image is too small ({a.shape[1]}x{a.shape[0]} px)")
    out = a.astype(np.float64)
    if not np.all(np.isfinite(out)):
        raise InputError(f"{what}: image contains NaN or infinite values")
    return out


def as_grey(image, what: str = "image") -> GreyImage:
    """Accept an array, a :class:`GreyImage` or a path; return a :class:`GreyImage`."""
    if isinstance(image, GreyImage):
        return image
    if isinstance(image, np.ndarray):
        depth = {1: 8, 2: 16}.get(image.dtype.itemsize, 8 * image.dtype.itemsize)
        return GreyImage(_to_grey(image, what), "<array>", depth, 1)
    if isinstance(image, (str, Path)):
        return read_grey(image, what)
    raise InputError(f"{what}: expected an image array or a file path, got {type(image).__name__}")


def _depth(a: np.ndarray) -> int:
    return 8 * a.dtype.itemsize


def iter_frames(path, what: str = "image"):
    """Yield the frames of a video, multi-page TIFF or image folder one at a time (raw arrays)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found: {p}")
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(f"{what}: folder {p} holds no images")
        for f in files:
            a = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if a is None:
                raise InputError(f"{what}: cannot read image {f}")
            yield a
        return
    suffix = p.suffix.lower()
    if suffix in (".tif", ".tiff"):
        try:
            n = cv2.imcount(str(p))
        except cv2.error:
            n = 0
        if n < 1:
            raise InputError(f"{what}: cannot read image {p}")
        for i in range(n):
            ok, mats = cv2.imreadmulti(str(p), i, 1, flags=cv2.IMREAD_UNCHANGED)
            if not ok or not mats:
                raise InputError(f"{what}: cannot read page {i} of {p}")
            yield mats[0]
        return
    if suffix == ".cine":
        try:
            import pims
            frames = pims.open(str(p))
        except Exception as exc:  # noqa: BLE001 -- any reader failure is the file's fault
            raise InputError(f"{what}: cannot read video {p}: {exc}") from None
        for i in range(len(frames)):
            yield np.asarray(frames[i])
        return
    if suffix in VIDEO_SUFFIXES:
        cap = cv2.VideoCapture(str(p))
        if not cap.isOpened():
            raise InputError(f"{what}: cannot open video {p}")
        try:
            count = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                count += 1
                yield frame
            if count == 0:
                raise InputError(f"{what}: video {p} has no readable frames")
        finally:
            cap.release()
        return
    a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise InputError(f"{what}: cannot read image {p} (not an image OpenCV can decode)")
    yield a


def read_grey(path, what: str = "image", progress: bool = True) -> GreyImage:
    """Read a still, or average a video / TIFF stack / image folder frame by frame.

    Parameters
    ----------
    path : str or Path
        The file (or folder of images).
    what : str
        Name used in error messages (e.g. ``"--heavy-ref"``).
    progress : bool
        Show a tqdm bar on stderr for multi-frame inputs (off when not a tty).
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found: {p}")
    frames = iter_frames(p, what)
    multi = p.is_dir() or p.suffix.lower() in VIDEO_SUFFIXES | {".tif", ".tiff"}
    if multi and progress:
        from tqdm import tqdm
        frames = tqdm(frames, desc=f"averaging {p.name}", unit="frame", file=sys.stderr, disable=None, leave=False)
    total = None
    n = 0
    depth = 8
    for raw in frames:
        g = _to_grey(raw, f"{what} ({p})")
        if total is None:
            total = np.zeros_like(g)
            depth = _depth(np.asarray(raw))
        elif g.shape != total.shape:
            raise InputError(f"{what}: frame {n} of {p} is {g.shape[1]}x{g.shape[0]} px, "
                             f"the first was {total.shape[1]}x{total.shape[0]}")
        total += g
        n += 1
    if total is None:
        raise InputError(f"{what}: no frames in {p}")
    return GreyImage(total / n, str(p), depth, n)
