"""One-line user errors and the CLI wrapper that turns them into exit codes.

Library code raises :class:`InputError` (or a subclass) for anything the user
can fix -- a missing file, an impossible parameter, a box outside the image.
Console entry points wrap their ``main`` with :func:`run_cli`, which prints
``prog: error: message`` on one line to stderr and exits non-zero instead of
showing a traceback.  Set ``HEAPSEG_DEBUG=1`` to see the traceback anyway.
"""

from __future__ import annotations

import argparse
import atexit
import errno
import functools
import gc
import logging
import math
import os
import re
import sys
import warnings
from pathlib import Path
from typing import Callable, Sequence

from . import progress as _progress

__all__ = [
    "InputError",
    "HeapsegWarning",
    "CliParser",
    "run_cli",
    "require_file",
    "check_positive",
    "check_nonnegative",
    "check_fraction",
    "check_finite",
    "positive_float",
    "nonnegative_float",
    "fraction",
    "finite_float",
    "positive_int",
    "float_list",
]


class InputError(ValueError):
    """A problem with the user's input, reported as one line without traceback."""


class HeapsegWarning(UserWarning):
    """Something the user should know about a result that is still written.

    Under :func:`run_cli` each is printed as one line ``prog: warning: message``.
    """


class CliParser(argparse.ArgumentParser):
    """argparse with one-line errors: ``prog: error: message (see 'prog --help')``, exit 2.

    The usage block is not printed before the message (``--help`` shows it).
    Sub-command parsers made with ``add_subparsers`` inherit the class.  Every parser takes
    ``-v/--verbose`` (debug messages) and ``-q/--quiet`` (no progress bars nor information
    lines: warnings and errors only), applied by :func:`run_cli` through the ``heapseg`` logger.

    Parameters
    ----------
    *args, **kwargs
        As for :class:`argparse.ArgumentParser`.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        add_verbosity(self)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(str(message).split())} (see '{self.prog} --help')\n")


def add_verbosity(parser: argparse.ArgumentParser) -> None:
    """``-v/--verbose`` and ``-q/--quiet`` on ``parser`` (read by :func:`run_cli` from argv)."""
    parser.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                        help="show debug messages")
    parser.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress bars nor information lines (warnings and errors only)")


def verbosity(argv) -> int:
    """-1 (``-q``), 0 or 1 (``-v``) from command-line words (before a ``--``)."""
    level = 0
    for a in argv:
        if a == "--":
            break
        if a in ("-q", "--quiet"):
            return -1
        if a == "--verbose" or re.fullmatch(r"-v+", a):
            level = 1
    return level


def configure_logging(level: int, prog: str) -> None:
    """The ``heapseg`` logger for a command: ``prog: message`` lines on stderr, debug with
    ``level`` 1, information with 0, warnings only with -1 (then no progress bars either)."""
    log = logging.getLogger("heapseg")
    for h in [h for h in log.handlers if getattr(h, "_heapseg_cli", False)]:
        log.removeHandler(h)
    h = logging.StreamHandler(sys.stderr)
    h._heapseg_cli = True
    h.setFormatter(logging.Formatter(f"{prog}: %(message)s"))
    log.addHandler(h)
    log.propagate = False
    log.setLevel({-1: logging.WARNING, 0: logging.INFO, 1: logging.DEBUG}[level])
    _progress.QUIET[0] = level < 0


def _fast_exit() -> None:
    """Skip the garbage collector's passes over every object at interpreter exit.

    After a command the process holds numpy, pandas, numba and matplotlib (millions of
    objects); the collections of interpreter shutdown cost 0.5-1 s of a few-second command.
    ``gc.freeze`` in an ``atexit`` handler (run after the command's output is written, before
    the shutdown) exempts them; memory goes back to the system at exit anyway.
    """

    atexit.register(gc.freeze)


def path_too_long(path, what: str = "") -> str:
    """The one line for a path the system refuses as too long: which limit, per name or in all."""
    text = os.fspath(path)
    try:
        name_max, path_max = os.pathconf("/", "PC_NAME_MAX"), os.pathconf("/", "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    longest = max((len(part) for part in text.split(os.sep)), default=0)
    why = (f"one name in it has {longest} characters, the system allows at most {name_max} per name"
           if longest > name_max else f"{len(text)} characters, the system allows at most {path_max} in all")
    short = text if len(text) <= 120 else f"{text[:50]}...{text[-50:]}"
    return f"{what + ': ' if what else ''}path too long ({why}): {short}"


def run_cli(main: Callable[[Sequence[str] | None], int | None], argv=None, prog: str | None = None) -> int:
    """Run a CLI ``main(argv)`` turning user errors into a one-line message.

    :class:`HeapsegWarning` warnings are printed as ``prog: warning: message`` lines
    while ``main`` runs.

    Parameters
    ----------
    main : callable
        ``main(argv)``, returning an exit status or None.
    argv : list of str, optional
        Arguments (default: the process's; then the process exits without the
        interpreter's slow teardown).
    prog : str, optional
        Name in the messages (default from ``main``'s package: ``heap-ptv``, ...).

    Returns
    -------
    status : int
        0 on success, 2 for :class:`InputError` and other expected failures
        (missing files, bad values, not enough memory), 1 for an unexpected
        internal error (still one line unless ``HEAPSEG_DEBUG`` is set), 130 when
        interrupted.
    """
    prog = prog or _prog_of(main)
    debug = os.environ.get("HEAPSEG_DEBUG", "") not in ("", "0")
    if argv is None:  # a command-line process (not a call from Python): see _fast_exit
        _fast_exit()
    shown = warnings.showwarning

    def one_line_warning(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, HeapsegWarning):
            print(f"{prog}: warning: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = one_line_warning
    configure_logging(verbosity(sys.argv[1:] if argv is None else argv), prog)
    try:
        rc = main(argv)
        return int(rc or 0)
    except MemoryError as exc:  # a resource limit the library did not foresee: still the input's size
        if debug:
            raise
        detail = f" ({_one_line(exc)})" if str(exc) else ""
        print(f"{prog}: error: not enough memory for this input{detail}; reduce its size or resolution",
              file=sys.stderr)
        return 2
    except SystemExit as exc:  # argparse errors and explicit exits
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 2)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except (InputError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
            PermissionError) as exc:
        if debug:
            raise
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        if debug:
            raise
        if exc.errno == errno.ENAMETOOLONG:  # a path the system cannot take is the user's input
            print(f"{prog}: error: {path_too_long(exc.filename or '')}", file=sys.stderr)
            return 2
        print(f"{prog}: internal error: {type(exc).__name__}: {_one_line(exc)} "
              f"(set HEAPSEG_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 -- last resort: never a traceback
        if debug:
            raise
        print(f"{prog}: internal error: {type(exc).__name__}: {_one_line(exc)} "
              f"(set HEAPSEG_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = shown


#: console-script names of the packages' CLIs (the ``prog`` when run_cli is not told one)
_PROGS = {"heapseg.model": "heap-model", "heapseg.ptv": "heap-ptv", "heapseg.imaging": "heap-imaging",
          "heapseg.synthetic": "heap-synth", "heapseg": "heapseg"}


def _prog_of(main) -> str:
    mod = getattr(main, "__module__", "") or ""
    for pkg in sorted(_PROGS, key=len, reverse=True):
        if mod == pkg or mod.startswith(pkg + "."):
            return _PROGS[pkg]
    return Path(sys.argv[0]).name


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{exc.strerror}: {exc.filename}"
    text = str(exc) or type(exc).__name__
    return " ".join(text.split())


# --- validation helpers used by library code ---------------------------------

def require_file(path, what: str = "file") -> Path:
    """Return ``Path(path)`` if it is an existing regular file, else raise InputError.

    Parameters
    ----------
    path : str or Path
        The file.
    what : str
        Its name in the message (e.g. ``"--heavy-ref"``).

    Returns
    -------
    path : Path

    Raises
    ------
    InputError
        If the file does not exist or is not a regular file.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found: {p}")
    if not p.is_file():
        raise InputError(f"{what} is not a file: {p}")
    return p


def check_finite(value, name: str) -> float:
    """``value`` as a finite float, else InputError naming ``name``.

    Parameters
    ----------
    value : object
        Anything ``float()`` accepts.
    name : str
        Parameter name in the message.

    Returns
    -------
    value : float

    Raises
    ------
    InputError
        If ``value`` is not a number or not finite.

    Examples
    --------
    >>> check_finite("2.5", "pe")
    2.5
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{name} must be finite, got {value!r}")
    return v


def check_positive(value, name: str) -> float:
    """``value`` as a finite float > 0, else InputError naming ``name``.

    Parameters
    ----------
    value : object
        Anything ``float()`` accepts.
    name : str
        Parameter name in the message.

    Returns
    -------
    value : float

    Raises
    ------
    InputError
        If ``value`` is not a finite number > 0.
    """
    v = check_finite(value, name)
    if v <= 0:
        raise InputError(f"{name} must be > 0, got {value!r}")
    return v


def check_nonnegative(value, name: str) -> float:
    """``value`` as a finite float >= 0, else InputError naming ``name``.

    Parameters
    ----------
    value : object
        Anything ``float()`` accepts.
    name : str
        Parameter name in the message.

    Returns
    -------
    value : float

    Raises
    ------
    InputError
        If ``value`` is not a finite number >= 0.
    """
    v = check_finite(value, name)
    if v < 0:
        raise InputError(f"{name} must be >= 0, got {value!r}")
    return v


def check_fraction(value, name: str) -> float:
    """``value`` as a float in [0, 1], else InputError naming ``name``.

    Parameters
    ----------
    value : object
        Anything ``float()`` accepts.
    name : str
        Parameter name in the message.

    Returns
    -------
    value : float

    Raises
    ------
    InputError
        If ``value`` is not a number in [0, 1].
    """
    v = check_finite(value, name)
    if not 0.0 <= v <= 1.0:
        raise InputError(f"{name} must be in [0, 1], got {value!r}")
    return v


# --- argparse ``type=`` converters ---------------------------------------------

def _argtype(check):
    """An argparse ``type=`` converter from a ``check_*`` function (same rule, argparse's error)."""
    def conv(text):
        try:
            return check(text, "value")
        except InputError as exc:
            raise argparse.ArgumentTypeError(str(exc).replace("value ", "")) from None
    conv.__name__ = check.__name__.replace("check_", "")
    rule = (check.__doc__ or "").splitlines()[0].replace("``value`` as a ", "").split(", else")[0]
    conv.__doc__ = (f"argparse ``type=``: a {rule}.\n\nParameters\n----------\ntext : str\n"
                    f"    The command-line value.\n\nReturns\n-------\nvalue : float\n\n"
                    f"Raises\n------\nargparse.ArgumentTypeError\n    If ``text`` is not a {rule}.\n")
    return conv


positive_float = _argtype(check_positive)
nonnegative_float = _argtype(check_nonnegative)
fraction = _argtype(check_fraction)
finite_float = _argtype(check_finite)


def positive_int(text) -> int:
    """argparse ``type=``: an integer > 0.

    Parameters
    ----------
    text : str
        The command-line value.

    Returns
    -------
    value : int

    Raises
    ------
    argparse.ArgumentTypeError
        If ``text`` is not an integer > 0.
    """
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def float_list(n: int | None = None):
    """argparse ``type=`` for ``"a,b,c"`` -> list of finite floats (exactly ``n`` if given).

    Parameters
    ----------
    n : int, optional
        Required number of values.

    Returns
    -------
    conv : callable
        The converter ``conv(text) -> list of float``, raising
        :class:`argparse.ArgumentTypeError` for a bad value.

    Examples
    --------
    >>> float_list(2)("0.5,1")
    [0.5, 1.0]
    """
    def conv(text):
        try:
            vals = [float(t) for t in str(text).split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
        if any(not math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"values must be finite, got {text!r}")
        if n is not None and len(vals) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {len(vals)} in {text!r}")
        return vals
    conv.__name__ = f"list of {n} numbers" if n else "number list"
    return conv


# --- library parameter names -> command-line flags -------------------------------------

def cli_flags(*names: str, **renamed: str) -> dict:
    """Parameter -> flag: ``--`` + the name with dashes, or the flag given in ``renamed``."""
    return {**{n: "--" + n.replace("_", "-") for n in names}, **renamed}


def to_flags(message: str, names) -> str:
    """``message`` (a library error naming Python parameters, e.g. ``diameter_px``) in a CLI's
    terms (``--diameter-px``).

    ``names`` maps parameter -> flag (or is an iterable of parameters, each flag
    ``--`` + the name with dashes).  A name with an underscore or a digit is replaced
    wherever it stands as a word; a plain word (``fps``, ``frames``) only where it names the
    parameter: before ``must``, ``:``, ``,``, ``and``/``or`` or at the end."""

    if not isinstance(names, dict):
        names = cli_flags(*names)
    for name, flag in sorted(names.items(), key=lambda kv: -len(kv[0])):
        tail = "" if re.search(r"[_\d]", name) else r"(?= must|:|,| and | or |$)"
        message = re.sub(rf"(?<![\w.-]){re.escape(name)}(?![\w-]){tail}", flag, message)
    return message


def cli_terms(names):
    """Decorator for a CLI's ``_main``: :class:`InputError` messages with :func:`to_flags`."""
    def wrap(fn):
        @functools.wraps(fn)  # keeps __module__: run_cli names the CLI (heap-ptv, ...) from it
        def inner(*a, **kw):
            try:
                return fn(*a, **kw)
            except InputError as exc:
                exc.args = (to_flags(str(exc), names),)  # same exception (and type), in the CLI's terms
                raise
        return inner
    return wrap
