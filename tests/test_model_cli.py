"""heap-model predict: files, contents, and one-line errors with nothing written."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from heapseg.model.cli import main
from heapseg.outputs import MANIFEST  # (heapseg's record of what it wrote: not a temporary)
from reference.figure10 import fig10_windows


def test_predict_dimensionless_writes_four_files(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["predict", "--pe", "189", "--lambda", "0.21", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Pe = 189" in printed and "Lambda = 0.21" in printed
    assert sorted(p.name for p in out.iterdir() if p.name != MANIFEST) == ["deposit.csv", "field.npz", "parameters.json", "prediction.png"]
    dep = pd.read_csv(out / "deposit.csv")
    assert list(dep.columns) == ["x_norm", "c_light"]
    assert dep.x_norm.iloc[0] == 0 and dep.x_norm.iloc[-1] == 1
    # the written deposit meets the Figure 10 windows (tests/reference/figure10.py: Pe x 2
    # or Lambda x 1.3 fail them) and conserves c0
    ok = fig10_windows(dep.x_norm.to_numpy(), dep.c_light.to_numpy())
    assert all(ok.values()), ok
    assert abs(np.trapezoid(dep.c_light, dep.x_norm) - 0.5) < 1e-4
    f = np.load(out / "field.npz")
    assert f["c"].shape == (f["z"].size, f["x"].size)
    params = json.loads((out / "parameters.json").read_text())
    assert params["pe"] == 189 and params["lambda"] == 0.21 and params["c0"] == 0.5
    assert (out / "prediction.png").stat().st_size > 10_000


def test_predict_physical_inputs(tmp_path, capsys):
    """SI inputs of the paper's Figure 10 top row: the CLI's Pe and Lambda are the
    library's (HeapParameters, checked against the paper's table in test_model_params)
    and the paper's printed Pe = 189, Lambda = 0.21 to the rounding of its inputs."""
    from heapseg.model import HeapParameters

    out = tmp_path / "o"
    rc = main(["predict", "--density-ratio", "3.04", "--diameter", "0.003", "--feed-rate", "0.0035",
               "--diffusivity", "2.24e-6", "--length", "0.40", "--depth", "0.024", "--out", str(out)])
    assert rc == 0
    p = json.loads((out / "parameters.json").read_text())
    hp = HeapParameters(3.04, 0.003, 0.0035, 2.24e-6, 0.40, 0.024)
    assert p["sd_source"] == "eq. 3.4" and p["sd_m"] == pytest.approx(0.27e-3, abs=0.005e-3)  # paper Fig. 12
    assert p["pe"] == pytest.approx(hp.pe, rel=1e-12) and p["lambda"] == pytest.approx(hp.lam, rel=1e-12)
    assert p["pe"] == pytest.approx(189, rel=0.02)
    assert f"Pe = {p['pe']:.4g}" in capsys.readouterr().out
    # the deposit is the solver's at those Pe and Lambda
    dep = pd.read_csv(out / "deposit.csv")
    from heapseg.model import solve

    ref = solve(hp.pe, hp.lam)
    np.testing.assert_allclose(dep.c_light, ref.deposit, atol=1e-12)
    rc = main(["predict", "--density-ratio", "3.04", "--diameter", "0.003", "--feed-rate", "0.0035",
               "--diffusivity", "2.24e-6", "--length", "0.40", "--depth", "0.024", "--sd", "0.29e-3",
               "--c0", "0.2", "--k", "2.0", "--out", str(out)])
    p = json.loads((out / "parameters.json").read_text())
    assert rc == 0 and p["sd_source"] == "given"
    assert p["lambda"] == pytest.approx(0.21, abs=0.01)    # the paper's Lambda with its S_D = 0.29 mm
    assert p["c0"] == 0.2 and p["k"] == 2.0


PHYS = ["--density-ratio", "3.04", "--diameter", "0.003", "--feed-rate", "0.0035",
        "--diffusivity", "2.24e-6", "--length", "0.40", "--depth", "0.024"]


@pytest.mark.parametrize("args, name", [
    (["--pe", "0", "--lambda", "0.2"], "--pe"),
    (["--pe", "-5", "--lambda", "0.2"], "--pe"),
    (["--pe", "189", "--lambda", "-0.1"], "--lambda"),
    (["--pe", "nan", "--lambda", "0.2"], "--pe"),
    (["--pe", "189", "--lambda", "0.2", "--c0", "1.5"], "--c0"),
    (["--pe", "189"], "--lambda"),
    ([a if a != "3.04" else "0" for a in PHYS], "--density-ratio"),
    ([a if a != "0.40" else "-0.4" for a in PHYS], "--length"),
    ([a if a != "0.024" else "-0.024" for a in PHYS], "--depth"),
    ([a if a != "2.24e-6" else "nan" for a in PHYS], "--diffusivity"),
    (PHYS[:-2], "--depth"),
])
def test_bad_input_one_line_nothing_written(tmp_path, capsys, args, name):
    out = tmp_path / "out"
    rc = main(["predict", *args, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert "\n" not in err and name in err and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def test_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main(["predict", "--pe", "189", "--lambda", "0.21", "--out", str(blocker)])
    err = capsys.readouterr().err
    assert rc == 2 and "--out" in err and err.count("\n") == 1


def test_python_m_model_help():
    r = subprocess.run([sys.executable, "-m", "heapseg.model", "predict", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    assert "(m^2/s)" in r.stdout and "--lambda" in r.stdout and "eq. 3.4" in r.stdout
