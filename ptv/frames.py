"""Streamed frame readers: one frame (or one chunk) in memory at a time.

Formats: AVI/MP4/MOV/MKV through OpenCV, multi-page TIFF through tifffile,
a folder of numbered images (PNG/TIFF/JPEG/BMP) and Phantom ``.cine`` through
pims.  Frames come out as 2D grey arrays keeping the file's bit depth (uint8
or uint16); colour is converted to grey.  A :class:`FrameRange` selects
``start:stop:step``.  The frame rate is read from the container where it has
one (OpenCV containers, cine headers), else ``None``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from heapseg.errors import InputError

__all__ = ["FrameRange", "VideoInfo", "Video", "open_video", "to_grey"]

_VIDEO_EXT = {".avi", ".mp4", ".mov", ".mkv", ".m4v", ".wmv", ".mpg", ".mpeg"}
_TIFF_EXT = {".tif", ".tiff"}
_IMAGE_EXT = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp"}


@dataclass(frozen=True)
class FrameRange:
    """Frames ``start:stop:step`` of a video (``stop`` None: to the end)."""

    start: int = 0
    stop: int | None = None
    step: int = 1

    def __post_init__(self):
        if self.start < 0 or (self.stop is not None and self.stop <= self.start) or self.step <= 0:
            raise InputError(f"--frames: need 0 <= A < B and S > 0, got {self.start}:{self.stop}:{self.step}")

    @classmethod
    def parse(cls, text: str | None) -> "FrameRange":
        """Parse ``"A:B"`` or ``"A:B:S"`` (A or B may be empty)."""
        if text is None or str(text).strip() == "":
            return cls()
        parts = str(text).split(":")
        if len(parts) not in (2, 3):
            raise InputError(f"--frames must be A:B or A:B:S, got {text!r}")
        try:
            vals = [int(p) if p.strip() else None for p in parts]
        except ValueError:
            raise InputError(f"--frames must be integers A:B[:S], got {text!r}") from None
        start = vals[0] or 0
        stop = vals[1]
        step = vals[2] if len(vals) == 3 and vals[2] is not None else 1
        return cls(start, stop, step)

    def indices(self, n_total: int) -> range:
        stop = n_total if self.stop is None else min(self.stop, n_total)
        return range(self.start, stop, self.step)


@dataclass(frozen=True)
class VideoInfo:
    """What is known about a video before reading its frames."""

    path: str
    kind: str            # "video", "tiff", "folder", "cine"
    n_total: int         # frames in the file
    shape: tuple         # (rows, cols) of a grey frame
    dtype: str           # "uint8" or "uint16" (grey)
    fps: float | None    # frame rate from the container, if any


def to_grey(img: np.ndarray) -> np.ndarray:
    """Colour (BGR or BGRA, as OpenCV reads) to grey, keeping the bit depth."""
    img = np.asarray(img)
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        import cv2

        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            img = img.astype(np.float32)
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    raise InputError(f"unsupported frame shape {img.shape}")


def _grey_decode(cap) -> None:
    """Have OpenCV return a grey (Y800) video's frames as decoded, without expanding them
    to BGR first (a tenth of the decoding time)."""
    import cv2
    import struct

    try:
        fmt = struct.pack("<I", int(cap.get(cv2.CAP_PROP_CODEC_PIXEL_FORMAT)) & 0xFFFFFFFF)
    except (struct.error, ValueError, OverflowError):
        return
    if fmt in (b"Y800", b"GREY", b"GRAY"):
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


class Video:
    """A streamed video.  Use :func:`open_video`; iterate with :meth:`frames`.

    Parameters
    ----------
    path : path-like
        A video file, multi-page TIFF, ``.cine`` or a folder of numbered images.
    frames : FrameRange or str, optional
        Which frames to read (default all).
    """

    def __init__(self, path, frames: FrameRange | str | None = None):
        self.path = Path(path)
        self.range = frames if isinstance(frames, FrameRange) else FrameRange.parse(frames)
        if not self.path.exists():
            raise InputError(f"video not found: {self.path}")
        self._files = None
        if self.path.is_dir():
            kind = "folder"
            files = sorted((p for p in self.path.iterdir()
                            if p.suffix.lower() in _IMAGE_EXT and p.is_file()), key=_natural_key)
            if not files:
                raise InputError(f"video folder has no images: {self.path}")
            self._files = files
            n_total, fps = len(files), None
            first = self._read_image(files[0])
        else:
            ext = self.path.suffix.lower()
            if ext == ".cine":
                kind = "cine"
                try:
                    import pims

                    c = pims.open(str(self.path))
                    n_total = len(c)
                    fps = float(c.frame_rate) if getattr(c, "frame_rate", None) else None
                    first = np.asarray(c[0]) if n_total else None
                    c.close()
                except Exception as exc:  # noqa: BLE001 -- any reader failure is bad input
                    raise InputError(f"cannot read cine file {self.path}: {exc}") from None
            elif ext in _TIFF_EXT:
                kind = "tiff"
                try:
                    import tifffile

                    with tifffile.TiffFile(str(self.path)) as tf:
                        n_total = len(tf.pages)
                        first = tf.pages[0].asarray() if n_total else None
                except Exception as exc:  # noqa: BLE001
                    raise InputError(f"cannot read TIFF {self.path}: {exc}") from None
                fps = None
            else:
                kind = "video"
                import cv2

                cap = cv2.VideoCapture(str(self.path))
                ok, first = cap.read() if cap.isOpened() else (False, None)
                if not ok:
                    cap.release()
                    raise InputError(f"cannot read video (not a video, or empty): {self.path}")
                n_total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
                fps = float(cap.get(cv2.CAP_PROP_FPS) or 0) or None
                cap.release()
                if n_total <= 0:
                    n_total = self._count_cv2()
            if not n_total or first is None:
                raise InputError(f"video has no frames: {self.path}")
        grey = to_grey(first)
        if grey.dtype not in (np.uint8, np.uint16):
            grey = grey.astype(np.float32)
        self.info = VideoInfo(str(self.path), kind, int(n_total), tuple(grey.shape), str(grey.dtype), fps)
        self.indices = self.range.indices(self.info.n_total)
        if len(self.indices) == 0:
            raise InputError(f"--frames {self.range.start}:{self.range.stop}:{self.range.step} "
                             f"selects no frames of {self.path} ({n_total} frames)")

    # -- helpers ---------------------------------------------------------
    def _count_cv2(self) -> int:
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        n = 0
        while cap.grab():
            n += 1
        cap.release()
        return n

    @staticmethod
    def _read_image(p: Path) -> np.ndarray:
        import cv2

        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"cannot read image {p}")
        return img

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def fps(self) -> float | None:
        return self.info.fps

    @property
    def shape(self) -> tuple:
        return self.info.shape

    # -- streaming -------------------------------------------------------
    def frames(self, indices=None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame_index, grey_frame)`` one at a time, in order.

        ``indices`` (a subset of :attr:`indices`, increasing) defaults to all
        selected frames.  Frame indices are those of the file.
        """
        idx = list(self.indices if indices is None else indices)
        if not idx:
            return
        want = set(idx)
        last = idx[-1]
        kind = self.info.kind
        if kind == "video":
            import cv2

            cap = cv2.VideoCapture(str(self.path))
            try:
                _grey_decode(cap)
                i = 0
                if idx[0] > 16:  # (a seek costs OpenCV ~20 frame decodes: nearer, read on)
                    cap.set(cv2.CAP_PROP_POS_FRAMES, idx[0])
                    i = int(cap.get(cv2.CAP_PROP_POS_FRAMES))
                    if i != idx[0]:  # container without exact seek: decode from the start
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        i = 0
                while i <= last:
                    if i in want:
                        ok, img = cap.read()
                        if not ok:
                            break
                        yield i, to_grey(img)
                    elif not cap.grab():
                        break
                    i += 1
            finally:
                cap.release()
        elif kind == "tiff":
            import tifffile

            with tifffile.TiffFile(str(self.path)) as tf:
                for i in idx:
                    yield i, to_grey(tf.pages[i].asarray())
        elif kind == "cine":
            import pims

            c = pims.open(str(self.path))
            try:
                for i in idx:
                    yield i, to_grey(np.asarray(c[i]))
            finally:
                c.close()
        else:
            for i in idx:
                yield i, to_grey(self._read_image(self._files[i]))

    def chunks(self, size: int = 32) -> Iterator[list[tuple[int, np.ndarray]]]:
        """Yield lists of at most ``size`` ``(index, frame)`` pairs."""
        buf = []
        for item in self.frames():
            buf.append(item)
            if len(buf) >= size:
                yield buf
                buf = []
        if buf:
            yield buf

    def split(self, n: int) -> list[list[int]]:
        """The selected indices cut into ``n`` contiguous parts (for workers)."""
        idx = list(self.indices)
        cuts = np.linspace(0, len(idx), n + 1).round().astype(int)
        return [idx[a:b] for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def open_video(path, frames: FrameRange | str | None = None) -> Video:
    """Open a video for streaming (see :class:`Video`); raises InputError if unreadable."""
    return Video(path, frames)
