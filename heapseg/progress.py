"""Progress bars that show where a person is looking and stay out of logs.

:func:`progress_bar` is ``tqdm.auto``'s bar (a widget in Jupyter, text on a terminal), shown
when asked for and the output is a terminal or a notebook, and never under CI (``CI`` set)
nor when stderr is a file or pipe (a log).
"""

from __future__ import annotations

import os
import sys

__all__ = ["QUIET", "show_progress", "progress_bar"]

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


def progress_bar(total: int, desc: str, unit: str = "frame", progress: bool = True):
    """A ``tqdm.auto`` bar of ``total`` steps, disabled where :func:`show_progress` says so."""
    # (tqdm is imported here: only the commands that show a bar need it)
    from tqdm.auto import tqdm

    mi, tqdm.monitor_interval = tqdm.monitor_interval, 0  # no monitor thread: forking workers stays safe
    try:
        return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not show_progress(progress))
    finally:
        tqdm.monitor_interval = mi
