"""The fit and comparison never crash on a real deposit: a strongly segregated deposit fits
or names the parameter it cannot determine (with the bound it reached); degenerate inputs are one-line
refusals.  Property-based: random tables and TOMLs give a clean one-line error or finite results."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from heapseg.errors import InputError
from heapseg.model.cli import main as model_main

X10 = (np.arange(10) + 0.5) / 10
STRONG = np.array([0.003, 0.01, 0.02, 0.05, 0.15, 0.4, 0.7, 0.9, 0.97, 0.99])   # glass-steel, low feed
SE = np.linspace(0.02, 0.07, 10)


def _one_line(capfd, rc, code, *fragments):
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == code, err
    assert "Traceback" not in err and "internal error" not in err and "RuntimeWarning" not in err, err
    if fragments:
        hit = [ln for ln in lines if all(f in ln for f in fragments)]
        assert len(hit) == 1, err
    return lines


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    d = tmp_path_factory.mktemp("fit")
    put = lambda name, **cols: pd.DataFrame(cols).to_csv(d / name, index=False)  # noqa: E731
    put("strong.csv", x_norm=X10, c_light=STRONG, stderr=SE)
    put("ones.csv", x_norm=X10, c_light=np.ones(10), stderr=SE)
    put("same_x.csv", x_norm=np.full(10, 0.5), c_light=STRONG, stderr=SE)
    put("huge_se.csv", x_norm=X10, c_light=STRONG, stderr=SE * 1e6)
    return d


# expected outcome per case: (exit status, fragments of the one stderr line; () = no line required)
@pytest.mark.parametrize("name, extra, code, fragments", [
    ("strong.csv", (), 0, ()),                                             # fits (maybe with a warning)
    ("strong.csv", ("--c0", "1"), 2, ("--c0 = 1", "does not segregate")),
    ("strong.csv", ("--c0", "0"), 2, ("--c0 = 0", "does not segregate")),
    ("same_x.csv", (), 2, ("only 1 distinct value",)),
    ("huge_se.csv", (), 0, ("warning: poorly constrained", "not determined", "search bound")),
    ("ones.csv", (), 0, ("warning: poorly constrained", "not determined", "bound")),
])
def test_fit_never_overflows(tables, tmp_path, capfd, name, extra, code, fragments):
    out = tmp_path / "out"
    rc = model_main(["fit", "--deposit", str(tables / name), "--out", str(out), *extra])
    lines = _one_line(capfd, rc, code, *fragments)
    if code == 2:
        assert len(lines) == 1 and not out.exists()
        return
    r = json.loads((out / "fit.json").read_text())
    assert all(math.isfinite(v) for v in (r["lambda"], r["pe"], *r["lambda_ci"], *r["pe_ci"]))
    assert r["bounds"]["lambda"][0] <= r["lambda_ci"][0] <= r["lambda"] <= r["lambda_ci"][1] <= r["bounds"]["lambda"][1]
    assert bool(r["unconstrained"]) == any("not determined" in s for s in r["reasons"])
    if r["poorly_constrained"]:
        assert any(ln.startswith("heap-model: warning: poorly constrained") for ln in lines)


# --- property-based ----------------------------------------------------------------------------

FAST = settings(max_examples=50, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
fractions = st.one_of(st.floats(min_value=-0.2, max_value=1.2), st.just(float("nan")))


@st.composite
def deposit_tables(draw):
    n = draw(st.integers(0, 14))
    x = draw(st.lists(st.one_of(st.floats(-0.1, 1.1), floats, st.just(0.5)), min_size=n, max_size=n))
    c = draw(st.lists(st.one_of(fractions, floats, st.sampled_from([0.0, 1.0, 1e-300])), min_size=n, max_size=n))
    cols = {"x_norm": x, "c_light": c}
    if draw(st.booleans()):
        cols["stderr"] = draw(st.lists(st.one_of(st.floats(1e-12, 1e12), floats), min_size=n, max_size=n))
    return pd.DataFrame(cols)


def _clean_or_finite(fn):
    try:
        out = fn()
    except InputError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg.strip() and "Traceback" not in msg
        return None
    return out


@FAST
@given(dep=deposit_tables(), c0=st.one_of(st.none(), fractions))
def test_fit_gives_a_clean_error_or_finite_numbers(dep, c0):
    import warnings

    from heapseg.model.compare import deposit_table
    from heapseg.model.fit import fit_deposit

    def run():
        d = deposit_table(dep)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)     # no numpy chatter either
            return fit_deposit(d.x_norm, d.c_light, d["stderr"] if "stderr" in d else None,
                               c0=0.5 if c0 is None else c0, nz=24, nx=20)

    r = _clean_or_finite(run)
    if r is not None:
        assert all(math.isfinite(v) for v in (r["lambda"], r["pe"], *r["lambda_ci"], *r["pe_ci"], r["chi2_red"]))


kin_values = st.one_of(st.floats(1e-12, 1e6), floats, st.none(), st.text(max_size=3))


@FAST
@given(dep=deposit_tables(), kin=st.fixed_dictionaries(
    {"units": st.sampled_from(["m,s", "px,frame", "mm", None])},
    optional={k: kin_values for k in ("delta", "L", "q", "D", "S_D", "k", "rise_velocity", "diameter",
                                      "px_size", "fps")}))
def test_compare_gives_a_clean_error_or_finite_numbers(dep, kin):
    import warnings

    from heapseg.model.compare import compare

    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")               # (a q cross-check warning is a result)
            return compare(dep, kin)

    cmp = _clean_or_finite(run)
    if cmp is not None:
        assert all(math.isfinite(v) for v in (cmp.pe, cmp.lam, cmp.rms, cmp.max_abs, cmp.bias))


TOML_KEYS = {
    "camera": {"px_size": st.floats(allow_nan=False), "fps": st.one_of(st.floats(allow_nan=False), st.integers())},
    "particles": {"diameter": st.floats(allow_nan=False), "density_light": st.floats(allow_nan=False),
                  "density_heavy": st.floats(allow_nan=False), "c0": st.floats(-1, 2),
                  "size_spread": st.floats(-1, 2)},
    "flow": {"feed_rate": st.one_of(st.floats(allow_nan=False), st.text(max_size=4))},
}


def _toml_value(v):
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float) and not math.isfinite(v):
        return "inf" if v > 0 else "-inf"
    return repr(v)


@FAST
@given(data=st.data())
def test_load_experiment_gives_a_clean_error_or_finite_numbers(tmp_path_factory, data):
    from heapseg.experiment import load_experiment

    lines = []
    for sec, keys in TOML_KEYS.items():
        if data.draw(st.booleans(), label=f"has {sec}"):
            lines.append(f"[{sec}]")
            for key, strat in keys.items():
                if data.draw(st.booleans(), label=f"has {sec}.{key}"):
                    lines.append(f"{key} = {_toml_value(data.draw(strat, label=key))}")
    lines += ["[deposit]", 'image = "d.png"', 'heavy_ref = "h.png"', 'light_ref = "l.png"',
              f"surface = [{', '.join(_toml_value(v) for v in data.draw(st.lists(st.floats(-1e3, 1e4), min_size=4, max_size=4), label='surface'))}]",
              f"below = {_toml_value(data.draw(st.floats(allow_nan=False), label='below'))}", "height = 120.0"]
    if data.draw(st.booleans(), label="junk"):
        lines.append(data.draw(st.text(max_size=20), label="junk line"))
    p = tmp_path_factory.mktemp("toml") / "e.toml"
    p.write_text("\n".join(lines) + "\n")
    exp = _clean_or_finite(lambda: load_experiment(p, check_files=False))
    if exp is not None:
        for v in (exp.px_size, exp.fps, exp.diameter, exp.c0, exp.feed_rate):
            assert v is None or math.isfinite(v)
        assert 0 < exp.c0 < 1
