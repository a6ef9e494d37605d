"""Atomic output: results appear complete or not at all.

Every command writes its files into a temporary folder beside ``--out`` and
moves each into place only once all of them were written, so a failure
leaves nothing half-written and never replaces good results with bad ones::

    with output_dir("out/") as tmp:
        df.to_csv(tmp / "deposit.csv", index=False)
        write_json(tmp / "parameters.json", params)
        save_figure(fig, tmp / "prediction.png")
    # all files now renamed into out/

For a single file use :func:`atomic_path`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import shutil
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from .errors import InputError
from .outputs import commit_tree

_UMASK = os.umask(0)
os.umask(_UMASK)

__all__ = ["output_dir", "atomic_path", "write_json", "agg_figure", "save_figure", "to_jsonable", "read_image",
           "frame_kind", "quiet_native_stderr"]


def _prepare_out(out) -> tuple[Path, Path | None]:
    """Create ``out`` if needed; return it and the topmost folder this call created (or None).

    A file where the folder (or one of its parents) should be, or a folder that
    cannot be created or written, is an :class:`InputError` naming the path.
    """
    out = Path(out)
    for p in (out, *out.parents):
        if p.exists():
            if not p.is_dir():
                raise InputError(f"--out {out} is a file, not a folder" if p == out else
                                 f"--out {out}: {p} is a file, not a folder")
            break
    created = None
    for p in reversed((out, *out.parents)):
        if not p.exists():
            created = p
            break
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {out}: {exc.strerror or exc}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        _remove_created(created)
        raise InputError(f"output folder is not writable: {out}")
    return out, created


def _remove_created(created: Path | None) -> None:
    """Remove the folders :func:`_prepare_out` created, if nothing else was put in them."""
    if created is None:
        return
    for root, dirs, files in os.walk(created, topdown=False):
        if files:
            return
        try:
            os.rmdir(root)
        except OSError:
            return


@contextlib.contextmanager
def output_dir(out):
    """Context manager yielding a temporary folder whose files land in ``out``.

    On normal exit every file (and sub-folder) written in the temporary folder
    is renamed into ``out``, replacing files of the same name; on an exception
    the temporary folder is removed and ``out`` is left exactly as it was --
    a folder that did not exist before is removed again, so a failed command
    leaves no empty output folder behind.  ``out`` naming a file is an
    :class:`InputError`.
    """
    out, created = _prepare_out(out)
    tmp = Path(tempfile.mkdtemp(prefix=".heapseg-tmp-", dir=out))
    os.chmod(tmp, 0o777 & ~_UMASK)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_created(created)
        raise
    try:
        # file by file, recorded in out's manifest; files heapseg did not write stay (heapseg/outputs.py)
        commit_tree(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def atomic_path(path, *, folder: bool = False):
    """Yield a temporary path beside ``path``; rename it to ``path`` on success.

    Parameters
    ----------
    path : str or Path
        The file (or, with ``folder``, the folder) to write.
    folder : bool
        Yield an empty temporary folder instead of a file; on success it replaces
        ``path`` (an existing folder of that name is removed first).

    Yields
    ------
    Path
        The temporary file or folder, in ``path``'s folder; removed on an exception.

    Examples
    --------
    >>> with atomic_path("table.csv") as tmp:  # doctest: +SKIP
    ...     df.to_csv(tmp, index=False)
    """
    path = Path(path)
    if path.is_dir() and not folder:
        raise InputError(f"{path} is a folder, not a file")
    _, created = _prepare_out(path.parent if str(path.parent) else Path("."))
    if folder:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        os.chmod(tmp, 0o777 & ~_UMASK)
    else:
        fd, tmpname = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
        os.close(fd)
        tmp = Path(tmpname)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; results should read like any file
    try:
        yield tmp
    except BaseException:
        if folder:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        _remove_created(created)
        raise
    if not folder:
        os.replace(tmp, path)
        return
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # gone already unless the rename failed


def to_jsonable(obj):
    """Convert numpy scalars/arrays, Paths and non-finite floats for JSON."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path, data, indent: int = 2) -> None:
    """Write ``data`` as JSON (numpy-aware, NaN -> null) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_jsonable(data), indent=indent) + "\n")


def agg_figure(figsize=None, **kwargs):
    """A :class:`matplotlib.figure.Figure` with an Agg canvas, made without pyplot.

    pyplot (its backend selection, figure manager and GUI hooks) costs about half a second
    to import, more than drawing a figure; a figure made here is drawn and saved by Agg
    alone (:func:`save_figure`), and leaves the user's pyplot backend untouched.
    ``kwargs`` go to ``Figure`` (``layout="constrained"``, ``dpi``, ...).
    """
    # lazy: heapseg.io is imported by every command; matplotlib (~1 s) only when a figure is drawn
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, **kwargs)
    FigureCanvasAgg(fig)
    return fig


def deposit_axes(ax=None):
    """``ax``, or the axes of a new 6.4 x 4.2 in figure drawn by Agg alone (:func:`agg_figure`),
    with margins fixed so that it is saved without a tight bbox: the default of the
    deposit-profile figures (as trackpy's ``plots.make_axes``).

    Parameters
    ----------
    ax : matplotlib.axes.Axes, optional

    Returns
    -------
    matplotlib.axes.Axes
    """
    if ax is None:
        fig = agg_figure((6.4, 4.2))
        fig.subplots_adjust(left=0.11, right=0.97, bottom=0.12, top=0.97)
        ax = fig.add_subplot()
    return ax


def save_figure(fig, path, dpi: int = 150, tight: bool = True) -> None:
    """Save a matplotlib figure atomically and close it.

    ``tight`` crops to the drawn content (``bbox_inches="tight"``, which draws the
    figure twice); figures whose layout is already set may pass ``False``.  A figure made
    without pyplot (``matplotlib.figure.Figure``) is saved without importing pyplot.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight" if tight else None,
                    format=path.suffix.lstrip(".") or "png")
    plt = sys.modules.get("matplotlib.pyplot")  # a pyplot figure implies pyplot is loaded
    if plt is not None:
        plt.close(fig)


# --- reading images quietly ------------------------------------------------------

#: FFmpeg's own log lines ("[h264 @ 0x...] ...") are not what the user should see: the
#: readers report truncated or corrupt files themselves (one line).  A value the user set wins.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

_STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def quiet_native_stderr():
    """Silence what C libraries (libpng, libtiff, libjpeg) print on file descriptor 2.

    Only in the main thread (a redirect there cannot swallow another thread's
    message); elsewhere a no-op.  Python's ``sys.stderr`` is flushed first.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with _STDERR_LOCK:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError, AttributeError):
            yield
            return
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _truncated(path: Path) -> str | None:
    """Why a PNG or JPEG file is visibly cut short (no end marker), else None."""
    suffix = path.suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        return None
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(0, size - 64))
            tail = f.read()
    except OSError:
        return None
    if suffix == ".png" and head.startswith(b"\x89PNG") and b"IEND" not in tail:
        return "truncated PNG (no IEND chunk at the end)"
    if suffix in (".jpg", ".jpeg") and head.startswith(b"\xff\xd8") and b"\xff\xd9" not in tail.rstrip(b"\x00")[-2:]:
        return "truncated JPEG (no end-of-image marker)"
    return None


def read_image(path, what: str = "image"):
    """Read one image file as OpenCV does (``IMREAD_UNCHANGED``), or raise a one-line InputError.

    A truncated PNG/JPEG is refused before it is decoded (libjpeg would return a
    partly grey picture), and the decoders' own messages are not shown.
    """
    import cv2  # lazy: heapseg.io is imported by every command, also those reading no image (heap-model)

    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found: {p}")
    if not p.is_file():
        raise InputError(f"{what} is not a file: {p}")
    why = _truncated(p)
    if why:
        raise InputError(f"{what}: cannot read image {p}: {why}")
    with quiet_native_stderr():
        try:
            a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        except cv2.error as exc:              # e.g. a header announcing more pixels than OpenCV reads
            raise InputError(f"{what}: cannot read image {p}: {decoder_reason(exc)}") from None
    if a is None:
        raise InputError(f"{what}: cannot read image {p} (not an image OpenCV can decode, or corrupt)")
    return a


#: the largest frame heapseg reads, pixels (OpenCV's own limit, CV_IO_MAX_IMAGE_PIXELS)
MAX_FRAME_PIXELS = 1 << 30


def decoder_reason(exc: BaseException) -> str:
    """One line for a decoder's exception (OpenCV's are several lines, with source paths)."""
    msg = str(exc)
    if "CV_IO_MAX_IMAGE_PIXELS" in msg:
        return f"its header announces more than {MAX_FRAME_PIXELS} pixels (a corrupt header?)"
    lines = [ln.strip() for ln in msg.splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__


def check_frame_size(shape, what: str) -> None:
    """Refuse a frame whose header announces more than :data:`MAX_FRAME_PIXELS` (before allocating it)."""
    n = 1
    for v in shape[:2]:
        n *= int(v)
    if n > MAX_FRAME_PIXELS:
        dims = "x".join(str(int(v)) for v in shape[1::-1][:2])
        raise InputError(f"{what}: its header announces {dims} px, more than the {MAX_FRAME_PIXELS} pixels a frame "
                         f"may have (a corrupt header?)")


class _Collect(logging.Handler):
    def __init__(self, records: list):
        super().__init__(logging.DEBUG)
        self.records = records

    def emit(self, record):
        self.records.append(re.sub(r"^<[^>]*>\s*", "", record.getMessage()))


@contextlib.contextmanager
def quiet_tifffile():
    """Keep tifffile's log messages ("<tifffile.TiffPages @8> invalid page offset ...") off stderr.

    Yields the list of messages (their ``<tifffile...>`` prefix removed) for the caller's one-line error.
    """
    log = logging.getLogger("tifffile")
    records: list[str] = []
    handler, propagate = _Collect(records), log.propagate
    log.addHandler(handler)
    log.propagate = False
    try:
        yield records
    finally:
        log.removeHandler(handler)
        log.propagate = propagate


def frame_kind(a) -> str:
    """``"16-bit colour 480x240 px"``: what a raw frame is, for messages (imaging and ptv)."""
    a = np.asarray(a)
    ch = a.shape[2] if a.ndim == 3 else 1
    kind = {1: "grey", 3: "colour", 4: "colour+alpha"}.get(ch, f"{ch}-channel")
    depth = f"{8 * a.dtype.itemsize}-bit" + (" float" if a.dtype.kind == "f" else "")
    return f"{depth} {kind} {a.shape[1]}x{a.shape[0]} px" if a.ndim >= 2 else f"array of shape {a.shape}"
