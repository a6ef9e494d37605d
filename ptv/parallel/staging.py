"""The resumable staging area of a segmented run: ``OUT/.heapseg-staging/track-KEY/``.

KEY (:func:`staging_key`) hashes everything the segments' rows depend on, so a changed
command never reuses another's segments; a segment counts as done once its ``.json`` mark
is in place (written last, atomically).  :func:`clean_staging` removes the area once the
outputs are written.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from heapseg import __version__

__all__ = ["STAGING", "staging_key", "clean_staging"]



STAGING = ".heapseg-staging"



def _stat_of(path) -> list:
    """What identifies a file's or folder's content cheaply: names, sizes, modification times."""
    if path is None:
        return []
    p = Path(path)
    try:
        if p.is_dir():
            return [[q.name, q.stat().st_size, q.stat().st_mtime_ns] for q in sorted(p.iterdir()) if q.is_file()]
        st = p.stat()
        return [str(p.resolve()), st.st_size, st.st_mtime_ns]
    except OSError:
        return [str(p)]



def staging_key(video_path, frames, params, segments, surface, *, heavy_ref=None, light_ref=None,
                c0=None, label_every=None) -> str:
    """A hash of everything the segments' rows depend on.

    Parameters
    ----------
    video_path : str or Path
        The video (its path, size and modification time enter the hash).
    frames : str or None
        The frame selection.
    params : TrackParams
        Tracking parameters (the worker count excluded).
    segments : list of Segment
        The segment layout.
    surface : heapseg.geometry.Surface, array_like or str
        The surface given (points) or ``"auto"``.
    heavy_ref, light_ref : str, Path or object, optional
        Species references (files by their size and modification time).
    c0 : float, optional
        Light fraction of the feed.
    label_every : int, optional
        Frames between species labellings.

    Returns
    -------
    key : str
        16 hex digits.
    """

    doc = {"version": __version__, "video": str(Path(video_path).resolve()), "video_stat": _stat_of(video_path),
           "frames": frames, "params": asdict(replace(params, workers=0)), "background": _stat_of(params.background),
           "segments": [asdict(s) for s in segments], "surface": surface if isinstance(surface, str) else
           [float(v) for v in np.asarray(getattr(surface, "points", surface), float).ravel()],
           "heavy_ref": _stat_of(heavy_ref) if isinstance(heavy_ref, (str, Path)) else repr(heavy_ref),
           "light_ref": _stat_of(light_ref) if isinstance(light_ref, (str, Path)) else repr(light_ref),
           "c0": c0, "label_every": label_every}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]



def _staging(out, key: str) -> Path:
    """``OUT/.heapseg-staging/track-KEY`` (other keys' folders there are stale: removed)."""
    root = Path(out) / STAGING
    root.mkdir(parents=True, exist_ok=True)
    for old in root.glob("track-*"):
        if old.name != f"track-{key}":
            shutil.rmtree(old, ignore_errors=True)
    d = root / f"track-{key}"
    d.mkdir(exist_ok=True)
    return d



def _done(folder: Path, k: int) -> dict | None:
    try:
        meta = json.loads((folder / f"seg-{k:05d}.json").read_text())
    except (OSError, ValueError):
        return None
    return meta if (folder / f"seg-{k:05d}.npy").is_file() else None



def clean_staging(out) -> None:
    """Remove the staging area (after the outputs are in place).

    Parameters
    ----------
    out : str or Path
        The output folder holding :data:`STAGING`.
    """
    shutil.rmtree(Path(out) / STAGING, ignore_errors=True)



def _claim(folder: Path, tmp_dir) -> None:
    """Record this run (pid, its output_dir temporary); remove a dead earlier run's temporary."""
    run = folder / "run.json"
    try:
        prev = json.loads(run.read_text())
        pid, old = int(prev["pid"]), Path(prev["tmp"])
        if pid != os.getpid() and not _alive(pid) and old.name.startswith(".heapseg-tmp-") and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for part in folder.glob("*.part"):  # a killed worker's unfinished file
        part.unlink(missing_ok=True)
    _write_atomic(run, json.dumps({"pid": os.getpid(), "tmp": str(tmp_dir)}))



def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True



def _write_atomic(path: Path, text: str) -> None:
    part = path.with_name(path.name + f".{os.getpid()}.part")
    part.write_text(text)
    os.replace(part, path)
