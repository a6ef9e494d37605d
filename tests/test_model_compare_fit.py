"""heap-model compare / fit on deposits that ``model.solve`` did not draw (issue 17).

The deposits come from the independent reference solver of eq. 4.2
(``tests/reference/model_reference.py``, Richardson-extrapolated from 400 and 800 intervals,
error < 1e-4) sampled at the bin centres, with Gaussian noise of a known sigma (like the
imaging profile's per-column scatter) and the matching ``stderr`` column; the kinematics are
SI values giving exactly Pe and Lambda.  So a wrong model (D halved, a wrong shear, a k not
read from the kinematics) fails here: it is not compared with itself.

Bounds, and what they rest on:

* ``compare`` at the true parameters: with sigma = 0.01 on 50 bins the RMS residual is the
  noise, sqrt(chi2_0.999(50) / 50) sigma = 0.0132, plus the solver's own error against the
  reference (RMS 3-9e-4): bound 0.0135 (measured 0.0074-0.0106 over five draws of each of
  k = 2.3, 3.0).  A model with D halved is RMS 0.03 from the reference at Pe = 189.
* ``fit`` with sigma = 0.03: every estimate within 3.5 of its own reported standard errors
  of the truth (measured |z| <= 2.4 over 8 draws x 4 cases, both parameters), and those
  standard errors no larger than ~1.4x the measured ones (so the test cannot be passed by wide
  intervals); noiseless, Lambda within 1 % and Pe within 4 % (measured 0.05-0.23 % and
  0.7-1.9 % low: the fit's 96-cell model).  D halved in the model reads Pe / 2: z ~ -8.
"""

import json
import math
from functools import lru_cache

import numpy as np
import pandas as pd
import pytest

from heapseg.errors import InputError
from heapseg.model.cli import main
from heapseg.model.compare import compare, load_kinematics, resolve_inputs, write_comparison
from heapseg.model.fit import fit_deposit
from reference.model_reference import Profile, heap_reference, richardson

DELTA, L, Q = 0.024, 0.40, 0.0035
X_ORACLE = np.r_[0.0, np.geomspace(1e-3, 0.99, 400)]
NOISE_RMS_999 = math.sqrt(86.661 / 50)      # sqrt(chi2_0.999(50) / 50)

# a non-exponential profile (the oracle integrates it exactly; compare gets 21 samples)
BENT = Profile(f=lambda z: np.exp(2 * z) + 0.5 * (1 + z),
               P=lambda z: (np.exp(2 * z) - math.exp(-2)) / 2 + 0.25 * (1 + z) ** 2,
               df=lambda z: 2 * np.exp(2 * z) + 0.5 + 0 * z)


@lru_cache(maxsize=None)
def oracle_deposit(pe, lam, c0=0.5, k=2.3, bent=False):
    """The reference deposit on X_ORACLE (Richardson from 400 and 800 intervals)."""
    prof = BENT if bent else None
    a = heap_reference(pe, lam, c0, n=400, k=k, profile=prof, x_out=X_ORACLE)
    b = heap_reference(pe, lam, c0, n=800, k=k, profile=prof, x_out=X_ORACLE)
    dep, err = richardson(a.deposit, b.deposit)
    assert err[X_ORACLE > 0.02].max() < 1e-4
    return dep


def _case(tmp_path, pe, lam, sigma=0.03, nbins=50, seed=0, c0=0.5, k=2.3, bent=False, name="dep.csv"):
    """Deposit sampled from the reference solution at the bin centres, with Gaussian noise of
    ``sigma`` and the matching stderr column; plus SI kinematics giving exactly Pe, Lambda."""
    rng = np.random.default_rng(seed)
    x = (np.arange(nbins) + 0.5) / nbins
    c = np.interp(x, X_ORACLE, oracle_deposit(pe, lam, c0, k, bent))
    c = np.clip(c + sigma * rng.standard_normal(nbins), 0, 1)
    dep = tmp_path / name
    pd.DataFrame({"x_norm": x, "c_light": c, "stderr": np.full(nbins, sigma)}).to_csv(dep, index=False)
    D = 2 * Q * DELTA / (pe * L)
    sd = lam * DELTA ** 2 / L
    kin = tmp_path / "kinematics.json"
    kin.write_text(json.dumps({"units": "m,s", "delta": DELTA, "L": L, "q": Q, "D": D, "k": k,
                               "S_D": sd, "diameter": 0.003}))
    return dep, kin, D, sd


def _z(est, truth, rel_se):
    """Error of a log-parameter in units of its reported standard error."""
    return math.log(est / truth) / rel_se


@pytest.mark.parametrize("k", [2.3, 3.0])
def test_compare_with_true_parameters(tmp_path, k):
    """The theory at the true parameters leaves only the noise: RMS <= 0.0135 at sigma = 0.01
    (see the module docstring; measured 0.0080 / 0.0074 for these draws).  k = 3.0 is read
    from the kinematics (the theory with the default k = 2.3 is RMS 0.03 off)."""
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21, sigma=0.01, k=k)
    cmp = compare(dep, kin)
    write_comparison(tmp_path / "out", cmp)
    r = cmp.to_dict()
    assert r["pe"] == pytest.approx(189.0) and r["lambda"] == pytest.approx(0.21)
    assert r["rms"] <= NOISE_RMS_999 * 0.01 + 3.5e-4, r["rms"]
    assert r["max_abs"] < 4.5 * 0.01          # 50 normal draws: P(max > 4.5 sigma) ~ 3e-4
    # the dip: reference 0.664 (k 2.3) / 0.640 (k 3); the noisy data's smoothed minimum 0.59-0.67
    assert abs(r["theory_min"]["x_norm"] - r["data_min"]["x_norm"]) < 0.08
    for key, src in (("delta", "measured"), ("D", "measured"), ("L", "measured"), ("q", "measured"),
                     ("S_D", "measured"), ("c0", "default"), ("k", "measured")):
        assert r["inputs"][key]["source"] == src
    assert r["inputs"]["k"]["value"] == k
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
    assert r["inputs"]["S_D"]["value"] == pytest.approx(0.27e-3, abs=0.005e-3)   # the paper's glass-steel S_D
    assert r["inputs"]["diameter"]["source"] == "measured"
    r = compare(dep, kin, sd=0.29e-3, depth=0.023, c0=0.5).to_dict()
    assert r["inputs"]["S_D"]["source"] == "given" and r["inputs"]["delta"]["source"] == "given"
    assert r["lambda"] == pytest.approx(0.2193, abs=1e-4)      # 0.29 mm x 0.40 m / (23 mm)^2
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
    assert r["lambda"] == pytest.approx(0.2014, abs=1e-4)      # 0.29 mm x 0.40 m / (24 mm)^2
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


FIT_CASES = [(189.0, 0.21, 2.3, 1), (189.0, 0.12, 2.3, 2), (120.0, 0.5, 2.3, 3), (189.0, 0.21, 3.0, 4)]


@pytest.mark.parametrize("pe, lam, k, seed", FIT_CASES, ids=[f"Pe{p:g}-L{l:g}-k{k:g}" for p, l, k, _ in FIT_CASES])
def test_fit_recovers_parameters(tmp_path, pe, lam, k, seed):
    """``model.fit`` (k read from the kinematics) on the reference deposit: noiseless, Lambda
    within 1 % and Pe within 4 %; with sigma = 0.03, each within 3.5 reported standard errors,
    the standard errors no wider than measured x 1.4 (Lambda 0.011-0.037, Pe 0.081-0.115).
    Measured for these draws: |z| <= 1.16 (Lambda), <= 1.55 (Pe)."""
    from heapseg import model

    summary = {"units": "m,s", "delta": DELTA, "L": L, "q": Q, "k": k}
    dep, _, _, _ = _case(tmp_path, pe, lam, sigma=0.0, k=k)
    f = model.fit(pd.read_csv(dep).drop(columns="stderr"), kinematics=summary)
    assert f.inputs["k"]["value"] == k
    assert f.lam == pytest.approx(lam, rel=0.01) and f.pe == pytest.approx(pe, rel=0.04)
    dep, _, _, _ = _case(tmp_path, pe, lam, sigma=0.03, seed=seed, k=k)
    f = model.fit(pd.read_csv(dep), kinematics=summary)
    r = f.result
    assert abs(_z(f.lam, lam, r["lambda_rel_se"])) < 3.5, (f.lam, r["lambda_rel_se"])
    assert abs(_z(f.pe, pe, r["pe_rel_se"])) < 3.5, (f.pe, r["pe_rel_se"])
    assert r["lambda_rel_se"] < 0.05 and r["pe_rel_se"] < 0.16
    assert not f.poorly_constrained, r["reasons"]


def test_fit_cli_with_fixed_pe_and_sd(tmp_path, capsys):
    """Pe given: Lambda (and S_D = Lambda delta^2 / L against the S_D that made the deposit)
    within 3.5 standard errors (se 0.019 at sigma = 0.03; measured z = 0.36 for this draw)."""
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21, seed=5)
    out = tmp_path / "fit"
    assert main(["fit", "--deposit", str(dep), "--pe", "189", "--kinematics", str(kin), "--out", str(out)]) == 0
    r = json.loads((out / "fit.json").read_text())
    assert {"lambda", "pe", "lambda_ci", "pe_ci"} <= set(r)
    assert r["pe"] == 189 and r["pe_ci"] is None and r["pe_source"] == "given"
    assert r["lambda_rel_se"] < 0.03
    assert abs(_z(r["lambda"], 0.21, r["lambda_rel_se"])) < 3.5
    assert abs(_z(r["sd"], sd, r["lambda_rel_se"])) < 3.5 and r["sd_unit"] == "m"
    assert (out / "fit.png").stat().st_size > 10_000
    assert "Lambda =" in capsys.readouterr().out


def test_fit_flags_unconstrained_pe(tmp_path):
    """Almost no segregation: the deposit is flat, so Pe is not determined."""
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.004, sigma=0.03, seed=7)
    d = pd.read_csv(dep)
    r = fit_deposit(d.x_norm, d.c_light, d.stderr)
    assert r["poorly_constrained"] and any("Pe" in s or "Lambda" in s for s in r["reasons"])


def test_compare_uses_a_measured_profile_when_given(tmp_path):
    """Perturbed kinematics: the deposit is the reference solution for the non-exponential
    profile f = e^{2z} + (1 + z)/2; ``compare`` given 21 samples of it in the kinematics
    leaves only the noise (RMS <= 0.0135 + 1e-3 for the PCHIP interpolation; measured 0.0088-
    0.0098), while the best exponential (k = 2.24) misses it by RMS 0.06."""
    dep, kin, D, sd = _case(tmp_path, 189.0, 0.21, sigma=0.01, seed=4, bent=True)
    k = json.loads(kin.read_text())
    zs = np.linspace(-1.0, 0.0, 21)
    f = BENT.f(zs) / BENT.f(np.array(0.0))
    kexp = float(np.polyfit(zs, np.log(f), 1)[0])
    k["k"] = kexp
    kin.write_text(json.dumps(k))
    k["profile"] = {"z_over_delta": zs.tolist(), "u_over_us": f.tolist()}
    kin2 = tmp_path / "kin_profile.json"
    kin2.write_text(json.dumps(k))
    a = compare(dep, kin)
    b = compare(dep, kin2)
    assert b.kinematics_model.startswith("measured profile")
    assert b.rms <= NOISE_RMS_999 * 0.01 + 1.3e-3, b.rms
    assert a.rms > 0.04, a.rms
    # e^{kz} samples reproduce the exponential model
    k["profile"] = {"z_over_delta": zs.tolist(), "u_over_us": np.exp(kexp * zs).tolist()}
    kin2.write_text(json.dumps(k))
    assert abs(compare(dep, kin2).rms - a.rms) < 2e-3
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
    assert abs(_z(f.lam, 0.21, f.result["lambda_rel_se"])) < 3.5 and f.pe == 189.0
    assert f.result["lambda_rel_se"] < 0.03
    assert abs(_z(f.sd, sd, f.result["lambda_rel_se"])) < 3.5 and f.inputs["pe"]["source"] == "given"
    assert f.inputs["delta"]["value"] == DELTA
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    with pytest.raises(InputError, match="x_norm"):
        model.compare(df.rename(columns={"x_norm": "x"}), summary)
