"""The ``--out`` rule of every command: never lose a user's file.

* an empty ``--out`` is refused (``''`` would mean the current folder);
* an ``--out`` that equals, contains or lies inside an input path is refused
  (``--force`` does not change that);
* an existing ``--out`` holding files that heapseg did not write there is
  refused unless ``--force``; with ``--force`` only the command's own outputs
  are replaced, the other files stay.

What heapseg wrote into a folder is recorded in a small manifest
(:data:`MANIFEST`, hidden) by :func:`heapseg.io.output_dir` and by
``heapseg run``; files of a folder without one count as the user's.
Pure functions on paths; the CLIs call :func:`check_out` before any work.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from .errors import InputError

__all__ = ["MANIFEST", "out_arg", "add_force", "check_out", "foreign_files", "own_files", "record_outputs",
           "commit_tree", "experiment_inputs"]

#: the hidden list of files heapseg wrote into a folder (paths relative to it, '/'-separated)
MANIFEST = ".heapseg-outputs.json"
#: heapseg's own hidden names (manifest, temporaries, resumable staging): never the user's files
_OWN_PREFIX = ".heapseg"


def out_arg(text: str) -> str:
    """argparse ``type=`` for ``--out``: a non-empty path (``''`` is not the current folder)."""
    if not str(text).strip():
        raise argparse.ArgumentTypeError("must not be empty (give a folder, e.g. --out results)")
    return str(text)


def add_force(parser) -> None:
    """The ``--force`` flag that goes with ``--out``."""
    parser.add_argument("--force", action="store_true",
                        help="write into an existing --out that holds other files (only this command's own "
                             "outputs are replaced; the other files stay)")


def _real(p) -> Path:
    return Path(os.path.realpath(os.path.abspath(os.fspath(p))))


def _overlap(out: Path, inp: Path) -> str | None:
    if out == inp:
        return "is"
    if out in inp.parents:
        return "contains"
    if inp in out.parents:
        return "lies inside"
    return None


def own_files(folder) -> set[str]:
    """Relative paths (``a/b.csv``) of the files heapseg recorded as written under ``folder``."""
    folder = Path(folder)
    own: set[str] = set()
    if not folder.is_dir():
        return own
    for root, dirs, files in os.walk(folder):
        dirs[:] = [d for d in dirs if not d.startswith(_OWN_PREFIX)]
        if MANIFEST not in files:
            continue
        rel = Path(root).relative_to(folder)
        try:
            names = json.loads((Path(root) / MANIFEST).read_text()).get("files", [])
        except (OSError, ValueError, AttributeError):
            continue
        for n in names:
            if isinstance(n, str):
                own.add((rel / n).as_posix() if str(rel) != "." else Path(n).as_posix())
    return own


def foreign_files(folder, own_dirs=()) -> list[str]:
    """Files under ``folder`` that heapseg did not write (sorted relative paths); top-level
    folders named in ``own_dirs`` count as the command's own (e.g. a killed run's restart files)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    own = own_files(folder)
    found = []
    for root, dirs, files in os.walk(folder):
        top = Path(root) == folder
        dirs[:] = sorted(d for d in dirs if not d.startswith(_OWN_PREFIX) and not (top and d in own_dirs))
        rel = Path(root).relative_to(folder)
        for f in sorted(files):
            if f.startswith(_OWN_PREFIX):
                continue
            r = (rel / f).as_posix() if str(rel) != "." else f
            if r not in own:
                found.append(r)
    return found


def check_out(out, inputs=(), *, force: bool = False, flag: str = "--out", own_dirs=()) -> Path:
    """Refuse an ``out`` that would lose a user's file (see the module doc); return it as a Path.

    ``inputs``: every path the command reads (None entries are skipped); ``own_dirs``: top-level
    folders of ``out`` the command itself wrote and continues from (see :func:`foreign_files`).
    """
    if out is None or not str(out).strip():
        raise InputError(f"{flag} is empty: give a folder, e.g. {flag} results")
    ro = _real(out)
    for inp in inputs:
        if inp is None or not str(inp).strip():
            continue
        how = _overlap(ro, _real(inp))
        if how == "is":
            raise InputError(f"{flag} {out} is the input {inp}: give a separate output folder")
        if how == "contains":
            raise InputError(f"{flag} {out} contains the input {inp}: writing there could replace or delete it; "
                             f"give a separate output folder")
        if how == "lies inside" and Path(inp).is_dir():
            raise InputError(f"{flag} {out} lies inside the input folder {inp}: give a separate output folder")
    if not force and Path(out).is_dir():
        alien = foreign_files(out, own_dirs)
        if alien:
            more = f" and {len(alien) - 1} more" if len(alien) > 1 else ""
            raise InputError(f"{flag} {out} holds files heapseg did not write there ({alien[0]}{more}): give an "
                             f"empty or new folder, or --force to replace only this command's own outputs")
    return Path(out)


def _files_under(path: Path, base: Path) -> list[str]:
    if path.is_dir() and not path.is_symlink():
        return [p.relative_to(base).as_posix() for p in sorted(path.rglob("*"))
                if p.is_file() and not p.name.startswith(_OWN_PREFIX)]
    return [path.relative_to(base).as_posix()]


def record_outputs(folder, names) -> None:
    """Add ``names`` (relative paths of files just written) to ``folder``'s manifest."""
    folder = Path(folder)
    m = folder / MANIFEST
    old: list = []
    try:
        old = json.loads(m.read_text()).get("files", [])
    except (OSError, ValueError, AttributeError):
        old = []
    files = sorted({*(n for n in old if isinstance(n, str) and (folder / n).exists()), *names})
    tmp = folder / f"{MANIFEST}.tmp"
    try:
        tmp.write_text(json.dumps({"written_by": "heapseg", "files": files}, indent=1) + "\n")
        os.replace(tmp, m)
    except OSError:  # a manifest that cannot be written never fails a command that succeeded
        tmp.unlink(missing_ok=True)


def manifest_for_items(tmp: Path) -> list[str]:
    """The relative paths of the files in a staging folder's top-level items."""
    names: list[str] = []
    for item in sorted(tmp.iterdir()):
        if not item.name.startswith(_OWN_PREFIX):
            names.extend(_files_under(item, tmp))
    return names


def commit_tree(stage, out, prune: bool = False) -> None:
    """Move every file of ``stage`` into ``out`` (created or existing), file by file, and record them.

    Files of ``out`` not in ``stage`` stay.  With ``prune`` (a run that owns the whole folder,
    ``heapseg run``) the files heapseg wrote there earlier and this run did not write again are
    removed, so no stale step results sit beside fresh ones; the user's files still stay.
    ``out`` may be the current folder.
    """
    stage, out = Path(stage), Path(out)
    new = manifest_for_items(stage)
    if not out.exists():
        os.replace(stage, out)
        record_outputs(out, new)
        return
    for rel in new:
        dst = out / rel
        for p in (dst, *dst.parents):
            if p == out:
                break
            if p.exists() and (p.is_dir() != (p != dst)) and not p.is_symlink():
                kind = "folder" if p.is_dir() else "file"
                raise InputError(f"--out {out}: {p} is a {kind} where this command writes a "
                                 f"{'file' if p == dst else 'folder'}; move it away")
    newset = set(new)
    old = own_files(out)
    if not prune:  # a folder item (a frame sequence) is replaced as a whole: its stale own files go
        dirs = {item.name for item in stage.iterdir() if item.is_dir()}
        old = {r for r in old if r.split("/", 1)[0] in dirs}
    for rel in sorted(old - newset):
        p = out / rel
        if p.is_file() or p.is_symlink():
            p.unlink(missing_ok=True)
    for rel in new:
        dst = out / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(stage / rel, dst)
    # folders that only held stale own outputs go; the user's stay
    for rel in sorted(old - newset, key=lambda r: -r.count("/")):
        parent = (out / rel).parent
        while parent != out and parent.is_dir() and not any(parent.iterdir()):
            parent.rmdir()
            parent = parent.parent
    if not prune:
        record_outputs(out, new)
        return
    # one manifest at the top lists the run's tree (sub-folder ones would list stale entries)
    for root, dirs, files in os.walk(out):
        dirs[:] = [d for d in dirs if not d.startswith(_OWN_PREFIX)]
        if MANIFEST in files and Path(root) != out:
            (Path(root) / MANIFEST).unlink(missing_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)
    record_outputs(out, new)


def experiment_inputs(exp) -> list[Path]:
    """Every path an experiment reads: its TOML and each string of it naming an existing file or folder
    (relative to the TOML), plus the parsed deposit and video paths.

    Parameters
    ----------
    exp : Experiment or path-like
        A loaded experiment, or the path of its TOML (read as text only: for a command such
        as ``heapseg inspect`` that runs on a TOML that may not validate).

    Returns
    -------
    list of Path
    """
    src = exp if isinstance(exp, (str, os.PathLike)) else getattr(exp, "source", None)
    paths: list[Path] = []
    if src:
        paths.append(Path(src))
        base = Path(src).parent
        try:
            import tomllib

            data = tomllib.loads(Path(src).read_text())
        except (OSError, ValueError, UnicodeDecodeError):
            data = {}

        def walk(v):
            if isinstance(v, dict):
                for x in v.values():
                    walk(x)
            elif isinstance(v, list):
                for x in v:
                    walk(x)
            elif isinstance(v, str) and v.strip() and len(v) < 4096:
                try:
                    p = base / v
                    if p.exists():
                        paths.append(p)
                except (OSError, ValueError):
                    pass

        walk(data)
    dep, vid = getattr(exp, "deposit", None), getattr(exp, "video", None)
    for obj, keys in ((dep, ("image", "heavy_ref", "light_ref")), (vid, ("path",))):
        for k in keys:
            v = getattr(obj, k, None) if obj is not None else None
            if v is not None:
                paths.append(Path(v))
    return paths
