"""Progress bars that show where a person is looking and stay out of logs.

:func:`progress_bar` is ``tqdm.auto``'s bar (a widget in Jupyter, text on a terminal), shown
when asked for and the output is a terminal or a notebook, and never under CI (``CI`` set)
nor when stderr is a file or pipe (a log).
"""

from __future__ import annotations

import os
import sys

__all__ = ["QUIET", "show_progress", "progress_bar", "plain_bar"]

#: ``QUIET[0]``: a command run with ``-q`` (:func:`heapseg.errors.configure_logging`): no bars
QUIET = [False]


def show_progress(progress: bool = True, stream=None) -> bool:
    """Whether a bar asked for with ``progress`` is shown: in a Jupyter kernel or on a terminal,
    not under CI nor into a log file."""
    if not progress or os.environ.get("CI") or QUIET[0]:
        return False
    if "ipykernel" in sys.modules:  # a notebook: its stderr is no terminal but is seen
        return True
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _without_monitor(cls, *args, **kwargs):
    """``cls(*args, **kwargs)`` (a tqdm class) without tqdm's monitor thread.

    tqdm starts a monitor thread with its first bar, a disabled one included, and a disabled
    bar never stops it.  A process with a second thread no longer forks its locating workers
    but spawns them (:func:`heapseg.ptv.parallel.stream.choose_start_method`), each importing
    the whole stack again; the monitor only refreshes a stalled bar."""
    mi, cls.monitor_interval = cls.monitor_interval, 0
    try:
        return cls(*args, **kwargs)
    finally:
        cls.monitor_interval = mi


def progress_bar(total: int, desc: str, unit: str = "frame", progress: bool = True):
    """A ``tqdm.auto`` bar of ``total`` steps, disabled where :func:`show_progress` says so."""
    # (tqdm is imported here: only the commands that show a bar need it)
    from tqdm.auto import tqdm

    return _without_monitor(tqdm, total=total, desc=desc, unit=unit, file=sys.stderr,
                            disable=not show_progress(progress))


def plain_bar(*args, **kwargs):
    """``tqdm.tqdm(*args, **kwargs)`` (a text bar, as given) without tqdm's monitor thread
    (see :func:`_without_monitor`: the thread would make later locating workers spawn)."""
    from tqdm import tqdm

    return _without_monitor(tqdm, *args, **kwargs)
