"""One line on stderr when heapseg's numba kernels are being compiled (a cold cache).

The kernels are compiled once, on their first call after an install, and cached on disk
(``@njit(cache=True)``: ``__pycache__`` beside the sources, or ``NUMBA_CACHE_DIR``); every
later process loads them in milliseconds.  Numba broadcasts a ``numba:compile`` event only
when a cache lookup misses, so a listener on it says, before the compiler starts, that the
run is slow because it is compiling, not because it hangs.  Once per install: a marker file
in the cache (:func:`marker`), written when that first compilation ends, keeps later
compilations of new specialisations (the first 16-bit video, a float image) quiet.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["install", "marker", "MESSAGE"]

#: what the user reads (the time measured on a two-core machine: benchmarks/bench_startup.py --cold)
MESSAGE = "{prog}: compiling kernels (first run after install, up to ~30 s; cached for later runs)"

_state = {"installed": False, "said": False}


def _prog() -> str:
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return name if name.startswith("heap") else "heapseg"


def marker() -> Path:
    """The file that says this install's kernels were compiled once (in numba's cache:
    ``NUMBA_CACHE_DIR``, else ``ptv/__pycache__`` beside the kernels)."""
    root = os.environ.get("NUMBA_CACHE_DIR")
    base = Path(root) if root else Path(__file__).resolve().parents[1] / "ptv" / "__pycache__"
    return base / "heapseg-kernels-compiled"


def _said_before() -> bool:
    try:
        return marker().exists()
    except OSError:
        return False


def _remember() -> None:
    if not _state["said"] or _said_before():
        return
    try:
        marker().parent.mkdir(parents=True, exist_ok=True)
        marker().write_text("heapseg's numba kernels were compiled here once; the notice is not repeated\n")
    except OSError:  # a read-only install: said again next time
        pass


def _say() -> None:
    if _state["said"]:
        return
    _state["said"] = True  # (forked workers inherit it)
    if _said_before():
        return  # this install compiled before: a new specialisation (e.g. 16-bit frames), quietly
    mp = sys.modules.get("multiprocessing")
    if mp is not None and mp.parent_process() is not None:
        return  # a worker (spawned ones start afresh): its parent speaks for the run, one line
    msg = MESSAGE.format(prog=_prog())
    tq = sys.modules.get("tqdm")  # a progress bar on stderr: write above it, not into it
    try:
        if tq is not None and hasattr(tq, "tqdm"):
            tq.tqdm.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr, flush=True)
    except (OSError, ValueError):  # stderr closed: nothing to say it to
        pass


def install() -> None:
    """Listen for compilations of heapseg's kernels (idempotent; numba must be importable)."""
    if _state["installed"]:
        return
    _state["installed"] = True
    from numba.core import event

    class _Notice(event.Listener):
        def on_start(self, ev):
            d = ev.data or {}
            disp = d.get("dispatcher")
            mod = getattr(getattr(disp, "py_func", None), "__module__", "") or ""
            if mod.startswith("heapseg."):
                _say()

        def on_end(self, ev):
            _remember()

    event.register("numba:compile", _Notice())
