"""Input paths checked before any decoder sees them: one-line reasons, never a hang.

A FIFO, socket or device given as a video or image would block the reader (or read
forever); a file the user may not read is "permission denied", not "not a video"; a path
longer than the system allows is named as such.  Pure checks on a path (no decoding).
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from .errors import InputError, path_too_long

__all__ = ["check_input", "permission_message"]


def permission_message(what: str, path) -> str:
    """The one line for an input that exists but may not be read."""
    return f"{what}: permission denied: cannot read {path} (check the file's owner and mode)"


def _open_probe(p: Path) -> None:
    with open(p, "rb") as f:  # (non-blocking: only regular files get here)
        f.read(1)


def check_input(path, what: str = "input", folder_ok: bool = True) -> Path:
    """``path`` as a Path if it is a readable regular file (or, with ``folder_ok``, a folder), else
    an :class:`InputError` naming why."""
    text = os.fspath(path)
    p = Path(text)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise InputError(f"{what} not found: {_short(text)}") from None
    except PermissionError:
        raise InputError(permission_message(what, _short(text))) from None
    except OSError as exc:
        if exc.errno == errno.ENAMETOOLONG:
            raise InputError(path_too_long(text, what)) from None
        raise InputError(f"{what}: cannot open {_short(text)}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        if not folder_ok:
            raise InputError(f"{what} is a folder, not a file: {_short(text)}")
        if not os.access(p, os.R_OK | os.X_OK):
            raise InputError(permission_message(what, _short(text)))
        return p
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode)
                else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "not a regular file")
        raise InputError(f"{what} {_short(text)} is {kind}: give a regular file (it is read more than once)")
    try:
        _open_probe(p)
    except PermissionError:
        raise InputError(permission_message(what, _short(text))) from None
    except OSError as exc:
        raise InputError(f"{what}: cannot read {_short(text)}: {exc.strerror or exc}") from None
    return p


def _short(text: str, n: int = 120) -> str:
    return text if len(text) <= n else f"{text[:50]}...{text[-50:]}"
