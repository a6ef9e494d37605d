"""One answer from every door: ``heapseg run``, the README's by-hand ``heap-model`` commands,
the notebook recipe (docs/notebook.md) and ``heapseg batch`` call the same library functions
with the same inputs (the measured k, S_D and kinematics; the TOML's c0, feed rate, density
ratio and diameter), so they give the same Pe, Lambda, fit and S_D to the last digit.

One small glass-steel experiment (9 frames, as in tests/test_batch.py) is run once by the
chain and once by a one-worker campaign; the by-hand commands and the notebook's model step
read the chain's deposit and kinematics files, as a user following the README would.
"""

import csv
import json
import os
import re
from pathlib import Path

import pytest

from heapseg.batch import run_campaign
from heapseg.cli import main as heapseg_main
from heapseg.experiment import load_experiment
from heapseg.model.cli import main as model_main
from heapseg.synthetic.experiment import ExperimentSetup, write_experiment

DOC = Path(__file__).resolve().parents[1] / "docs" / "notebook.md"

pytestmark = pytest.mark.xdist_group("doors")


@pytest.fixture(scope="module")
def doors(tmp_path_factory):
    root = tmp_path_factory.mktemp("doors")
    write_experiment(root / "campaign" / "gs", ExperimentSetup(case="glass-steel", n_frames=9, seed=3),
                     progress=False)
    toml = root / "campaign" / "gs" / "experiment.toml"
    run = root / "run"
    assert heapseg_main(["run", str(toml), "--out", str(run)]) == 0
    return root, toml, run


def _json(p):
    return json.loads(Path(p).read_text())


def _by_hand(toml, run, tmp):
    """The README's commands with the TOML's numbers, on the chain's deposit.csv and kinematics.json."""
    exp = load_experiment(toml)
    o = exp.model_options()
    dep, kin = str(run / "deposit" / "deposit.csv"), str(run / "ptv" / "kinematics.json")
    args = ["compare", "--deposit", dep, "--kinematics", kin, "--c0", repr(o["c0"]),
            "--feed-rate", repr(o["feed_rate"]), "--density-ratio", repr(o["density_ratio"]),
            "--diameter", repr(o["diameter"]), "--out", str(tmp / "cmp")]
    assert model_main(args) == 0
    assert model_main(["fit", "--deposit", dep, "--kinematics", kin, "--c0", repr(exp.c0),
                       "--out", str(tmp / "fit")]) == 0
    return _json(tmp / "cmp" / "comparison.json"), _json(tmp / "fit" / "fit.json")


def _notebook(toml, run, tmp, monkeypatch):
    """docs/notebook.md's inputs, deposit and model blocks as written, with the chain's
    kinematics (its tracking block is what ptv.track streams; tests/test_notebook.py runs it)."""
    from heapseg.model.compare import load_kinematics

    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    inputs, _, deposit, model_step = blocks
    monkeypatch.chdir(tmp)
    os.symlink(toml.parent, tmp / "experiment")
    kin = load_kinematics(run / "ptv" / "kinematics.json")
    ns: dict = {}
    exec(compile(inputs, str(DOC), "exec"), ns)  # noqa: S102 -- the documentation's own code
    exec(compile(deposit, str(DOC), "exec"), ns)  # noqa: S102
    ns["kin"] = kin
    exec(compile(model_step, str(DOC), "exec"), ns)  # noqa: S102
    return ns["cmp"].to_dict(), ns["fit"].to_dict()


def test_four_doors_one_answer(doors, tmp_path, monkeypatch):
    root, toml, run = doors
    chain_cmp, chain_fit = _json(run / "compare" / "comparison.json"), _json(run / "fit" / "fit.json")
    hand_cmp, hand_fit = _by_hand(toml, run, tmp_path)
    nb_cmp, nb_fit = _notebook(toml, run, tmp_path, monkeypatch)
    rows = run_campaign(root / "campaign", root / "batch", workers=1, log=open(os.devnull, "w"))
    with open(root / "batch" / "campaign.csv", newline="") as fh:
        csv_row = next(csv.DictReader(fh))
    assert rows[0]["status"] == "ok", rows[0]
    batch_cmp, batch_fit = _json(root / "batch" / "gs" / "compare" / "comparison.json"), \
        _json(root / "batch" / "gs" / "fit" / "fit.json")
    # every door used the same inputs, from the same sources
    for name, c in (("by hand", hand_cmp), ("notebook", nb_cmp), ("batch", batch_cmp)):
        for key in ("q", "delta", "D", "L", "S_D", "k", "c0"):
            assert (c["inputs"][key]["value"], c["inputs"][key]["source"]) == \
                (chain_cmp["inputs"][key]["value"], chain_cmp["inputs"][key]["source"]), (name, key)
        assert (c["pe"], c["lambda"]) == (chain_cmp["pe"], chain_cmp["lambda"]), name
    # q is the TOML's feed rate, k the measured one, in the comparison and the fit alike
    exp = load_experiment(toml)
    assert chain_cmp["inputs"]["q"] == {"value": exp.feed_rate, "unit": "m^2/s", "source": "given"}
    assert chain_cmp["inputs"]["k"]["source"] == "measured"
    for name, f in (("by hand", hand_fit), ("notebook", nb_fit), ("batch", batch_fit)):
        for key in ("lambda", "pe", "lambda_ci", "pe_ci", "sd", "k", "c0"):
            assert f[key] == chain_fit[key], (name, key)
    assert chain_fit["k"] == chain_cmp["inputs"]["k"]["value"] and chain_fit["sd"] is not None
    # campaign.csv shows the same numbers and where the model's inputs came from
    for col, want in (("pe", chain_cmp["pe"]), ("lambda", chain_cmp["lambda"]), ("lambda_fit", chain_fit["lambda"]),
                      ("pe_fit", chain_fit["pe"]), ("sd_fit", chain_fit["sd"]),
                      ("S_D_used", chain_cmp["inputs"]["S_D"]["value"]), ("q_used", exp.feed_rate)):
        assert float(csv_row[col]) == want, col
    assert csv_row["S_D_source"] == chain_cmp["inputs"]["S_D"]["source"] and csv_row["q_source"] == "given"


@pytest.mark.parametrize("module, prog", [("heapseg.cli", "heapseg"), ("heapseg.model.cli", "heap-model"),
                                          ("heapseg.ptv.cli", "heap-ptv"), ("heapseg.synthetic.cli", "heap-synth")])
def test_every_command_has_version(module, prog, capsys):
    import importlib

    import heapseg

    assert importlib.import_module(module).main(["--version"]) == 0   # (run_cli returns the exit status)
    assert capsys.readouterr().out.strip() == f"{prog} {heapseg.__version__}"
