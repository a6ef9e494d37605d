"""``heap-model compare``: a measured deposit profile against the model's prediction.

:func:`compare` is a function of data (a deposit DataFrame, a kinematics summary) returning
a :class:`Comparison`; :func:`write_comparison` writes it (the CLI's files).  As files the
inputs are the deposit CSV (``x_norm,c_light[,stderr]``, from
``heap-imaging profile``) and the kinematics JSON (from ``heap-ptv track``:
``units``, ``delta``, ``D``, ``L``, ``q`` and optionally ``k``, ``diameter``,
``S_D``).  Every input of the prediction is recorded with its source:

* ``"measured"`` -- read from the kinematics JSON;
* ``"given"`` -- a command-line override (SI units: m, m^2/s);
* ``"eq. 3.4"`` -- S_D = 0.081 d ln R_D from --density-ratio (and d);
* ``"default"`` -- c0 = 0.5, k = 2.3.

S_D precedence: --sd; then the species measurement ``S_D`` in the JSON when its 95 %
interval ``S_D_ci`` excludes zero; then eq. 3.4 when --density-ratio is given; then the
measurement as it is (its ``method`` says it is not significant).

Units: Pe = 2 q delta/(D L) and Lambda = S_D L/delta^2 are dimensionless, so
the JSON's own units (``"m,s"`` or ``"px,frame"``) give the right numbers as
long as every input is in them.  SI overrides are only combined with a
``"px,frame"`` JSON after converting the JSON to SI with its ``px_size``
(m/px) and ``fps`` (1/s); without those, mixing is refused.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from heapseg.errors import (
    HeapsegWarning,
    InputError,
    check_fraction,
    check_positive,
    require_file,
)
from heapseg.io import deposit_axes, output_dir, save_figure, write_json

from .params import C_SEGREGATION, lambda_, peclet, segregation_length
from .solver import solve
from .velocity import exponential, measured

__all__ = ["load_deposit", "load_kinematics", "resolve_inputs", "compare", "Comparison", "write_comparison",
           "deposit_table", "kinematics_dict"]


# --- file readers ----------------------------------------------------------------

def load_deposit(path) -> pd.DataFrame:
    """Read a deposit profile CSV with columns ``x_norm, c_light[, stderr]``, checked.

    Rows whose x_norm or c_light is missing, text or infinite are dropped with a
    warning that counts them (an error when fewer than 3 rows or under half the
    table remain).  c_light must be a light fraction: values outside [0, 1] by
    more than the measurement noise (0.05) are an error (a table in percent is
    named as such).  A stderr column with gaps is ignored with a warning; a
    stderr <= 0 is an error.
    """
    noise = 0.05
    p = require_file(path, "deposit file")
    try:
        df = pd.read_csv(p)
    except Exception as exc:  # noqa: BLE001 -- any parse failure is the user's file
        raise InputError(f"cannot read deposit file {p}: {' '.join(str(exc).split())}") from None
    for col in ("x_norm", "c_light"):
        if col not in df.columns:
            raise InputError(f"deposit file {p} has no column {col!r} (columns: {', '.join(map(str, df.columns))})")
    keep = ["x_norm", "c_light"] + (["stderr"] if "stderr" in df.columns else [])
    n_all = len(df)
    df = df[keep].apply(pd.to_numeric, errors="coerce").replace([np.inf, -np.inf], np.nan)
    bad = df[["x_norm", "c_light"]].isna().any(axis=1).to_numpy()
    if bad.any():
        lines = [int(i) + 2 for i in np.nonzero(bad)[0]]          # file lines (header is line 1)
        shown = ", ".join(map(str, lines[:5])) + (", ..." if len(lines) > 5 else "")
        what = (f"{int(bad.sum())} of {n_all} rows have a missing, non-numeric or infinite x_norm or c_light "
                f"(lines {shown})")
        if n_all - int(bad.sum()) < max(3, 0.5 * n_all):
            raise InputError(f"deposit file {p}: {what}; too few rows remain")
        warnings.warn(f"deposit file {p}: dropped {what}", HeapsegWarning, stacklevel=2)
        df = df[~bad]
    if len(df) < 3:
        raise InputError(f"deposit file {p}: need at least 3 rows with finite x_norm and c_light")
    if (df.x_norm < -1e-9).any() or (df.x_norm > 1 + 1e-9).any():
        raise InputError(f"deposit file {p}: x_norm must lie in [0, 1]")
    c = df["c_light"]
    if (c < -noise).any() or (c > 1 + noise).any():
        j = int(np.argmax(np.abs(c.to_numpy() - 0.5)))
        if c.min() >= -noise and c.max() <= 100 + noise and (c > 1 + noise).mean() > 0.5:
            raise InputError(f"deposit file {p}: c_light goes up to {c.max():.4g}: it looks like a percentage; give "
                             f"light fractions in [0, 1]")
        raise InputError(f"deposit file {p}: c_light = {c.iloc[j]:.4g} at x_norm = {df.x_norm.iloc[j]:.4g} is not a "
                         f"light fraction (values must lie in [0, 1], within {noise:g} for noise)")
    if "stderr" in df.columns:
        s = df["stderr"]
        if s.isna().all():
            df = df.drop(columns="stderr")
        elif (s.dropna() <= 0).any():
            raise InputError(f"deposit file {p}: stderr must be > 0 where given")
        elif s.isna().any():
            warnings.warn(f"deposit file {p}: stderr is missing in {int(s.isna().sum())} of {len(s)} rows; the "
                          f"stderr column is ignored (unweighted)", HeapsegWarning, stacklevel=2)
            df = df.drop(columns="stderr")
    return df.sort_values("x_norm").reset_index(drop=True)


def load_kinematics(path) -> dict:
    """Read a kinematics JSON (``heap-ptv track`` output or hand-written)."""
    p = require_file(path, "kinematics file")
    try:
        kin = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"kinematics file {p} is not JSON: {exc}") from None
    if not isinstance(kin, dict):
        raise InputError(f"kinematics file {p} must hold a JSON object")
    units = kin.get("units")
    if units not in ("m,s", "px,frame"):
        raise InputError(f"kinematics file {p}: 'units' must be \"m,s\" or \"px,frame\", got {units!r}")
    kin["_path"] = str(p)
    return kin


def _num(kin, key):
    v = kin.get(key)
    if v is None:
        return None
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# --- inputs with sources --------------------------------------------------------------

def px_scale(kin: dict, key: str) -> float:
    """Factor converting ``kin[key]`` from px,frame to SI with the JSON's px_size and fps."""
    a, b = _SI_SCALE[key]
    return (_num(kin, "px_size") or 1.0) ** a * (_num(kin, "fps") or 1.0) ** b


def _interval(ci, scale: float = 1.0):
    """``[lo, hi]`` as two finite floats (times ``scale``), else None."""
    try:
        lo, hi = (float(v) * scale for v in ci)
    except (TypeError, ValueError):
        return None
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) and lo <= hi else None


def _bounds_text(ci, length) -> str:
    """``[lo, hi]`` with a bound beyond +-``length`` (the layer length L: no S_D is that long)
    written as unbounded rather than as a number."""
    lim = abs(length) if length else math.inf
    return "[" + ", ".join(f"{b:.3g}" if abs(b) < lim else ("-inf" if b < 0 else "+inf") + " (unbounded)"
                           for b in ci) + "]"


_SI_SCALE = {  # power of (px_size, fps) converting px,frame -> m,s
    "delta": (1, 0), "L": (1, 0), "q": (2, 1), "D": (2, 1), "S_D": (1, 0), "diameter": (1, 0),
}


def _sd_input(inputs: dict, vals: dict, overrides: dict, kin: dict, density_ratio, unit_of: dict, path: str,
              note) -> None:
    """``inputs["S_D"]`` (and the inputs it came from): ``--sd``, else the species measurement
    when its 95 % interval excludes zero, else eq. 3.4 from ``--density-ratio``, else the
    measurement as it is (not significant: said so)."""
    sd_ci = _interval(kin.get("S_D_ci"), px_scale(kin, "S_D") if note else 1.0)
    sd_meas = vals["S_D"] if vals["S_D"] is not None and vals["S_D"] > 0 else None
    significant = sd_meas is not None and sd_ci is not None and (sd_ci[0] > 0 or sd_ci[1] < 0)
    if overrides["S_D"] is not None:
        inputs["S_D"] = {"value": overrides["S_D"], "unit": unit_of["S_D"], "source": "given"}
    elif significant:
        inputs["S_D"] = {"value": sd_meas, "unit": unit_of["S_D"], "source": "measured",
                         "method": "species segregation velocity (eq. 3.3), 95 % interval excludes zero",
                         "ci": list(sd_ci)}
    elif density_ratio is not None:
        r = check_positive(density_ratio, "--density-ratio")
        if overrides["diameter"] is not None:
            d, dsrc = overrides["diameter"], "given"
        elif vals["diameter"] is not None and vals["diameter"] > 0:
            d, dsrc = vals["diameter"], "measured"
        else:
            raise InputError(f"--density-ratio needs --diameter ({path} has no 'diameter')")
        inputs["density_ratio"] = {"value": r, "unit": "", "source": "given"}
        inputs["diameter"] = {"value": d, "unit": unit_of["diameter"], "source": dsrc}
        inputs["S_D"] = {"value": segregation_length(d, r), "unit": unit_of["S_D"], "source": "eq. 3.4",
                         "C": C_SEGREGATION}
        if sd_meas is not None:
            inputs["S_D"]["method"] = ("S_D = C d ln R_D: the measured S_D "
                                       + ("has no interval" if sd_ci is None else
                                          f"is not significant (95 % interval {_bounds_text(sd_ci, vals['L'])} "
                                          "holds zero)"))
            inputs["S_D_measured"] = {"value": sd_meas, "unit": unit_of["S_D"], "source": "measured",
                                      "method": "not used", "ci": None if sd_ci is None else list(sd_ci)}
    elif sd_meas is not None:
        inputs["S_D"] = {"value": sd_meas, "unit": unit_of["S_D"], "source": "measured",
                         "method": "species segregation velocity (eq. 3.3), " +
                                   ("no interval" if sd_ci is None else "95 % interval holds zero: not significant"),
                         "ci": None if sd_ci is None else list(sd_ci)}
    else:
        raise InputError(f"no segregation length: give --sd, or --density-ratio (with --diameter), "
                         f"or a kinematics file with S_D ({path} has none)")


def resolve_inputs(kin: dict, *, density_ratio=None, diameter=None, sd=None, diffusivity=None,
                   depth=None, length=None, feed_rate=None, c0=None, k=None) -> dict:
    """Combine the kinematics JSON and overrides into Pe, Lambda and their sources.

    Returns a dict with ``pe``, ``lambda``, ``units`` and ``inputs`` (each
    ``{"value", "unit", "source"}``).
    """
    path = kin.get("_path", "kinematics")
    units = kin["units"]
    overrides = {"delta": depth, "D": diffusivity, "L": length, "q": feed_rate, "S_D": sd, "diameter": diameter}
    names = {"delta": "--depth", "D": "--diffusivity", "L": "--length", "q": "--feed-rate",
             "S_D": "--sd", "diameter": "--diameter"}
    for key, v in overrides.items():
        if v is not None:
            overrides[key] = check_positive(v, names[key])
    vals = {key: _num(kin, key) for key in _SI_SCALE}
    # q is the feed rate, q = v_r' L (§2a): from the measured rise when it is not given;
    # the flux integral u dz of the layer (kinematics "q") is the cross-check
    rise = _num(kin, "rise_velocity")
    q_integral = vals["q"]
    vals["q"] = rise * vals["L"] if rise is not None and rise > 0 and vals["L"] else q_integral
    q_src = "v_r' L (measured rise)" if rise is not None and rise > 0 and vals["L"] else "integral u dz"
    si_override = any(v is not None for v in overrides.values())
    note = None
    if units == "px,frame" and si_override:
        px, fps = _num(kin, "px_size"), _num(kin, "fps")
        if not px or not fps:
            given = ", ".join(names[kk] for kk, v in overrides.items() if v is not None)
            raise InputError(f"{given} (SI) cannot be combined with {path} in px,frame units: it has no "
                             "px_size and fps to convert it; give the kinematics in m,s or drop the override")
        for key, (a, b) in _SI_SCALE.items():
            if vals[key] is not None:
                vals[key] *= px ** a * fps ** b
        if q_integral is not None:
            q_integral *= px ** 2 * fps
        units = "m,s"
        note = f"kinematics converted from px,frame to SI with px_size={px} m/px, fps={fps} 1/s"
    lu, tu = ("m", "s") if units == "m,s" else ("px", "frame")
    unit_of = {"delta": lu, "L": lu, "S_D": lu, "diameter": lu, "q": f"{lu}^2/{tu}", "D": f"{lu}^2/{tu}"}
    inputs = {}
    for key in ("delta", "D", "L", "q"):
        if overrides[key] is not None:
            inputs[key] = {"value": overrides[key], "unit": unit_of[key], "source": "given"}
        elif vals[key] is not None and vals[key] > 0:
            inputs[key] = {"value": vals[key], "unit": unit_of[key], "source": "measured"}
            if key == "q":
                inputs[key]["method"] = q_src
        else:
            raise InputError(f"{path} has no valid {key!r}; give {names[key]}")
    q_warning = None
    if q_integral is not None and q_integral > 0:
        inputs["q_integral"] = {"value": q_integral, "unit": unit_of["q"], "source": "measured",
                                "method": "integral u dz (cross-check)"}
        rel = inputs["q"]["value"] / q_integral - 1.0
        if abs(rel) > 0.10:
            q_warning = (f"q used ({inputs['q'].get('method', inputs['q']['source'])}) = {inputs['q']['value']:.4g} differs from the "
                         f"layer's flux integral u dz = {q_integral:.4g} by {rel:+.0%} (> 10 %)")
    _sd_input(inputs, vals, overrides, kin, density_ratio, unit_of, path, note)
    if c0 is None:
        inputs["c0"] = {"value": 0.5, "unit": "", "source": "default"}
    else:
        inputs["c0"] = {"value": check_fraction(c0, "--c0"), "unit": "", "source": "given"}
    kk = _num(kin, "k")
    if k is not None:
        inputs["k"] = {"value": check_positive(k, "--k"), "unit": "", "source": "given"}
    elif kk is not None and kk > 0:
        inputs["k"] = {"value": kk, "unit": "", "source": "measured"}
    else:
        inputs["k"] = {"value": 2.3, "unit": "", "source": "default"}
    v = {key: inputs[key]["value"] for key in inputs}
    pe = peclet(v["q"], v["delta"], v["D"], v["L"])
    lam = lambda_(v["S_D"], v["L"], v["delta"])
    out = {"pe": pe, "lambda": lam, "units": units, "inputs": inputs,
           "units_note": "Pe = 2 q delta/(D L) and Lambda = S_D L/delta^2 are dimensionless; "
                         "all inputs are in the units listed"}
    if note:
        out["conversion"] = note
    if q_warning:
        out["q_warning"] = q_warning
        warnings.warn(q_warning, HeapsegWarning, stacklevel=2)
    return out


# --- comparison -------------------------------------------------------------------------

def _kinematics_model(kin: dict, k_input: dict):
    """Measured profile when the JSON has ``profile: {z_over_delta, u_over_us}``,
    else the exponential profile (eq. 3.1) with k."""
    prof = kin.get("profile")
    if isinstance(prof, dict) and "z_over_delta" in prof and "u_over_us" in prof:
        try:
            km = measured(prof["z_over_delta"], prof["u_over_us"])
        except InputError as exc:
            raise InputError(f"{kin.get('_path', 'kinematics')}: profile: {exc}") from None
        return f"measured profile u/u_s(z/delta), {km.params['n_samples']} samples (monotone PCHIP)", km
    return f"exponential (eq. 3.1), k = {k_input['value']:.4g} ({k_input['source']})", exponential(k_input["value"])


def _smoothed_argmin(x, c, width=5):
    """Position of the minimum of a running mean of ``width`` points (noise-robust)."""
    c = np.asarray(c, float)
    if c.size >= width:
        ker = np.ones(width) / width
        cs = np.convolve(np.pad(c, width // 2, mode="edge"), ker, mode="valid")
    else:
        cs = c
    i = int(np.argmin(cs))
    return float(x[i]), float(cs[i])


def deposit_table(deposit) -> pd.DataFrame:
    """A deposit profile: a path (read by :func:`load_deposit`) or a DataFrame with
    ``x_norm, c_light[, stderr]`` (checked the same way)."""
    if not isinstance(deposit, pd.DataFrame):
        return load_deposit(deposit)
    for col in ("x_norm", "c_light"):
        if col not in deposit.columns:
            raise InputError(f"deposit has no column {col!r} (columns: {', '.join(map(str, deposit.columns))})")
    keep = ["x_norm", "c_light"] + (["stderr"] if "stderr" in deposit.columns else [])
    df = deposit[keep].apply(pd.to_numeric, errors="coerce").dropna(subset=["x_norm", "c_light"])
    if len(df) < 3:
        raise InputError("deposit: need at least 3 rows with finite x_norm and c_light")
    if (df.x_norm < -1e-9).any() or (df.x_norm > 1 + 1e-9).any():
        raise InputError("deposit: x_norm must lie in [0, 1]")
    if "stderr" in df.columns:
        if df["stderr"].isna().all():
            df = df.drop(columns="stderr")
        elif (df["stderr"].dropna() <= 0).any():
            raise InputError("deposit: stderr must be > 0 where given")
    return df.sort_values("x_norm").reset_index(drop=True)


def _source(deposit) -> str:
    """Where a deposit came from: its path, or a DataFrame's ``attrs["source"]``."""
    if isinstance(deposit, pd.DataFrame):
        return str(deposit.attrs.get("source", "DataFrame"))
    return str(deposit)


def kinematics_dict(kinematics) -> dict:
    """Kinematics as the dict of ``kinematics.json``: a path (:func:`load_kinematics`), a
    mapping, or an object with a ``summary`` mapping (``heapseg.ptv.Kinematics``)."""
    if isinstance(kinematics, (str, Path)):
        return load_kinematics(kinematics)
    summary = getattr(kinematics, "summary", kinematics)
    if not isinstance(summary, dict):
        raise InputError("kinematics must be a kinematics.json path, a dict or a Kinematics with .summary")
    kin = dict(summary)
    if kin.get("units") not in ("m,s", "px,frame"):
        raise InputError(f"kinematics: 'units' must be \"m,s\" or \"px,frame\", got {kin.get('units')!r}")
    kin.setdefault("_path", "kinematics")
    return kin


@dataclass(frozen=True)
class Comparison:
    """A measured deposit against the model built from the kinematics (paper Fig. 10).

    Attributes
    ----------
    pe, lam, c0 : float
        The Péclet number, Λ and the feed's light fraction the prediction used.
    rms, max_abs, bias : float
        Root-mean-square, largest and mean difference of the deposit from the theory.
    n_points : int
        Deposit points compared.
    theory_min, data_min : dict
        Where the theory's and the data's light fraction is least.
    units : str
        Units of the inputs.
    inputs : dict
        Every input of the prediction with its value, unit and source (``measured``,
        ``given``, ``eq. 3.4``, ``default``).
    kinematics_model : str
        The velocity profile used (``exponential``, ``measured``).
    table : DataFrame
        The deposit at the measured x with the theory beside it.
    solution : Solution
        The model's solution.
    deposit : DataFrame
        The measured deposit.
    deposit_source, kinematics_source : str
        Where the deposit and the kinematics came from.
    conversion : str, optional
        How lengths were converted, when they were.
    units_note : str
        A note on units shown with the results.
    """

    pe: float
    lam: float
    c0: float
    rms: float
    max_abs: float
    bias: float
    n_points: int
    theory_min: dict
    data_min: dict
    units: str
    inputs: dict
    kinematics_model: str
    table: pd.DataFrame = field(repr=False)
    solution: object = field(repr=False)
    deposit: pd.DataFrame = field(repr=False)
    deposit_source: str = "DataFrame"
    kinematics_source: str = "kinematics"
    conversion: str | None = None
    units_note: str = ""

    def to_dict(self) -> dict:
        """The numbers as ``comparison.json`` holds them."""
        d = {"pe": self.pe, "lambda": self.lam, "c0": self.c0, "rms": self.rms, "max_abs": self.max_abs,
             "bias": self.bias, "n_points": self.n_points, "theory_min": self.theory_min,
             "data_min": self.data_min, "units": self.units, "units_note": self.units_note,
             "inputs": self.inputs, "deposit_file": self.deposit_source,
             "kinematics_file": self.kinematics_source, "kinematics_model": self.kinematics_model}
        if self.conversion:
            d["conversion"] = self.conversion
        return d

    def figure(self, ax=None):
        """Deposit against theory (paper Fig. 10, right column).

        Parameters
        ----------
        ax : matplotlib.axes.Axes, optional
            Where to draw (see :func:`comparison_figure`); default a new figure.

        Returns
        -------
        matplotlib.figure.Figure
            The figure drawn on.
        """
        return comparison_figure(self.solution, self.deposit, self.to_dict(), ax=ax).figure


def compare(deposit, kinematics, **overrides) -> Comparison:
    """The model's deposit from the measured kinematics against a measured deposit.

    Parameters
    ----------
    deposit : DataFrame or path
        ``x_norm, c_light[, stderr]`` (``heap-imaging profile``'s ``deposit.csv``).
    kinematics : Kinematics, dict or path
        ``heapseg.ptv.kinematics(...)``, its ``summary`` or ``kinematics.json``.
    **overrides
        Of :func:`resolve_inputs`: ``density_ratio, diameter, sd, diffusivity, depth,
        length, feed_rate, c0, k``.

    Returns
    -------
    Comparison
    """
    dep = deposit_table(deposit)
    kin = kinematics_dict(kinematics)
    from heapseg.sanity import gross_errors  # magnitudes checked as the TOML's are (a unit slip)

    errs = gross_errors(kin, kin.get("_path", "kinematics"))
    if errs:
        raise InputError(errs[0])
    res = resolve_inputs(kin, **overrides)
    pe, lam = res["pe"], res["lambda"]
    if lam < 0:
        raise InputError("Lambda < 0: density_ratio must be >= 1 (heavy / light)")
    c0 = res["inputs"]["c0"]["value"]
    kinematics_model, kmodel = _kinematics_model(kin, res["inputs"]["k"])
    sol = solve(pe, lam, c0=c0, kinematics=kmodel)
    x = dep.x_norm.to_numpy()
    cm = dep.c_light.to_numpy()
    ct = sol.deposit_at(x)
    diff = cm - ct
    it = int(np.argmin(sol.deposit))
    xd, cd = _smoothed_argmin(x, cm)
    table = pd.DataFrame({"x_norm": x, "c_measured": cm, "c_theory": ct})
    if "stderr" in dep.columns:
        table["stderr"] = dep["stderr"].to_numpy()
    return Comparison(
        pe=pe, lam=lam, c0=c0, rms=float(np.sqrt(np.mean(diff ** 2))), max_abs=float(np.max(np.abs(diff))),
        bias=float(np.mean(diff)), n_points=int(x.size),
        theory_min={"x_norm": float(sol.x[it]), "c_light": float(sol.deposit[it])},
        data_min={"x_norm": xd, "c_light": cd, "method": "minimum of a 5-point running mean"},
        units=res["units"], inputs=res["inputs"], kinematics_model=kinematics_model, table=table,
        solution=sol, deposit=dep,
        deposit_source=_source(deposit),
        kinematics_source=str(kin.get("_path", "kinematics")),
        conversion=res.get("conversion"), units_note=res["units_note"])


def write_comparison(out, cmp: Comparison) -> None:
    """``comparison.csv``, ``comparison.json`` and ``comparison.png`` into ``out``, atomically.

    Parameters
    ----------
    out : str or Path
        Output folder (created if needed).
    cmp : Comparison
        What :func:`compare` returned.
    """
    with output_dir(out) as tmp:
        cmp.table.to_csv(tmp / "comparison.csv", index=False)
        write_json(tmp / "comparison.json", cmp.to_dict())
        save_figure(cmp.figure(), tmp / "comparison.png", tight=False)  # (margins fixed below: drawn once)


def _inputs_text(result) -> str:
    inp = result["inputs"]
    lines = []
    for key, label in (("delta", r"$\delta$"), ("D", "D"), ("L", "L"), ("q", "q"), ("S_D", "$S_D$")):
        e = inp[key]
        lines.append(f"{label} = {e['value']:.3g} {e['unit']} ({e['source']})")
    lines.append(f"k = {inp['k']['value']:.3g} ({inp['k']['source']}), $c_0$ = {inp['c0']['value']:.2g}")
    lines.append(f"Pe = {result['pe']:.3g}, $\\Lambda$ = {result['lambda']:.3g}")
    lines.append(f"RMS = {result['rms']:.3f}, max = {result['max_abs']:.3f}")
    return "\n".join(lines)


def comparison_figure(sol, dep, result, ax=None):
    """Deposit profile against theory (paper Fig. 10, right column).

    Parameters
    ----------
    sol : Solution
        The model's solution (its deposit is the theory line).
    dep : DataFrame
        The measured deposit, ``x_norm, c_light[, stderr]``.
    result : dict
        :meth:`Comparison.to_dict` (the inputs box and the theory's minimum).
    ax : matplotlib.axes.Axes, optional
        Where to draw; default the axes of a new 6.4 x 4.2 in figure drawn by Agg
        alone (no pyplot), with margins fixed so that it is saved without a tight bbox.

    Returns
    -------
    matplotlib.axes.Axes
        ``ax``, or the new axes (``.figure`` is its figure).
    """
    ax = deposit_axes(ax)
    x = dep.x_norm.to_numpy()
    if "stderr" in dep.columns:
        ax.errorbar(x, dep.c_light, yerr=dep["stderr"].fillna(0), fmt="o", ms=3.5, color="tab:blue",
                    ecolor="tab:blue", elinewidth=0.8, capsize=0, label="experiment")
    else:
        ax.plot(x, dep.c_light, "o", ms=3.5, color="tab:blue", label="experiment")
    ax.plot(sol.x, sol.deposit, "k-", lw=1.8, label="theory")
    ax.axvline(result["theory_min"]["x_norm"], color="k", ls="--", lw=0.8, label="theory's minimum")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel(r"$x/L$")
    ax.set_ylabel(r"light concentration $c_l(x/L, z/\delta=-1)$")
    ax.legend(loc="lower left", frameon=False)
    ax.text(0.02, 0.97, _inputs_text(result), transform=ax.transAxes, ha="left", va="top", fontsize=7.5,
            bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
    ax.grid(alpha=0.3)
    return ax
