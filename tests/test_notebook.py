"""docs/notebook.md runs as written: its code blocks, in order, on a small synthetic experiment."""

import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "notebook.md"


def test_notebook_example_runs(tmp_path, monkeypatch):
    from heapseg.synthetic.experiment import ExperimentSetup, write_experiment

    write_experiment(tmp_path / "experiment", ExperimentSetup(n_frames=30, seed=3), progress=False)
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) == 4
    ns: dict = {}
    for code in blocks:
        exec(compile(code, str(DOC), "exec"), ns)  # noqa: S102 -- the documentation's own code
    # the example reached the figure, with numbers a reader can trust
    assert (tmp_path / "comparison.png").stat().st_size > 10_000
    cmp = ns["cmp"]
    assert cmp.inputs["q"]["source"] == "measured" and cmp.inputs["S_D"]["source"] == "eq. 3.4"
    assert cmp.rms < 0.08
    assert ns["kin"].summary["units"] == "m,s" and len(ns["tracks"]) > 10_000
