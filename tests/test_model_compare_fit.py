"""heap-model compare / fit on model-generated deposits with realistic noise."""

import json

import numpy as np
import pandas as pd
import pytest

from heapseg.errors import InputError
from heapseg.model import solve
from heapseg.model.cli import main
from heapseg.model.compare import compare, load_kinematics, resolve_inputs, write_comparison
from heapseg.model.fit import fit, fit_deposit

DELTA, L, Q = 0.024, 0.40, 0.0035


def _case(tmp_path, pe, lam, sigma=0.03, nbins=50, seed=0, c0=0.5, name="dep.csv"):
    """Deposit drawn from a model prediction: binned, with Gaussian noise of
    ``sigma`` (like the imaging profile's per-column grey-level scatter) and
    the matching stderr column; plus SI kinematics giving exactly Pe, Lambda."""
    sol = solve(pe, lam, c0=c0)
    rng = np.random.default_rng(seed)
    x = (np.arange(nbins) + 0.5) / nbins
    c = np.clip(sol.deposit_at(x) + sigma * rng.standard_normal(nbins), 0, 1)
    dep = tmp_path / name
    pd.DataFrame({"x_norm": x, "c_light": c, "stderr": np.full(nbins, sigma)}).to_csv(dep, index=False)
    D = 2 * Q * DELTA / (pe * L)
    sd = lam * DELTA ** 2 / L
    kin = tmp_path / "kinematics.json"
    kin.write_text(json.dumps({"units": "m,s", "delta": DELTA, "L": L, "q": Q, "D": D, "k": 2.3,
                               "S_D": sd, "diameter": 0.003}))
    return dep, kin, D, sd


def test_compare_with_true_parameters(tmp_path):
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21)
    cmp = compare(dep, kin)
    write_comparison(tmp_path / "out", cmp)
    r = cmp.to_dict()
    assert r["pe"] == pytest.approx(189.0) and r["lambda"] == pytest.approx(0.21)
    assert r["rms"] <= 0.04 and r["max_abs"] < 0.15
    assert abs(r["theory_min"]["x_norm"] - r["data_min"]["x_norm"]) < 0.1
    for key, src in (("delta", "measured"), ("D", "measured"), ("L", "measured"), ("q", "measured"),
                     ("S_D", "measured"), ("c0", "default"), ("k", "measured")):
        assert r["inputs"][key]["source"] == src
    out = tmp_path / "out"
    table = pd.read_csv(out / "comparison.csv")
    assert list(table.columns)[:3] == ["x_norm", "c_measured", "c_theory"]
    saved = json.loads((out / "comparison.json").read_text())
    assert {"pe", "lambda", "rms", "max_abs", "theory_min", "data_min", "inputs"} <= set(saved)
    assert (out / "comparison.png").stat().st_size > 10_000


def test_compare_sources_and_overrides(tmp_path):
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21)
    r = compare(dep, kin, density_ratio=3.04).to_dict()
    assert r["inputs"]["S_D"]["source"] == "eq. 3.4"
    assert r["inputs"]["S_D"]["value"] == pytest.approx(0.081 * 0.003 * np.log(3.04))
    assert r["inputs"]["diameter"]["source"] == "measured"
    r = compare(dep, kin, sd=0.29e-3, depth=0.023, c0=0.5).to_dict()
    assert r["inputs"]["S_D"]["source"] == "given" and r["inputs"]["delta"]["source"] == "given"
    assert r["lambda"] == pytest.approx(0.29e-3 * L / 0.023 ** 2)
    assert r["inputs"]["c0"]["source"] == "given"


def test_px_frame_units(tmp_path):
    """Pe and Lambda are dimensionless: px,frame inputs give the same numbers;
    SI overrides need the JSON's px_size and fps to convert it first."""
    px, fps = 1e-4, 400.0
    D = 2 * Q * DELTA / (189.0 * L)
    sd = 0.21 * DELTA ** 2 / L
    base = {"units": "px,frame", "delta": DELTA / px, "L": L / px, "q": Q / px ** 2 / fps,
            "D": D / px ** 2 / fps, "S_D": sd / px}
    r = resolve_inputs(dict(base))
    assert r["pe"] == pytest.approx(189.0) and r["lambda"] == pytest.approx(0.21)
    assert r["units"] == "px,frame" and r["inputs"]["delta"]["unit"] == "px"
    with pytest.raises(InputError, match="--sd.*px,frame"):
        resolve_inputs(dict(base), sd=0.29e-3)
    r = resolve_inputs(dict(base, px_size=px, fps=fps), sd=0.29e-3)
    assert r["units"] == "m,s" and r["pe"] == pytest.approx(189.0)
    assert r["lambda"] == pytest.approx(0.29e-3 * L / DELTA ** 2)
    assert "converted" in r["conversion"]


def test_compare_bad_inputs(tmp_path, capsys):
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"units": "m,s", "delta": DELTA, "L": L, "D": D, "S_D": sd}))
    with pytest.raises(InputError, match="'q'.*--feed-rate"):
        compare(dep, bad)
    bad.write_text(json.dumps({"units": "furlongs", "delta": 1}))
    with pytest.raises(InputError, match="units"):
        load_kinematics(bad)
    nosd = tmp_path / "nosd.json"
    nosd.write_text(json.dumps({"units": "m,s", "delta": DELTA, "L": L, "q": Q, "D": D}))
    with pytest.raises(InputError, match="segregation length"):
        compare(dep, nosd)
    csv = tmp_path / "wrong.csv"
    csv.write_text("x,c\n0,1\n")
    rc = main(["compare", "--deposit", str(csv), "--kinematics", str(kin), "--out", str(tmp_path / "y")])
    err = capsys.readouterr().err
    assert rc == 2 and "x_norm" in err and err.count("\n") == 1
    assert not (tmp_path / "y").exists() or not any((tmp_path / "y").iterdir())


@pytest.mark.parametrize("pe, lam, seed", [(189.0, 0.21, 1), (189.0, 0.12, 2), (120.0, 0.5, 3)])
def test_fit_recovers_parameters(tmp_path, pe, lam, seed):
    dep, kin, D, sd = _case(tmp_path, pe, lam, sigma=0.03, seed=seed)
    d = pd.read_csv(dep)
    r = fit_deposit(d.x_norm, d.c_light, d.stderr)
    assert r["lambda"] == pytest.approx(lam, rel=0.15)
    assert r["pe"] == pytest.approx(pe, rel=0.30)
    assert r["lambda_ci"][0] < r["lambda"] < r["lambda_ci"][1]
    assert not r["poorly_constrained"], r["reasons"]


def test_fit_cli_with_fixed_pe_and_sd(tmp_path, capsys):
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21, seed=5)
    out = tmp_path / "fit"
    assert main(["fit", "--deposit", str(dep), "--pe", "189", "--kinematics", str(kin), "--out", str(out)]) == 0
    r = json.loads((out / "fit.json").read_text())
    assert {"lambda", "pe", "lambda_ci", "pe_ci"} <= set(r)
    assert r["pe"] == 189 and r["pe_ci"] is None and r["pe_source"] == "given"
    assert r["lambda"] == pytest.approx(0.21, rel=0.15)
    assert r["sd"] == pytest.approx(sd, rel=0.15) and r["sd_unit"] == "m"
    assert (out / "fit.png").stat().st_size > 10_000
    assert "Lambda =" in capsys.readouterr().out


def test_fit_flags_unconstrained_pe(tmp_path):
    """Almost no segregation: the deposit is flat, so Pe is not determined."""
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.004, sigma=0.03, seed=7)
    d = pd.read_csv(dep)
    r = fit_deposit(d.x_norm, d.c_light, d.stderr)
    assert r["poorly_constrained"] and any("Pe" in s or "Lambda" in s for s in r["reasons"])


def test_compare_uses_a_measured_profile_when_given(tmp_path):
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21, seed=4)
    k = json.loads(kin.read_text())
    z = np.linspace(-1.1, 0.0, 23)
    k["profile"] = {"z_over_delta": z.tolist(), "u_over_us": np.exp(2.3 * z).tolist()}
    kin2 = tmp_path / "kin_profile.json"
    kin2.write_text(json.dumps(k))
    a = compare(dep, kin)
    b = compare(dep, kin2)
    assert b.kinematics_model.startswith("measured profile")
    assert abs(a.rms - b.rms) < 2e-3      # e^{kz} samples reproduce the exponential model
    k["profile"] = {"z_over_delta": [0, 1], "u_over_us": [1, 1]}
    kin2.write_text(json.dumps(k))
    with pytest.raises(InputError, match="kin_profile.json: profile"):
        compare(dep, kin2)


def test_compare_and_fit_are_functions_of_data(tmp_path):
    """In memory: a deposit DataFrame and a kinematics dict (or an object with .summary, as
    heapseg.ptv.kinematics returns) give the numbers the files give; nothing is written."""
    from types import SimpleNamespace

    from heapseg import model

    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21, seed=6)
    before = sorted(p.name for p in tmp_path.iterdir())
    df = pd.read_csv(dep)
    summary = json.loads(kin.read_text())
    a = model.compare(df, SimpleNamespace(summary=summary))
    b = model.compare(dep, kin)
    assert a.pe == pytest.approx(189.0) and a.lam == pytest.approx(0.21)
    assert a.rms == b.rms and a.inputs["q"] == b.inputs["q"]
    assert {k: a.inputs["q"][k] for k in ("value", "unit", "source")} == {"value": Q, "unit": "m^2/s", "source": "measured"}
    assert list(a.table.columns[:3]) == ["x_norm", "c_measured", "c_theory"]
    assert a.solution.deposit_at(np.array([0.5]))[0] == pytest.approx(a.table.c_theory.iloc[np.argmin(abs(a.table.x_norm - 0.5))], abs=0.05)
    f = model.fit(df, kinematics=summary, pe=189.0)
    assert f.lam == pytest.approx(0.21, rel=0.15) and f.pe == 189.0
    assert f.sd == pytest.approx(sd, rel=0.15) and f.inputs["pe"]["source"] == "given"
    assert f.inputs["delta"]["value"] == DELTA
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    with pytest.raises(InputError, match="x_norm"):
        model.compare(df.rename(columns={"x_norm": "x"}), summary)
