"""A short human-readable report of one experiment run (Markdown and HTML).

It only reads what the steps wrote (JSON summaries and PNG figures) and lays
them out; every number shown comes from those files.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

from .io import atomic_path

__all__ = ["write_report"]

FIGURES = [
    ("deposit/deposit.png", "Deposit: box, rectified strip and light concentration c_l(x) (paper Figs. 2, 3c)"),
    ("ptv/kinematics.png", "Flowing-layer kinematics from PTV (paper Figs. 4a-c, 5a)"),
    ("ptv/diffusion.png", "Diffusion: mean-square non-affine normal displacement (paper §3d, Fig. 9)"),
    ("ptv/segregation.png", "Segregation velocity against shear rate x (1 - c_i) (paper Fig. 7a)"),
    ("compare/comparison.png", "Measured deposit against the model (paper Fig. 10, right column)"),
    ("fit/fit.png", "Least-squares fit of Pe and Lambda to the deposit"),
]

# (file, key, label, unit key or fixed unit)
NUMBERS = [
    ("ptv/kinematics.json", "alpha_deg", "repose angle alpha", "deg"),
    ("ptv/kinematics.json", "us_inlet", "surface velocity at x = 0, u_s(0)", "velocity"),
    ("ptv/kinematics.json", "L", "flowing-layer length L (where u_s = 0), measured", "length"),
    ("ptv/kinematics.json", "delta", "mean layer depth delta, measured", "length"),
    ("ptv/kinematics.json", "k", "exponential profile constant k (eq. 3.1), measured", ""),
    ("ptv/kinematics.json", "q", "2D flow rate q, measured (flux integral of u dz)", "area_rate"),
    ("ptv/kinematics.json", "rise_velocity", "surface rise velocity v_r', measured", "velocity"),
    ("ptv/kinematics.json", "D", "diffusivity D, measured", "area_rate"),
    ("ptv/kinematics.json", "S_D", "segregation length S_D, measured (eq. 3.3)", "length"),
    ("ptv/kinematics.json", "S_D_ci", "measured S_D, 95 % interval", "length"),
    ("ptv/kinematics.json", "C", "C = S_D / (d ln R_D) (eq. 3.4: 0.081)", ""),
]

#: the model's inputs as comparison.json lists them: (key, label)
MODEL_INPUTS = [("q", "q"), ("delta", "delta"), ("D", "D"), ("L", "L"), ("S_D", "S_D"), ("k", "k"),
                ("c0", "c0")]

FIT_NUMBERS = [
    ("fit/fit.json", "pe", "fitted Pe", ""),
    ("fit/fit.json", "pe_ci", "fitted Pe, 95 % interval", ""),
    ("fit/fit.json", "lambda", "fitted Lambda", ""),
    ("fit/fit.json", "lambda_ci", "fitted Lambda, 95 % interval", ""),
    ("fit/fit.json", "sd", "S_D = Lambda delta^2 / L of the fit (delta, L measured)", "length"),
    ("fit/fit.json", "sd_ci", "S_D of the fit, 95 % interval", "length"),
]

_UNITS = {"m,s": {"length": "m", "velocity": "m/s", "area_rate": "m²/s"},
          "px,frame": {"length": "px", "velocity": "px/frame", "area_rate": "px²/frame"}}


def _load(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(t) for t in v) + "]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return "n/a" if v is None else str(v)


def _rows(out: Path, numbers=None) -> list[tuple[str, str, str]]:
    cache: dict[str, dict] = {}
    rows = []
    for fname, key, label, unit in (NUMBERS if numbers is None else numbers):
        data = cache.setdefault(fname, _load(out / fname))
        if key not in data:
            continue
        units = _UNITS.get(str(data.get("units", "")), _UNITS["m,s"] if fname.startswith("fit/") else {})
        if fname.startswith("fit/") and unit == "length":
            units = {"length": str(data.get("sd_unit", "m"))}
        value = data[key]
        if key == "S_D_ci":
            value = _interval_text(value, data.get("L"))
        rows.append((label, value if isinstance(value, str) else _fmt(value),
                     units.get(unit, unit if unit not in ("length", "velocity", "area_rate") else "")))
    return rows


def _interval_text(ci, bound=None) -> str:
    """``[lo, hi]``, a bound beyond +-``bound`` (the layer length: no S_D is that long) shown as
    unbounded rather than as a number."""
    try:
        lo, hi = (float(v) for v in ci)
    except (TypeError, ValueError):
        return "n/a"
    lim = abs(float(bound)) if bound else float("inf")
    lo_t = "-inf (unbounded)" if not abs(lo) < lim else f"{lo:.4g}"
    hi_t = "+inf (unbounded)" if not abs(hi) < lim else f"{hi:.4g}"
    return f"[{lo_t}, {hi_t}]"


def _model_rows(out: Path) -> list[tuple[str, str, str]]:
    """What entered Pe and Lambda (comparison.json's inputs), each with its source, then Pe and Lambda."""
    cmp_ = _load(out / "compare" / "comparison.json")
    inp = cmp_.get("inputs") or {}
    rows = []
    for key, label in MODEL_INPUTS:
        e = inp.get(key)
        if not isinstance(e, dict):
            continue
        src = str(e.get("source", ""))
        if e.get("method"):
            src += f": {e['method']}"
        rows.append((f"{label} used ({src})", _fmt(e.get("value")), str(e.get("unit", ""))))
    if "pe" in cmp_:
        rows.append(("Peclet number Pe = 2 q delta / (D L), of the inputs above", _fmt(cmp_["pe"]), ""))
    if "lambda" in cmp_:
        rows.append(("Lambda = S_D L / delta^2, of the inputs above", _fmt(cmp_["lambda"]), ""))
    for key, label in (("rms", "RMS(measured - theory)"), ("max_abs", "max abs(measured - theory)")):
        if key in cmp_:
            rows.append((label, _fmt(cmp_[key]), ""))
    return rows


def _species_row(out: Path):
    """How the species were labelled: the reference classifier's cross-validated accuracy, or
    the unchecked/unsupervised threshold."""
    sm = _load(out / "ptv" / "kinematics.json").get("species_model")
    if not sm:
        return None
    if sm.get("kind") == "references" and sm.get("cv_accuracy") is not None:
        n = sm.get("n_train", {})
        return ("species labelling accuracy (cross-validated on the references)",
                f"{100 * float(sm['cv_accuracy']):.2f} % ({n.get('heavy', '?')} heavy / {n.get('light', '?')} "
                f"light reference beads)", "")
    ok = "checks failed (see note)" if sm.get("warning") else "checks passed"
    return ("species labelling accuracy", f"unknown: no references, appearance threshold ({ok})", "")


def _warnings(out: Path) -> list[str]:
    """Caveats the steps recorded (D without a plateau, a misplaced surface line, q's cross-check,
    an insignificant S_D, the species checks, a poorly constrained fit)."""
    notes = []
    kin = _load(out / "ptv" / "kinematics.json")
    if kin.get("frame") == "image":  # surface none: no heap
        notes.append(f"heap kinematics {kin.get('heap_kinematics', 'not measured')}")
    for key in ("D_warning", "geometry_warning"):  # D without a diffusive plateau; a misplaced line
        if kin.get(key):
            notes.append(str(kin[key]))
    cmp = _load(out / "compare" / "comparison.json")
    qw = cmp.get("q_warning") or (cmp.get("inputs") or {}).get("q_warning")
    if qw:                                        # feed rate vs the layer's flux integral
        notes.append(str(qw))
    seg = kin.get("segregation", {})
    if seg.get("S_D_warning"):
        notes.append(_sd_note(str(seg["S_D_warning"]), kin))
    sm = kin.get("species_model", {})
    if sm.get("warning"):
        notes.append(str(sm["warning"]))
    fit = _load(out / "fit" / "fit.json")
    if fit.get("poorly_constrained"):
        notes.append("poorly constrained fit: " + "; ".join(map(str, fit.get("reasons", []))))
    return notes


def _sd_note(text: str, kin: dict) -> str:
    """The segregation step's S_D caveat, worded by its interval: "not significant" only when
    the 95 % interval holds zero; a wide interval that excludes zero is "imprecise"."""
    ci = kin.get("S_D_ci")
    try:
        lo, hi = (float(v) for v in ci)
    except (TypeError, ValueError):
        return text
    if text.startswith("S_D not significant") and (lo > 0 or hi < 0):
        return (f"S_D imprecise: {float(kin.get('S_D', float('nan'))):.3g} with 95 % interval "
                f"{_interval_text(ci, kin.get('L'))}: it excludes zero (significant) but is wider than half "
                f"the value; a longer video narrows it (see docs/segregation.md)")
    if text.startswith("S_D not significant"):
        return (f"S_D not significant: {float(kin.get('S_D', float('nan'))):.3g} with 95 % interval "
                f"{_interval_text(ci, kin.get('L'))} (holds zero); the video is too short or the layer too "
                f"thin (see docs/segregation.md)")
    return text


def write_report(exp, out) -> Path:
    """Write ``OUT/report.md`` and ``OUT/report.html`` (figures embedded); return the .md path."""
    out = Path(out)
    figs = [(rel, cap) for rel, cap in FIGURES if (out / rel).exists()]
    try:  # what was measured on: the box on the still, tracks on one frame (heapseg/inspect.py)
        from heapseg.inspect import measured_on_figure

        if measured_on_figure(exp, out) is not None:
            figs.insert(0, ("measured_on.png", "What was measured on: the deposit box on the still, "
                                               "detections and tracks on one video frame, the inlet region of the "
                                               "c0 check (first 0.2 L of the flowing layer) shaded"))
    except Exception as exc:  # noqa: BLE001 -- an illustration: never fails the report
        import warnings

        warnings.warn(f"report: measured_on.png not drawn ({type(exc).__name__}: {exc})", stacklevel=2)
    rows = _rows(out)
    model_rows, fit_rows = _model_rows(out), _rows(out, FIT_NUMBERS)
    pol = _load(out / "ptv" / "kinematics.json").get("polarity") or {}
    if pol.get("polarity"):
        rows.append(("bead locator (polarity)", str(pol.get("reason") or f"{pol['polarity']} ({pol.get('basis', 'given')})"), ""))
    sp = _species_row(out)
    if sp is not None:
        rows.append(sp)
    setup = [("experiment file", str(exp.source)), ("pixel size", _fmt(exp.px_size) + " m"),
             ("frame rate", _fmt(exp.fps) + " frames/s"), ("bead diameter d", _fmt(exp.diameter) + " m"),
             ("species", f"{exp.light} (light) / {exp.heavy} (heavy)"),
             ("density ratio R_D", _fmt(exp.density_ratio)), ("inlet light fraction c0", _fmt(exp.c0))]

    md = [f"# heapseg report: {exp.name}", "", "## Set-up", "", "| | |", "|---|---|"]
    md += [f"| {k} | {v} |" for k, v in setup]
    md += ["", "## Measured and derived numbers", "", "| quantity | value | unit |", "|---|---|---|"]
    md += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    md += [""]
    for title, sec in (("The model: what entered Pe and Lambda", model_rows), ("Fit to the deposit", fit_rows)):
        if sec:
            md += [f"## {title}", "", "| quantity | value | unit |", "|---|---|---|"]
            md += [f"| {a} | {b} | {c} |" for a, b, c in sec] + [""]
    notes = _warnings(out)
    md += [f"> **Note:** {n}" for n in notes] + ([""] if notes else [])
    for rel, cap in figs:
        md += [f"## {cap}", "", f"![{cap}]({rel})", ""]
    md_path = out / "report.md"
    with atomic_path(md_path) as tmp:
        tmp.write_text("\n".join(md) + "\n")

    h = ["<!doctype html><meta charset='utf-8'>", f"<title>heapseg report: {html.escape(exp.name)}</title>",
         "<style>body{font-family:sans-serif;max-width:60em;margin:auto}table{border-collapse:collapse}"
         "td,th{border:1px solid #ccc;padding:2px 8px}img{max-width:100%}</style>",
         f"<h1>heapseg report: {html.escape(exp.name)}</h1>", "<h2>Set-up</h2><table>"]
    h += [f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in setup]
    h += ["</table><h2>Measured and derived numbers</h2><table><tr><th>quantity</th><th>value</th><th>unit</th></tr>"]
    h += [f"<tr><td>{html.escape(a)}</td><td>{html.escape(b)}</td><td>{html.escape(c)}</td></tr>" for a, b, c in rows]
    h += ["</table>"]
    for title, sec in (("The model: what entered Pe and Lambda", model_rows), ("Fit to the deposit", fit_rows)):
        if sec:
            h += [f"<h2>{html.escape(title)}</h2><table><tr><th>quantity</th><th>value</th><th>unit</th></tr>"]
            h += [f"<tr><td>{html.escape(a)}</td><td>{html.escape(b)}</td><td>{html.escape(c)}</td></tr>"
                  for a, b, c in sec] + ["</table>"]
    h += [f"<p><b>Note:</b> {html.escape(n)}</p>" for n in notes]
    for rel, cap in figs:
        data = base64.b64encode((out / rel).read_bytes()).decode()
        h += [f"<h2>{html.escape(cap)}</h2><img alt='{html.escape(cap)}' src='data:image/png;base64,{data}'>"]
    with atomic_path(out / "report.html") as tmp:
        tmp.write_text("\n".join(h) + "\n")
    return md_path
