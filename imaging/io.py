"""Reading heap images: stills, and videos or image stacks averaged frame by frame.

Every reader returns a 2-D ``float64`` array of grey levels in the file's own
units (0-255 for 8-bit, 0-65535 for 16-bit) together with the file's full
scale (:attr:`GreyImage.full_scale`, 2^bits - 1).  :func:`imaging.measure_deposit`
divides each image by its **own** full scale before calibrating, so a 16-bit
still with 8-bit references gives the same profile as all 8-bit.  Float arrays
are taken as fractions of full scale when they lie in [0, 1], else as 8-bit
(<= 255) or 16-bit (<= 65535) grey levels.

Colour (3 or 4 channels, OpenCV's BGR[A] order; alpha is ignored) is converted
to grey with one rule for every image, the luma weights
0.299 R + 0.587 G + 0.114 B in floating point.  A colour file whose channels
agree within GREY_TOLERANCE (a grey picture saved as RGB, a compressed video of
a grey scene) is grey; :attr:`GreyImage.colour` says
whether an image really had colour, and the deposit measurement refuses to mix
real colour with grey references (no conversion could make them agree).

A video (any container OpenCV's ``VideoCapture`` opens), a multi-page TIFF or a
folder of numbered images is averaged over its frames, which are read one at a
time (memory stays flat however long the recording).  All frames must agree in
size, bit depth and channels (else an error naming the first that differs); a
video that decodes fewer frames than its header announces is averaged over the
frames that decode, with a warning.  This is how the paper measures the deposit
"during steady filling": the bed is static, so the mean frame is the bed with
the camera noise averaged out.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from heapseg.errors import HeapsegWarning, InputError
from heapseg.io import decoder_reason, frame_kind, quiet_native_stderr, read_image
from heapseg.progress import plain_bar

__all__ = ["GreyImage", "read_grey", "as_grey", "iter_frames", "frame_kind", "VIDEO_SUFFIXES", "IMAGE_SUFFIXES",
           "LUMA_BGR"]

#: grey = LUMA_BGR @ (B, G, R): ITU-R BT.601 luma, the weights of OpenCV's COLOR_BGR2GRAY
LUMA_BGR = np.array([0.114, 0.587, 0.299])

#: channels differing by less than this fraction of full scale (mean |difference|) are grey: a grey
#: picture saved as RGB, a faint cast, or an MPEG-4 video of a grey scene (1.2 %: chroma offset);
#: a warm cast B, G, R x 0.7, 0.9, 1.0 differs by 4.5 %
GREY_TOLERANCE = 0.03

VIDEO_SUFFIXES = {".avi", ".mp4", ".mov", ".mkv", ".wmv", ".mpg", ".mpeg", ".m4v", ".webm", ".cine"}
IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".pnm", ".webp", ".jp2"}


@dataclass(frozen=True)
class GreyImage:
    """A grey image and where it came from.

    Parameters
    ----------
    data : ndarray, float64, (rows, cols)
        Grey levels (mean over frames for a video or stack).
    source : str
        File name, or ``"<array>"``.
    bit_depth : int
        Bits per sample of the input (8, 16, 32 or 64 for float arrays).
    n_frames : int
        Number of frames averaged (1 for a still).
    full_scale : float
        The file's largest grey level (2^bits - 1; 1.0 for float data in [0, 1]).
    channels : int
        Channels of the file (1 grey, 3 BGR, 4 BGRA).
    colour : bool
        The file had colour (channels not all equal).
    """

    data: np.ndarray
    source: str
    bit_depth: int
    n_frames: int
    full_scale: float = 255.0
    channels: int = 1
    colour: bool = False

    @property
    def normalised(self) -> np.ndarray:
        """Grey levels as fractions of the file's full scale (what is calibrated)."""
        return self.data / self.full_scale


def _full_scale(a: np.ndarray) -> float:
    if a.dtype.kind in "ui":
        return float(np.iinfo(a.dtype).max)
    if a.dtype.kind == "b":
        return 1.0
    hi = float(np.nanmax(a)) if a.size else 1.0
    for fs in (1.0, 255.0, 65535.0):
        if hi <= fs:
            return fs
    return hi



def _signature(a: np.ndarray) -> tuple:
    return (a.shape, a.dtype.str)


def _is_colour(a: np.ndarray, full_scale: float) -> bool:
    """Channels 0..2 differ (beyond GREY_TOLERANCE of full scale, mean |difference|)."""
    c = a[:, :, :3].astype(np.float32)
    diff = max(float(np.mean(np.abs(c[:, :, 0] - c[:, :, 1]))), float(np.mean(np.abs(c[:, :, 1] - c[:, :, 2]))))
    return diff > GREY_TOLERANCE * full_scale


def _to_grey(a: np.ndarray, what: str) -> tuple[np.ndarray, bool]:
    """(grey float64 array, had colour) of a raw image array."""
    a = np.asarray(a)
    colour = False
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[2] in (3, 4):
        colour = _is_colour(a, _full_scale(a))
        a = a[:, :, :3].astype(np.float64) @ LUMA_BGR     # one rule for every image (alpha ignored)
    if a.ndim != 2:
        raise InputError(f"{what}: expected a 2-D grey or colour image, got an array of shape {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise InputError(f"{what}: image is too small ({a.shape[1]}x{a.shape[0]} px)")
    out = a.astype(np.float64)
    if not np.all(np.isfinite(out)):
        raise InputError(f"{what}: image contains NaN or infinite values")
    return out, colour


def as_grey(image, what: str = "image") -> GreyImage:
    """Accept an array, a :class:`GreyImage` or a path; return a :class:`GreyImage`."""
    if isinstance(image, GreyImage):
        return image
    if isinstance(image, np.ndarray):
        depth = 8 * image.dtype.itemsize
        g, colour = _to_grey(image, what)
        return GreyImage(g, "<array>", depth, 1, _full_scale(image), image.shape[2] if image.ndim == 3 else 1,
                         colour)
    if isinstance(image, (str, Path)):
        return read_grey(image, what)
    raise InputError(f"{what}: expected an image array or a file path, got {type(image).__name__}")


def _depth(a: np.ndarray) -> int:
    return 8 * a.dtype.itemsize


def iter_frames(path, what: str = "image"):
    """Yield the frames of a video, multi-page TIFF or image folder one at a time (raw arrays)."""
    for _, a in _iter_named(path, what):
        yield a


def _iter_named(path, what: str):
    """Yield ``(label, raw array)``: label names the frame in messages (file, page or frame number)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found: {p}")
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
        if not files:
            raise InputError(f"{what}: folder {p} holds no images")
        for f in files:
            yield f"frame {f.name}", read_image(f, what)
        return
    suffix = p.suffix.lower()
    if suffix in (".tif", ".tiff"):
        with quiet_native_stderr():
            try:
                n = cv2.imcount(str(p))
            except cv2.error:
                n = 0
        if n < 1:
            raise InputError(f"{what}: cannot read image {p}")
        for i in range(n):
            with quiet_native_stderr():
                try:
                    ok, mats = cv2.imreadmulti(str(p), i, 1, flags=cv2.IMREAD_UNCHANGED)
                except cv2.error as exc:      # e.g. a header announcing more pixels than OpenCV reads
                    raise InputError(f"{what}: cannot read page {i} of {p}: {decoder_reason(exc)}") from None
            if not ok or not mats:
                raise InputError(f"{what}: cannot read page {i} of {p} (truncated or corrupt TIFF)")
            yield f"page {i}", mats[0]
        return
    if suffix == ".cine":
        try:
            import pims  # lazy: only .cine needs pims; heap-ptv track must start without it (test_startup_imports)
            frames = pims.open(str(p))
        except Exception as exc:  # noqa: BLE001 -- any reader failure is the file's fault
            raise InputError(f"{what}: cannot read video {p}: {exc}") from None
        for i in range(len(frames)):
            yield f"frame {i}", np.asarray(frames[i])
        return
    if suffix in VIDEO_SUFFIXES:
        cap = cv2.VideoCapture(str(p))
        if not cap.isOpened():
            raise InputError(f"{what}: cannot open video {p} (not a video, or truncated or corrupt)")
        try:
            expected = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            count = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                yield f"frame {count}", frame
                count += 1
            if count == 0:
                raise InputError(f"{what}: video {p} has no readable frames")
            if expected > count:
                warnings.warn(f"{what}: video {p} is truncated or corrupt: decoding stopped at frame {count} "
                              f"of the {expected} its header announces; averaged the {count} frames that decode",
                              HeapsegWarning, stacklevel=2)
        finally:
            cap.release()
        return
    yield "image", read_image(p, what)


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

    Returns
    -------
    GreyImage
        The grey levels (float64; the mean over frames of a video or stack) and
        where they came from.

    Raises
    ------
    InputError
        Unreadable or truncated file, or frames that differ in size, bit depth
        or channels (the message names the first that differs).
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found: {p}")
    frames = _iter_named(p, what)
    multi = p.is_dir() or p.suffix.lower() in VIDEO_SUFFIXES | {".tif", ".tiff"}
    if multi and progress:
        frames = plain_bar(frames, desc=f"averaging {p.name}", unit="frame", file=sys.stderr, disable=None, leave=False)
    total = None
    n = 0
    depth, full, channels, colour = 8, 255.0, 1, False
    first = sig = first_kind = None
    for label, raw in frames:
        raw = np.asarray(raw)
        if total is None:
            first, sig, first_kind = label, _signature(raw), frame_kind(raw)
            depth, full = _depth(raw), _full_scale(raw)
            channels = raw.shape[2] if raw.ndim == 3 else 1
        elif _signature(raw) != sig:
            raise InputError(f"{what}: {label} of {p} is {frame_kind(raw)}, {first} is {first_kind}: "
                             f"all frames must agree in size, bit depth and channels")
        g, col = _to_grey(raw, f"{what} ({p})")
        colour = colour or col
        total = g if total is None else total + g
        n += 1
    if total is None:
        raise InputError(f"{what}: no frames in {p}")
    return GreyImage(total / n, str(p), depth, n, full, channels, colour)

