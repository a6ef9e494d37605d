"""One line on stderr when heapseg's numba kernels are being compiled (a cold cache).

The kernels are compiled once, on their first call after an install, and cached on disk
(``@njit(cache=True)``: ``__pycache__`` beside the sources, or ``NUMBA_CACHE_DIR``); every
later process loads them in milliseconds.  Numba broadcasts a ``numba:compile`` event only
when a cache lookup misses, so a listener on it says, once per process and before the
compiler starts, that the run is slow because it is compiling, not because it hangs.
"""

from __future__ import annotations

import os
import sys

__all__ = ["install", "MESSAGE"]

#: what the user reads (the time measured on a two-core machine: benchmarks/bench_startup.py --cold)
MESSAGE = "{prog}: compiling kernels (first run after install, up to ~30 s; cached for later runs)"

_state = {"installed": False, "said": False}


def _prog() -> str:
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return name if name.startswith("heap") else "heapseg"


def _say() -> None:
    if _state["said"]:
        return
    _state["said"] = True  # (forked workers inherit it)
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
            pass

    event.register("numba:compile", _Notice())
