"""Stream frames to an AVI, a multi-page TIFF or a folder of numbered PNGs, atomically.

* ``avi``: FFV1 in AVI through ``cv2.VideoWriter`` -- lossless, read back
  exactly by ``cv2.VideoCapture`` (as 3 equal channels); 8-bit frames only.
* ``tiff``: one page per frame through ``tifffile`` (BigTIFF beyond 2 GB);
  8- or 16-bit, read back by ``cv2.imreadmulti``, ``tifffile`` or ``pims``.
* ``png``: a folder ``frame_000000.png, frame_000001.png, ...``; 8- or 16-bit.

Frames are written one at a time (memory flat) into a temporary name beside
the target, which is renamed into place only when every frame was written, so
a failure never leaves a half-written video.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import tifffile

from heapseg.errors import InputError
from heapseg.io import atomic_path
from heapseg.progress import plain_bar

from .video import TrajectoryWriter

__all__ = ["FORMATS", "write_frames", "write_video", "png_name"]

FORMATS = ("avi", "tiff", "png")


def png_name(i: int) -> str:
    """File name of frame ``i`` in a PNG folder."""
    return f"frame_{i:06d}.png"


def _check_frame(img, first):
    img = np.asarray(img)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"frames must be 2-D uint8 or uint16 images, got {img.dtype} {img.shape}")
    if first is not None and (img.shape != first.shape or img.dtype != first.dtype):
        raise InputError(f"all frames must have one shape and dtype: {img.shape} {img.dtype} "
                         f"after {first.shape} {first.dtype}")
    return img


class _AviSink:
    def __init__(self, path: Path, fps: float):
        self.path, self.fps, self.vw = path, fps, None

    def write(self, img):
        if img.dtype != np.uint8:
            raise InputError("AVI stores 8-bit frames only; use --format tiff or png for 16-bit")
        if self.vw is None:
            h, w = img.shape
            self.vw = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"FFV1"), float(self.fps),
                                      (w, h), isColor=False)
            if not self.vw.isOpened():
                raise InputError(f"OpenCV cannot write an FFV1 AVI here: {self.path}")
        self.vw.write(img)

    def close(self):
        if self.vw is not None:
            self.vw.release()


class _TiffSink:
    def __init__(self, path: Path, total: int | None):
        self.path, self.total, self.tw = path, total, None

    def write(self, img):
        if self.tw is None:
            big = (self.total or 1) * img.nbytes > 2**31 - 2**26
            self.tw = tifffile.TiffWriter(self.path, bigtiff=big)
        self.tw.write(img, contiguous=False, photometric="minisblack", metadata=None)

    def close(self):
        if self.tw is not None:
            self.tw.close()


class _PngSink:
    def __init__(self, path: Path):
        self.path, self.i = path, 0
        path.mkdir(exist_ok=True)  # atomic_path(folder=True) made it

    def write(self, img):
        if not cv2.imwrite(str(self.path / png_name(self.i)), img):
            raise InputError(f"cannot write {self.path / png_name(self.i)}")
        self.i += 1

    def close(self):
        pass


def _write_all(frames, tmp: Path, fmt: str, fps: float, total, name: str, progress: bool, on_frame) -> int:
    """Write every frame into the temporary ``tmp``; return how many."""
    sink = _AviSink(tmp, fps) if fmt == "avi" else _TiffSink(tmp, total) if fmt == "tiff" else _PngSink(tmp)
    first = None
    n = 0
    try:
        for img in plain_bar(frames, total=total, desc=f"writing {name}", unit="frame",
                             file=sys.stderr, disable=None if progress else True):
            img = _check_frame(img, first)
            first = img if first is None else first
            sink.write(img)
            if on_frame is not None:
                on_frame(n)
            n += 1
        sink.close()
    finally:
        try:
            sink.close()
        except Exception:  # noqa: BLE001 -- already failing; the temporary file goes anyway
            pass
    return n


def write_frames(frames: Iterable[np.ndarray], path, fmt: str, *, fps: float = 30.0,
                 total: int | None = None, progress: bool = True, on_frame=None) -> Path:
    """Write an iterable of 2-D frames to ``path`` in format ``fmt`` (avi, tiff, png).

    Parameters
    ----------
    frames : iterable of ndarray
        2-D ``uint8`` (all formats) or ``uint16`` (tiff, png) images, consumed lazily.
    path : str or Path
        Target file (``avi``, ``tiff``) or folder (``png``); replaced atomically.
    fmt : str
        ``"avi"``, ``"tiff"`` or ``"png"``.
    fps : float
        Frame rate stored in the AVI header.
    total : int, optional
        Number of frames, for the progress bar (and the TIFF size estimate).
    progress : bool
        Show a tqdm bar on stderr (only when stderr is a terminal).
    on_frame : callable, optional
        Called with the index of every frame after it was written.
    """
    fmt = str(fmt).lower().lstrip(".")
    if fmt == "tif":
        fmt = "tiff"
    if fmt not in FORMATS:
        raise InputError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"output folder does not exist: {parent}")
    if path.exists() and (path.is_dir() != (fmt == "png")):
        raise InputError(f"{path} exists and is a {'folder' if path.is_dir() else 'file'}; "
                         f"format {fmt} needs a {'folder' if fmt == 'png' else 'file'}")
    with atomic_path(path, folder=fmt == "png") as tmp:
        n = _write_all(frames, tmp, fmt, fps, total, path.name, progress, on_frame)
        if n == 0:
            raise InputError("no frames to write")
    return path


def write_video(video, path, fmt: str = "avi", *, trajectories=None, bed: str = "all",
                start: int = 0, stop: int | None = None, progress: bool = True) -> Path:
    """Render a :class:`synthetic.video.HeapVideo` to ``path`` in one streaming pass.

    With ``trajectories`` (a ``.csv.gz`` path) the exact particle positions of
    the same frames are written alongside (see
    :func:`synthetic.video.write_trajectories`); both files appear only if
    both were written completely.

    Parameters
    ----------
    video : HeapVideo
        The video to render.
    path : str or Path
        Output file.
    fmt : str
        ``"avi"``, ``"tiff"`` or ``"png"`` (see :func:`write_frames`).
    trajectories : str or Path, optional
        ``.csv.gz`` file for the exact positions.
    bed : str
        ``"all"`` or ``"once"``: bed rows in every frame, or the static bed only once
        (as :func:`synthetic.video.write_trajectories`).
    start, stop : int, optional
        Frame range rendered.
    progress : bool
        Show a progress bar on stderr.

    Returns
    -------
    path : Path
        The video written.
    """
    s0, s1 = video._range(start, stop)
    writer = TrajectoryWriter(video, trajectories, bed=bed) if trajectories else None
    ok = False

    def frames():
        for st in video.states(s0, s1):
            if writer is not None:
                writer.add(st)
            yield video.render(st)

    try:
        out = write_frames(frames(), path, fmt, fps=video.fps, total=s1 - s0, progress=progress)
        ok = True
    finally:
        if writer is not None:
            writer.close(ok)
    return out
