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
    # the experiment's feed rate (as heapseg run passes it); no segregation step here: eq. 3.4
    assert cmp.inputs["q"]["source"] == "given" and cmp.inputs["q"]["value"] == ns["setup"].feed_rate
    assert cmp.inputs["S_D"]["source"] == "eq. 3.4" and cmp.inputs["k"]["source"] == "measured"
    assert ns["fit"].to_dict()["k"] == cmp.inputs["k"]["value"]   # the fit takes the measured k too
    assert cmp.rms < 0.08
    assert ns["kin"].units == "m,s" and len(ns["tracks"]) > 10_000
    assert ns["tracks"].attrs["heapseg"]["polarity"]["basis"] in ("references", "given")
