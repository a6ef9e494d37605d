"""Command line ``heapseg`` (under construction)."""

from heapseg.errors import run_cli


def _main(argv=None):
    raise SystemExit("not implemented yet")


def main(argv=None) -> int:
    return run_cli(_main, argv)
