"""``geometry.html``: click the experiment's geometry on its own image instead of typing pixels.

One self-contained file (no server, no CDN, works from ``file://``): the still or
a video frame embedded as a base64 PNG (JPEG above :data:`JPEG_ABOVE_PX` pixels),
plain JavaScript in the page (``heapseg/_assets/geometry.html``).  The user clicks
the surface's upstream and downstream points, the box's top edge (``below``) and
bottom edge (``height``), and the two edges of one bead (``diameter_px``); the page
draws the overlay live and shows the ``[deposit]`` and ``[video]`` TOML lines, with a
download button.  Wheel zoom and pan for large frames; coordinates are always image
pixels (the canvas's ``getBoundingClientRect`` against the image's natural size).

Written by ``heapseg inspect`` (the still and the video's first frame, starting
from the TOML's values) and by ``heapseg geometry IMAGE_OR_VIDEO --out DIR``.
"""

from __future__ import annotations

import base64
import json
from importlib import resources
from pathlib import Path

import numpy as np

from heapseg.errors import InputError

__all__ = ["write_geometry_page", "geometry_page_html", "image_for_page", "JPEG_ABOVE_PX"]

#: images larger than this (pixels) are embedded as JPEG (quality 92), smaller ones as PNG
JPEG_ABOVE_PX = 6_000_000

_VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".wmv", ".mpg", ".mpeg", ".cine", ".tif", ".tiff")


def _uint8(image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype == np.uint8:
        return a
    a = a.astype(np.float64)
    hi = 1.0 if a.size and np.nanmax(a) <= 1.0 + 1e-9 else (65535.0 if np.nanmax(a) > 255 else 255.0)
    return np.clip(np.nan_to_num(a) / hi * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _data_url(image) -> tuple[str, int, int]:
    import cv2

    a = _uint8(image)
    if a.ndim == 3 and a.shape[2] == 3:
        a = a[..., ::-1]                      # RGB -> cv2's BGR
    h, w = a.shape[:2]
    if h * w > JPEG_ABOVE_PX:
        ok, buf = cv2.imencode(".jpg", a, [cv2.IMWRITE_JPEG_QUALITY, 92])
        kind = "jpeg"
    else:
        ok, buf = cv2.imencode(".png", a)
        kind = "png"
    if not ok:
        raise InputError("cannot encode the image for geometry.html")
    return f"data:image/{kind};base64,{base64.b64encode(buf.tobytes()).decode()}", w, h


def geometry_page_html(images, initial: dict | None = None) -> str:
    """The page's HTML.  ``images``: ``(key, title, array)`` with key ``"deposit"`` (a still: surface,
    below, height) or ``"video"`` (a frame: surface, diameter_px); ``initial``: starting values
    ``deposit_surface, below, height, video_surface, diameter_px`` (pixels)."""
    items = []
    for key, title, arr in images:
        if key not in ("deposit", "video"):
            raise InputError(f"geometry page: image key must be 'deposit' or 'video', got {key!r}")
        src, w, h = _data_url(arr)
        items.append({"key": key, "title": title, "src": src, "w": w, "h": h})
    if not items:
        raise InputError("geometry page: no image")
    cfg = json.dumps({"images": items, "initial": {k: v for k, v in (initial or {}).items() if v is not None}})
    template = resources.files("heapseg").joinpath("_assets/geometry.html").read_text()
    return template.replace("__CONFIG__", cfg.replace("</", "<\\/"))


def write_geometry_page(path, images, initial: dict | None = None) -> Path:
    """Write :func:`geometry_page_html` to ``path``; returns the path."""
    path = Path(path)
    path.write_text(geometry_page_html(images, initial))
    return path


def image_for_page(source, frame: int = 0):
    """``(key, title, grey array)`` of a still (key ``deposit``) or of frame ``frame`` of a video, TIFF stack
    or folder of frames (key ``video``)."""
    from heapseg import imaging, ptv

    p = Path(source)
    if not p.exists():
        raise InputError(f"image or video not found: {p}")
    is_video = p.is_dir() or p.suffix.lower() in _VIDEO_SUFFIXES
    if p.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        with tifffile.TiffFile(str(p)) as tf:
            is_video = len(tf.pages) > 1
    if not is_video:
        return "deposit", p.name, imaging.read_grey(p, "image", progress=False).normalised
    v = ptv.open_video(p)
    if not 0 <= frame < len(v):
        raise InputError(f"--frame {frame}: {p.name} has {len(v)} frames")
    for _, img in v.frames([list(v.indices)[frame]]):
        return "video", f"{p.name}, frame {frame}", img
    raise InputError(f"{p}: cannot read frame {frame}")
