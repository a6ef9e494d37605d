"""One answer from every door: ``heapseg run``, the README's by-hand ``heap-model`` commands,
the notebook recipe (docs/notebook.md) and ``heapseg batch`` call the same library functions
with the same inputs (the measured k, S_D and kinematics; the TOML's c0, feed rate, density
ratio and diameter), so they give the same Pe, Lambda, fit and S_D to the last digit.

One small glass-steel experiment (9 frames, as in tests/test_batch.py) is run once by the
chain and once by a one-worker campaign; the by-hand commands and the notebook's model step
read the chain's deposit and kinematics files, as a user following the README would.
"""

import csv
import math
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


def test_results_are_typed_and_to_dict_is_the_json_written(doors, tmp_path):
    """Fit, Comparison, Kinematics and SegregationResult: attributes and to_dict() are what the
    chain wrote (fit.json, comparison.json, kinematics.json and its "segregation" part)."""
    import shutil

    from heapseg import model
    from heapseg.kinematics import compute_kinematics
    from heapseg.model.compare import load_kinematics
    from heapseg.ptv.tracks_io import load_tracks
    from heapseg.segregation import run_segregation

    _, toml, run = doors
    exp = load_experiment(toml)
    import pandas as pd

    dep = pd.read_csv(run / "deposit" / "deposit.csv")[["x_norm", "c_light", "stderr"]]
    dep.attrs["source"] = "deposit/deposit.csv"  # as the chain names it
    kin_file = load_kinematics(run / "ptv" / "kinematics.json")
    kin_file["_path"] = "ptv/kinematics.json"
    fit_json, cmp_json = _json(run / "fit" / "fit.json"), _json(run / "compare" / "comparison.json")
    f = model.fit(dep, kinematics=kin_file, **exp.fit_options())
    assert json.loads(json.dumps(f.to_dict())) == fit_json
    for attr, key in (("pe", "pe"), ("lam", "lambda"), ("sd", "sd"), ("rms", "rms"), ("chi2_red", "chi2_red"),
                      ("n_points", "n_points"), ("c0", "c0"), ("k", "k"), ("pe_source", "pe_source"),
                      ("delta", "delta"), ("L", "L"), ("sd_unit", "sd_unit")):
        assert getattr(f, attr) == fit_json[key], attr
    assert list(f.sd_ci) == fit_json["sd_ci"] and list(f.lam_ci) == fit_json["lambda_ci"]
    assert f.result["pe"] == f.pe  # the dict stays for existing callers
    c = model.compare(dep, kin_file, **exp.model_options())
    assert json.loads(json.dumps(c.to_dict())) == cmp_json
    assert (c.pe, c.lam, c.rms) == (cmp_json["pe"], cmp_json["lambda"], cmp_json["rms"])
    # Kinematics: the headline numbers as attributes, to_dict() its summary
    tracks, meta = load_tracks(run / "ptv")
    k = compute_kinematics(tracks)
    for name in ("delta", "k", "L", "q", "D", "units"):
        assert getattr(k, name) == k.to_dict()[name], name
    assert k.delta == pytest.approx(meta["delta"], rel=1e-9) and k.D == pytest.approx(meta["D"], rel=1e-9)
    # SegregationResult.to_dict() is the summary kinematics.json["segregation"] holds
    seg_dir = tmp_path / "ptv"
    shutil.copytree(run / "ptv", seg_dir)
    diameter = exp.diameter if exp.px_size else exp.video.diameter_px
    res = run_segregation(seg_dir, density_ratio=exp.density_ratio, diameter=diameter, c_feed=exp.c0)
    written = _json(seg_dir / "kinematics.json")["segregation"]
    assert {k_: written[k_] for k_ in res.to_dict()} == json.loads(json.dumps(res.to_dict()))
    assert res.sd == written["S_D"] and list(res.sd_ci) == written["S_D_ci"]


def test_report_and_campaign_csv_are_honest(doors):
    """What entered Pe and Lambda is in report.md and comparison.json with its sources and
    gives Pe and Lambda; no S_D bound beyond the layer length is printed as a number in the
    report or campaign.csv; "not significant" only when the interval holds zero."""
    from heapseg.batch import read_row

    _, toml, run = doors
    cmp_ = _json(run / "compare" / "comparison.json")
    kin = _json(run / "ptv" / "kinematics.json")
    inp = cmp_["inputs"]
    q, delta, D, L, sd = (inp[k]["value"] for k in ("q", "delta", "D", "L", "S_D"))
    assert cmp_["pe"] == pytest.approx(2 * q * delta / (D * L), rel=1e-12)  # eq. 4.2's Pe
    assert cmp_["lambda"] == pytest.approx(sd * L / delta ** 2, rel=1e-12)  # and Lambda
    md = (run / "report.md").read_text()
    for key in ("q", "delta", "D", "S_D"):
        e = inp[key]
        row = next(line for line in md.splitlines() if line.startswith(f"| {key} used ("))
        assert f"({e['source']}" in row and f"{e['value']:.4g}" in row, (key, row)
    # the numbers printed in the report: none is an S_D bound beyond +-L (the case has one)
    lo, hi = kin["S_D_ci"]
    assert max(abs(lo), abs(hi)) > kin["L"]  # (else this test proves nothing)
    for b in (lo, hi):
        if abs(b) >= kin["L"]:
            assert f"{b:.4g}" not in md and f"{b:.3g}" not in md, b
    assert "(unbounded)" in md
    row = read_row(run, toml)
    for col in ("S_D_lo", "S_D_hi"):
        v = row[col]
        assert v is None or abs(v) < kin["L"], (col, v)  # (empty: unbounded)
    # "not significant" only when the interval holds zero, else "imprecise"
    holds_zero = lo <= 0 <= hi
    assert ("S_D not significant" in md or "is not significant" in md) == holds_zero
    if not holds_zero:
        assert "imprecise" in md
