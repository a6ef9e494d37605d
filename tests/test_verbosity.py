"""-v / -q on every command, through the heapseg logger: -q hides progress bars and
information lines, -v shows debug messages."""

import argparse
import io

import pytest

from heapseg import progress
from heapseg.cli import _parser as heapseg_parser
from heapseg.errors import configure_logging, verbosity
from heapseg.imaging.cli import build_parser as imaging_parser
from heapseg.model.cli import build_parser as model_parser
from heapseg.ptv.cli import build_parser as ptv_parser
from heapseg.ptv.cli import main as ptv_main
from heapseg.synthetic.cli import _build_parser as synth_parser


def _subparsers(p):
    acts = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    return list(acts[0].choices.items()) if acts else []


@pytest.mark.parametrize("build", [heapseg_parser, model_parser, ptv_parser, imaging_parser, synth_parser])
def test_every_command_takes_v_and_q(build):
    p = build()
    subs = _subparsers(p)
    assert subs
    for name, sp in [("", p)] + subs:
        opts = {o for a in sp._actions for o in a.option_strings}
        assert {"-v", "--verbose", "-q", "--quiet"} <= opts, (p.prog, name)


def test_verbosity_words():
    assert verbosity(["track", "x", "-q"]) == -1 and verbosity(["-vv", "run"]) == 1
    assert verbosity(["run", "a.toml"]) == 0 and verbosity(["--", "-q"]) == 0


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_quiet_hides_progress(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    configure_logging(0, "heap-ptv")
    assert progress.show_progress(True, _Tty())
    configure_logging(-1, "heap-ptv")
    try:
        assert not progress.show_progress(True, _Tty())
    finally:
        configure_logging(0, "heap-ptv")


def test_info_by_default_none_with_q_debug_with_v(tmp_path, capsys):
    import tifffile

    from test_image_frame import _drifting_discs

    frames, _ = _drifting_discs(n_frames=5)
    tifffile.imwrite(tmp_path / "v.tif", frames)
    err = {}
    for flag in (None, "-q", "-v"):
        argv = ["track", str(tmp_path / "v.tif"), "--diameter-px", "10", "--surface", "none",
                "--workers", "0", "--out", str(tmp_path / f"o{flag}")] + ([flag] if flag else [])
        assert ptv_main(argv) == 0
        err[flag] = capsys.readouterr().err
    assert "heap-ptv: polarity auto ->" in err[None] and "heap-ptv: track " not in err[None]
    assert "polarity auto" not in err["-q"] and "heap-ptv: track " not in err["-q"]
    assert "heap-ptv: polarity auto ->" in err["-v"] and "heap-ptv: track " in err["-v"]
