"""Atomic output and one-line errors (heapseg.io, heapseg.errors)."""

import json

import pytest

from heapseg.errors import InputError, run_cli
from heapseg.io import output_dir, write_json
from heapseg.outputs import MANIFEST  # (heapseg's record of what it wrote: not a temporary)


def test_output_dir_commits_all_files(tmp_path):
    out = tmp_path / "out"
    with output_dir(out) as tmp:
        (tmp / "a.txt").write_text("a")
        write_json(tmp / "b.json", {"x": float("nan"), "y": 1})
    assert (out / "a.txt").read_text() == "a"
    assert json.loads((out / "b.json").read_text()) == {"x": None, "y": 1}
    assert {p.name for p in out.iterdir() if p.name != MANIFEST} == {"a.txt", "b.json"}  # no temp folder left


def test_output_dir_failure_keeps_old_results(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("good")
    with pytest.raises(RuntimeError):
        with output_dir(out) as tmp:
            (tmp / "a.txt").write_text("bad")
            raise RuntimeError("boom")
    assert (out / "a.txt").read_text() == "good"
    assert {p.name for p in out.iterdir() if p.name != MANIFEST} == {"a.txt"}


def test_run_cli_one_line(capsys):
    def main(argv):
        raise InputError("--pe must be > 0,\n got -1")
    assert run_cli(main, [], prog="x") == 2
    err = capsys.readouterr().err
    assert err.strip() == "x: error: --pe must be > 0, got -1"
    assert "Traceback" not in err


def test_outputs_are_readable_like_ordinary_files(tmp_path):
    import os
    umask = os.umask(0o022)
    try:
        write_json(tmp_path / "a.json", {"a": 1})
    finally:
        os.umask(umask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644


def test_atomic_path_folder_replaces_or_leaves(tmp_path):
    from heapseg.io import atomic_path

    target = tmp_path / "frames"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with atomic_path(target, folder=True) as tmp:
        assert tmp.is_dir() and not any(tmp.iterdir())
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]
    try:
        with atomic_path(target, folder=True) as tmp:
            (tmp / "half.txt").write_text("x")
            raise RuntimeError("fail")
    except RuntimeError:
        pass
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]
