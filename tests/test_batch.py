"""``heapseg batch``: a 3-experiment campaign on a two-worker Dask LocalCluster.

Two small synthetic experiments (6 frames, glass-steel R_D = 3.04 and
ceramic-steel R_D = 1.88) and one deliberately broken one (its deposit still
is not an image).  The broken one must be reported as failed while the others
succeed, the campaign table must carry the physics (Lambda grows with R_D,
Figure 11; fitted Lambda near the deposit's true one), and a re-run must skip
the finished experiments and retry only the failed one.
"""

import csv
import hashlib
import json
import shutil
import tomllib

import pytest

from heapseg.batch import load_campaign
from heapseg.cli import main as heapseg_main
from heapseg.errors import InputError
from heapseg.synthetic.experiment import ExperimentSetup, write_experiment


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp("campaign")
    # 9 frames: with reference-trained labels (balanced glass/steel) 6 frames give too few pairs per
    # species for D; more than 9 would start locating processes, which a Dask worker (daemonic) cannot
    write_experiment(root / "gs", ExperimentSetup(case="glass-steel", n_frames=9, seed=3, warmup=0), progress=False)
    write_experiment(root / "cs", ExperimentSetup(case="ceramic-steel", n_frames=6, seed=4, warmup=0), progress=False)
    bad = root / "broken"
    bad.mkdir()
    for f in (root / "cs").iterdir():
        if f.is_file():
            shutil.copy(f, bad / f.name)
    (bad / "deposit.png").write_text("this is not an image\n")
    return root


def _rows(out):
    with open(out / "campaign.csv", newline="") as fh:
        return {r["name"]: r for r in csv.DictReader(fh)}


def test_campaign_on_a_two_worker_local_cluster(campaign, tmp_path, capsys):
    """One test (the runs are the expensive part; xdist must not split them)."""
    out = tmp_path / "out"
    rc = heapseg_main(["batch", str(campaign), "--out", str(out), "--workers", "2"])
    err = capsys.readouterr().err
    # --- failures are reported per experiment, the others succeed
    assert rc == 1, err                              # one experiment failed
    rows = _rows(out)
    assert set(rows) == {"gs", "cs", "broken"}
    assert rows["broken"]["status"] == "failed"
    assert "imaging profile" in rows["broken"]["error"] and "deposit.png" in rows["broken"]["error"]
    assert "broken: FAILED" in err and "2/3 ok; failed: broken" in err
    for k in ("gs", "cs"):
        assert rows[k]["status"] == "ok" and rows[k]["error"] == "", rows[k]
    assert (out / "campaign.png").stat().st_size > 10_000
    # --- the table carries the physics
    for k in ("gs", "cs"):
        r = {c: (float(v) if v not in ("", None) else None) for c, v in rows[k].items()
             if c not in ("name", "status", "error", "units", "experiment", "q_source", "S_D_source", "warnings")}
        for c in ("R_D", "q", "pe", "lambda", "lambda_fit", "lambda_fit_lo", "lambda_fit_hi", "pe_fit",
                  "D", "delta", "rms"):
            assert r[c] is not None and r[c] > 0, (k, c)
        assert r["lambda_fit_lo"] < r["lambda_fit"] < r["lambda_fit_hi"]
        # the fit to the imaged deposit finds the Lambda the deposit was drawn with
        lam_true = tomllib.loads((campaign / k / "experiment.toml").read_text())["model"]["lam"]
        assert r["lambda_fit"] == pytest.approx(lam_true, rel=0.2), (k, r["lambda_fit"], lam_true)
        assert r["rms"] < 0.1
        video = json.loads((campaign / k / "truth.json").read_text())["video"]
        assert r["delta"] == pytest.approx(video["delta_px"] * video["px_size"], rel=0.25)
    # Figure 11: a larger density ratio segregates more (larger Lambda)
    assert float(rows["gs"]["R_D"]) > float(rows["cs"]["R_D"])
    assert float(rows["gs"]["lambda_fit"]) > float(rows["cs"]["lambda_fit"])
    # --- a re-run skips the finished experiments and retries the failed one
    marks = {k: (out / k / "batch.json").stat().st_mtime_ns for k in ("gs", "cs", "broken")}
    rc = heapseg_main(["batch", str(campaign), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "gs: done before, skipped" in err and "cs: done before, skipped" in err
    assert "1 to run, 2 skipped" in err
    for k in ("gs", "cs"):
        assert (out / k / "batch.json").stat().st_mtime_ns == marks[k]        # not re-run
    assert (out / "broken" / "batch.json").stat().st_mtime_ns > marks["broken"]  # retried
    assert _rows(out) == rows | {"broken": _rows(out)["broken"]}
    assert _rows(out)["broken"]["status"] == "failed"


def test_campaign_toml_and_bad_campaigns(tmp_path, capsys):
    for k in ("gs", "cs"):
        (tmp_path / k).mkdir()
        (tmp_path / k / "experiment.toml").write_text('[video]\npath = "v.avi"\ndiameter_px = 10\n')
    listing = tmp_path / "campaign.toml"
    listing.write_text('name = "two"\nexperiments = ["gs/experiment.toml", "cs/experiment.toml"]\n')
    name, paths = load_campaign(listing)
    assert name == "two" and [p.parent.name for p in paths] == ["gs", "cs"]
    (tmp_path / "extra.toml").write_text('[video]\npath = "v.avi"\ndiameter_px = 10\n')
    name, paths = load_campaign(tmp_path)         # the folder: campaign.toml is not an experiment
    assert sorted(p.parent.name if p.name == "experiment.toml" else p.name for p in paths) == \
        ["cs", "extra.toml", "gs"]
    listing.write_text('experiments = ["nowhere/experiment.toml"]\n')
    with pytest.raises(InputError, match="not found"):
        load_campaign(listing)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert heapseg_main(["batch", str(empty), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no experiment TOML" in err and err.count("\n") == 1


def test_done_needs_status_hash_and_files(tmp_path):
    """What a re-run counts as complete: status ok, the same TOML, the result files there."""
    from heapseg.batch import _done
    from heapseg.io import write_json

    toml = tmp_path / "e.toml"
    cam = '[camera]\npx_size = 3e-4\nfps = 400.0\n'
    toml.write_text(cam + '[video]\npath = "v.avi"\ndiameter_px = 10\n')
    out = tmp_path / "out"
    (out / "ptv").mkdir(parents=True)
    (out / "ptv" / "kinematics.json").write_text("{}")
    sha = hashlib.sha256(toml.read_bytes()).hexdigest()
    write_json(out / "batch.json", {"status": "ok", "sha256": sha, "fit": True, "row": {"name": "e"}})
    assert _done(toml, out, True) == {"name": "e"}
    assert _done(toml, out, False) is None                       # run with other options
    (out / "ptv" / "kinematics.json").unlink()
    assert _done(toml, out, True) is None                        # a result file is gone
    (out / "ptv" / "kinematics.json").write_text("{}")
    toml.write_text(cam + '[video]\npath = "w.avi"\ndiameter_px = 10\n')
    assert _done(toml, out, True) is None                        # the experiment changed
    write_json(out / "batch.json", {"status": "failed", "sha256": sha, "fit": True, "row": {}})
    toml.write_text(cam + '[video]\npath = "v.avi"\ndiameter_px = 10\n')
    assert _done(toml, out, True) is None                        # failed runs are retried
