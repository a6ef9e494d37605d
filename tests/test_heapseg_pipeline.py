"""``heapseg run`` / ``heapseg.run_experiment`` end to end on synthetic experiments: the
results in memory and on disk, c0 reaching the segregation step, all-or-nothing output."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import heapseg
from heapseg.cli import main as heapseg_main
from heapseg.synthetic.experiment import ExperimentSetup, write_experiment

# one worker runs this module: its module fixtures render/track once, not once per worker
pytestmark = pytest.mark.xdist_group("heapseg_pipeline")


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    write_experiment(out, ExperimentSetup(n_frames=40, seed=2), progress=False)
    return out


@pytest.fixture(scope="module")
def run(experiment, tmp_path_factory):
    out = tmp_path_factory.mktemp("res") / "results"
    return heapseg.run_experiment(experiment / "experiment.toml", out, log=open(os.devnull, "w")), out


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_run_writes_every_step_and_a_report(run):
    res, results = run
    for rel in ("deposit/deposit.csv", "deposit/deposit.png", "ptv/tracks.parquet", "ptv/kinematics.json",
                "ptv/kinematics.png", "ptv/segregation.png", "compare/comparison.json", "compare/comparison.png",
                "fit/fit.json", "report.md", "report.html"):
        assert (results / rel).is_file(), rel
    report = (results / "report.md").read_text()
    for fig in ("deposit/deposit.png", "ptv/kinematics.png", "compare/comparison.png"):
        assert f"]({fig})" in report
    assert report.count("data:image/png;base64,") == 0
    assert (results / "report.html").read_text().count("data:image/png;base64,") >= 5
    # nothing left beside OUT (the staging folder became OUT)
    assert [p.name for p in results.parent.iterdir()] == ["results"]


def test_results_hold_every_step_in_memory(run):
    """The Results object carries what the files say (no re-reading needed)."""
    res, results = run
    assert res.report == results / "report.md"
    kin = json.loads((results / "ptv" / "kinematics.json").read_text())
    assert res.kinematics.summary["us_inlet"] == kin["us_inlet"]
    assert res.segregation.sd == pytest.approx(kin["S_D"])
    cmp = json.loads((results / "compare" / "comparison.json").read_text())
    assert res.comparison.pe == pytest.approx(cmp["pe"]) and res.comparison.rms == pytest.approx(cmp["rms"])
    assert cmp["deposit_file"] == "deposit/deposit.csv" and cmp["kinematics_file"] == "ptv/kinematics.json"
    assert res.fit.lam == pytest.approx(json.loads((results / "fit" / "fit.json").read_text())["lambda"])
    assert len(res.deposit.profile) == 20
    assert len(res.tracks) > 10_000 and res.tracks["particle"].nunique() == kin["n_tracks"]


def test_run_measures_the_synthetic_truth(run, experiment):
    """The chain's numbers against the synthetic experiment's truth (40 frames, so loose bounds)."""
    res, results = run
    truth = json.loads((experiment / "truth.json").read_text())
    si = truth["video"]["si"]
    kin = json.loads((results / "ptv" / "kinematics.json").read_text())
    assert kin["units"] == "m,s"
    assert kin["us_inlet"] == pytest.approx(si["us_inlet"], rel=0.05)
    assert kin["L"] == pytest.approx(si["L"], rel=0.05)
    assert kin["delta"] == pytest.approx(si["delta"], rel=0.15)
    cmp = json.loads((results / "compare" / "comparison.json").read_text())
    # theory from the measured kinematics against the measured deposit, which was drawn
    # from model.solve with the video's own Pe and Lambda
    assert cmp["pe"] == pytest.approx(truth["deposit"]["model"]["pe"], rel=0.35)
    assert cmp["rms"] <= 0.06


def test_failed_step_names_step_and_file_and_writes_nothing(experiment, tmp_path, capsys):
    broken = tmp_path / "exp"
    shutil.copytree(experiment, broken)
    (broken / "video.avi").write_bytes(b"this is not a video")
    out = tmp_path / "new" / "res"
    assert heapseg_main(["run", str(broken / "experiment.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("heapseg: error: step 'ptv track' failed on ") and "video.avi" in err
    assert not (tmp_path / "new").exists()  # no empty --out (nor its parent) left behind


def test_failure_leaves_an_old_out_byte_for_byte(run, experiment, tmp_path):
    res, results = run
    out = tmp_path / "res"
    shutil.copytree(results, out)
    (out / "notes.txt").write_text("the user's own file")
    before = _tree(out)
    broken = tmp_path / "exp"
    shutil.copytree(experiment, broken)
    (broken / "deposit.png").write_bytes(b"not an image")
    with pytest.raises(heapseg.StepFailed, match=r"step 'imaging profile' failed on .*deposit.png"):
        heapseg.run_experiment(broken / "experiment.toml", out, log=open(os.devnull, "w"))
    assert _tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exp", "res"]  # no staging left


def test_out_naming_a_file_is_a_one_line_error(experiment, tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    assert heapseg_main(["run", str(experiment / "experiment.toml"), "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--out" in err and "not a folder" in err and f.read_text() == "x"


def test_run_beside_a_user_model_py_runs_heapsegs_model(experiment, tmp_path):
    """A model.py (or ptv.py) in the working folder is not what heapseg imports."""
    work = tmp_path / "work"
    work.mkdir()
    for name in ("model", "ptv", "imaging", "synthetic"):
        (work / f"{name}.py").write_text("raise SystemExit('the user file %s.py was imported')\n" % name)
    toml = (experiment / "experiment.toml").read_text()
    toml = toml[:toml.index("[video]")]  # deposit, and the model fit of it: fast
    (work / "exp.toml").write_text(toml.replace('"deposit.png"', f'"{experiment}/deposit.png"')
                                   .replace('"heavy_ref.png"', f'"{experiment}/heavy_ref.png"')
                                   .replace('"light_ref.png"', f'"{experiment}/light_ref.png"'))
    p = subprocess.run([sys.executable, "-m", "heapseg", "run", "exp.toml", "--out", "o"], cwd=work,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "user file" not in p.stderr
    assert json.loads((work / "o" / "fit" / "fit.json").read_text())["lambda"] > 0


def test_c0_reaches_the_segregation_step(tmp_path, monkeypatch):
    """c0 = 0.3 from the TOML calibrates the species detection efficiencies on the inlet flux.

    The locator is made to miss 30 % of the heavy beads' detections (each frame
    independently), so the efficiencies differ by construction; the true ratio p_l/p_h is
    counted against the synthetic trajectories.  The calibrated ratio must find it (20 %:
    40 frames, one inlet column); with c0 lost (gaps inside tracks: no linker memory, 1)
    or the default 0.5 (0.43 times the c0 = 0.3 value) it would be off by ~2x.
    """
    from heapseg.geometry import Surface
    from heapseg.ptv import tracker as pp

    exp = tmp_path / "exp"
    # the lattice start (warmup 0): the efficiency ratio below was calibrated on its packing
    write_experiment(exp, ExperimentSetup(n_frames=40, seed=2, c0=0.3, warmup=0), progress=False)
    assert "c0 = 0.3" in (exp / "experiment.toml").read_text()
    handle = pp.Tracker._handle

    def lossy(self, i, f):
        heavy = f[:, 3] <= self.species_model.threshold
        return handle(self, i, f[~(heavy & (np.random.default_rng(i).random(len(f)) < 0.3))])

    monkeypatch.setattr(pp.Tracker, "_handle", lossy)
    res = heapseg.run_experiment(exp / "experiment.toml", tmp_path / "res", fit=False, log=open(os.devnull, "w"))
    eff = res.segregation.efficiency
    assert eff["method"] == "inlet flux, c_feed=0.3"
    kin = json.loads((tmp_path / "res" / "ptv" / "kinematics.json").read_text())
    assert kin["segregation"]["detection_probability"]["method"] == "inlet flux, c_feed=0.3"
    # the true detection ratio: tracked rows matched to visible beads, per species, in the layer
    import pandas as pd

    tracks, traj = res.tracks, pd.read_csv(exp / "trajectories.csv.gz")
    s, d = Surface.from_points(kin["surface"]), kin["diameter_px"]
    hit = {"light": [0, 0], "heavy": [0, 0]}
    for f, g in tracks.groupby("frame"):
        t = traj[traj.frame == f]
        xs, zs = s.to_surface(t.x.to_numpy(), t.y.to_numpy())
        t = t[(zs > -12 * d) & (zs < -d) & (xs > 2 * d) & (xs < 0.5 * s.length)]
        found = cKDTree(g[["x", "y"]].to_numpy()).query(t[["x", "y"]].to_numpy())[0] < 3.0
        for sp in hit:
            m = (t.species == sp).to_numpy()
            hit[sp][0] += found[m].sum()
            hit[sp][1] += m.sum()
    true_ratio = (hit["light"][0] / hit["light"][1]) / (hit["heavy"][0] / hit["heavy"][1])
    assert true_ratio > 1.5  # the efficiencies do differ
    assert eff["light"] / eff["heavy"] == pytest.approx(true_ratio, rel=0.20)
