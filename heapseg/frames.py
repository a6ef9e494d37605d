"""Streamed frame readers: one frame (or one chunk) in memory at a time.

Formats: AVI/MP4/MOV/MKV through OpenCV, multi-page TIFF through tifffile,
a folder of numbered images (PNG/TIFF/JPEG/BMP) and Phantom ``.cine`` through
pims.  Frames come out as 2D grey arrays keeping the file's bit depth (uint8
or uint16); colour is converted to grey.  A :class:`FrameRange` selects
``start:stop:step``.  The frame rate is read from the container where it has
one (OpenCV containers, cine headers), else ``None``.

Hostile inputs: every frame must have the first frame's size, bit depth and
channels (PNG headers of a folder and the pages of a TIFF are checked when the
video is opened, every frame again as it is read; the error names the first
frame that differs).  ``--frames`` reaching past the end is an error.  A video
that stops decoding before the frames its header announces is reported with a
:class:`heapseg.errors.HeapsegWarning` naming the frame where decoding
stopped, and :attr:`Video.frames_decoded` / :meth:`Video.decode_report` tell
which frames were actually read (for ``kinematics.json``).  Decoder chatter
(FFmpeg, libpng) is silenced; truncated PNG/JPEG frames are refused by name.
"""

from __future__ import annotations

import itertools

import re
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from heapseg.errors import HeapsegWarning, InputError
from heapseg.io import check_frame_size, decoder_reason, frame_kind, quiet_tifffile, read_image

__all__ = ["FrameRange", "VideoInfo", "to_grey", "Video", "open_video", "first_frames"]

_VIDEO_EXT = {".avi", ".mp4", ".mov", ".mkv", ".m4v", ".wmv", ".mpg", ".mpeg"}
_TIFF_EXT = {".tif", ".tiff"}
_IMAGE_EXT = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp"}


@dataclass(frozen=True)
class FrameRange:
    """Frames ``start:stop:step`` of a video (``stop`` None: to the end).

    Parameters
    ----------
    start : int
        First frame.
    stop : int, optional
        One past the last frame; None: to the end of the video.
    step : int
        Take every ``step``-th frame.
    """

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

    def indices(self, n_total: int, what: str = "the video") -> range:
        """The selected frame indices of a video of ``n_total`` frames.

        Raises InputError when the range reaches past the last frame.
        """
        if self.start >= n_total or (self.stop is not None and self.stop > n_total):
            stop = "" if self.stop is None else self.stop
            raise InputError(f"--frames {self.start}:{stop}{'' if self.step == 1 else f':{self.step}'} reaches past "
                             f"the end of {what}, which has {n_total} frames (0-{n_total - 1}); "
                             f"use an end of at most {n_total}, or leave it out ({self.start}:)")
        stop = n_total if self.stop is None else self.stop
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

    try:
        fmt = struct.pack("<I", int(cap.get(cv2.CAP_PROP_CODEC_PIXEL_FORMAT)) & 0xFFFFFFFF)
    except (struct.error, ValueError, OverflowError):
        return
    if fmt in (b"Y800", b"GREY", b"GRAY"):
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


_PNG_COLOUR = {0: "grey", 2: "colour", 3: "palette colour", 4: "grey+alpha", 6: "colour+alpha"}


def _png_header(p: Path):
    """(width, height, bit depth, colour type) from a PNG's IHDR, or None if not a PNG."""
    try:
        with open(p, "rb") as f:
            head = f.read(26)
    except OSError:
        return None
    if len(head) < 26 or not head.startswith(b"\x89PNG\r\n\x1a\n") or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return w, h, head[24], head[25]


def _png_kind(hdr) -> str:
    w, h, depth, ct = hdr
    return f"{depth}-bit {_PNG_COLOUR.get(ct, f'type-{ct}')} {w}x{h} px"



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
            self._check_folder_headers(files)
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
                n_total, first = self._open_tiff()
                fps = None
            else:
                kind = "video"
                import cv2

                cap = cv2.VideoCapture(str(self.path))
                ok, first = cap.read() if cap.isOpened() else (False, None)
                if not ok:
                    cap.release()
                    raise InputError(f"cannot read video (not a video, empty, or truncated before its first "
                                     f"frame): {self.path}")
                n_total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
                fps = float(cap.get(cv2.CAP_PROP_FPS) or 0) or None
                cap.release()
                if n_total <= 0:
                    n_total = self._count_cv2()
            if not n_total or first is None:
                raise InputError(f"video has no frames: {self.path}")
        first = np.asarray(first)
        grey = to_grey(first)
        # OpenCV may hand a grey video's frames over as decoded (grey) or expanded to BGR
        # (_grey_decode): there the grey frames are compared
        self._first_sig = (grey.shape, grey.dtype.str) if kind == "video" else (first.shape, first.dtype.str)
        self._first_kind = frame_kind(grey if kind == "video" else first)
        if grey.dtype not in (np.uint8, np.uint16):
            grey = grey.astype(np.float32)
        self.info = VideoInfo(str(self.path), kind, int(n_total), tuple(grey.shape), str(grey.dtype), fps)
        self.indices = self.range.indices(self.info.n_total, str(self.path))
        #: file indices of the frames read so far (all calls of :meth:`frames`)
        self.decoded: set = set()
        #: file index of the frame where decoding stopped early (truncated or corrupt video), else None
        self.truncated_at: int | None = None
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
        return read_image(p, "video frame")

    def _check_folder_headers(self, files) -> None:
        """PNG frames of a folder: size, bit depth and colour type as the first (headers only)."""
        h0 = _png_header(files[0])
        if h0 is None:
            return
        for i, f in enumerate(files[1:], 1):
            h = _png_header(f)
            if h is not None and h != h0:
                raise InputError(f"video folder {self.path}: frame {i} ({f.name}) is {_png_kind(h)}, frame 0 "
                                 f"({files[0].name}) is {_png_kind(h0)}: all frames must agree in size, bit depth "
                                 f"and channels")

    def _open_tiff(self) -> tuple[int, np.ndarray | None]:
        """Pages of a TIFF stack and its first frame; all pages must agree (one line, tifffile's log kept quiet)."""
        import tifffile  # lazy: only TIFF stacks need it

        with quiet_tifffile() as log:
            try:
                with tifffile.TiffFile(str(self.path)) as tf:
                    n_total = len(tf.pages)
                    if not n_total:
                        why = log[0] if log else "no pages"
                        raise InputError(f"cannot read TIFF {self.path}: {why} (not a TIFF stack, or corrupt)")
                    sig0 = (tuple(tf.pages[0].shape), str(tf.pages[0].dtype))
                    check_frame_size(sig0[0], f"TIFF {self.path}, page 0")
                    first = tf.pages[0].asarray()
                    for i in range(1, n_total):
                        page = tf.pages[i]
                        sig = (tuple(page.shape), str(page.dtype))
                        if sig != sig0:
                            raise InputError(
                                f"video {self.path}: page {i} is {sig[1]} of shape {sig[0]}, page 0 is "
                                f"{sig0[1]} of shape {sig0[0]}: all frames must agree in size, bit depth "
                                f"and channels")
            except InputError:
                raise
            except Exception as exc:  # noqa: BLE001 -- any reader failure is the file's fault
                raise InputError(f"cannot read TIFF {self.path}: {decoder_reason(exc)}") from None
        return n_total, first

    def _checked(self, i: int, img: np.ndarray) -> np.ndarray:
        """The frame as grey, after checking it is of the first frame's kind."""
        img = np.asarray(img)
        if self.info.kind == "video":
            img = to_grey(img)
        if (img.shape, img.dtype.str) != self._first_sig:
            name = f" ({self._files[i].name})" if self._files is not None else ""
            raise InputError(f"video {self.path}: frame {i}{name} is {frame_kind(img)}, the first frame is "
                             f"{self._first_kind}: all frames must agree in size, bit depth and channels")
        self.decoded.add(i)
        return to_grey(img)

    @property
    def frames_decoded(self) -> int:
        """How many distinct frames have been read (what the measurement used)."""
        return len(self.decoded)

    def decode_report(self) -> dict:
        """What was asked for and what was read, for ``kinematics.json``.

        ``frames_expected`` (selected by --frames), ``frames_decoded``, the first
        and last frame read, ``truncated_at`` (where decoding stopped early, or
        None) and ``n_total`` (frames the file announces).
        """
        d = sorted(self.decoded)
        return {"frames_expected": len(self.indices), "frames_decoded": len(d),
                "first_frame": d[0] if d else None, "last_frame": d[-1] if d else None,
                "truncated_at": self.truncated_at, "n_total": self.info.n_total}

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
                            self._stopped(i)
                            break
                        yield i, self._checked(i, img)
                    elif not cap.grab():
                        self._stopped(i)
                        break
                    i += 1
            finally:
                cap.release()
        elif kind == "tiff":
            import tifffile

            with quiet_tifffile(), tifffile.TiffFile(str(self.path)) as tf:
                for i in idx:
                    try:
                        page = tf.pages[i].asarray()
                    except Exception:  # noqa: BLE001 -- a damaged page: the file is cut short there
                        self._stopped(i)
                        break
                    yield i, self._checked(i, page)
        elif kind == "cine":
            import pims

            c = pims.open(str(self.path))
            try:
                for i in idx:
                    yield i, self._checked(i, np.asarray(c[i]))
            finally:
                c.close()
        else:
            for i in idx:
                yield i, self._checked(i, self._read_image(self._files[i]))

    def _stopped(self, i: int) -> None:
        """Decoding failed at file frame ``i`` before the selection's end: warn once."""
        if self.truncated_at is None or i < self.truncated_at:
            self.truncated_at = i
            n_ok = sum(1 for j in self.indices if j < i)
            warnings.warn(f"video {self.path} is truncated or corrupt: decoding stopped at frame {i} of the "
                          f"{self.info.n_total} its header announces; using the {n_ok} selected frames before it",
                          HeapsegWarning, stacklevel=3)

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
    """Open a video for streaming (see :class:`Video`).

    Parameters
    ----------
    path : path-like
        AVI/MP4 (OpenCV), multi-page TIFF (tifffile), Phantom ``.cine`` (pims) or a folder of
        numbered images.
    frames : FrameRange or str, optional
        ``"A:B[:S]"`` or a :class:`FrameRange`: the frames to read.

    Returns
    -------
    Video

    Raises
    ------
    InputError
        If the file cannot be read as a video.
    """
    return Video(path, frames)


def first_frames(video, n: int = 2) -> list[np.ndarray]:
    """The first ``n`` frames of a video (anything with :meth:`Video.frames`), read in order.

    Parameters
    ----------
    video : Video
        An opened video (:func:`open_video`).
    n : int
        Frames wanted; fewer when the video is shorter.

    Returns
    -------
    list of ndarray
    """
    return [img for _, img in itertools.islice(video.frames(), int(n))]
