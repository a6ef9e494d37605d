"""``heapseg batch``: a campaign of experiments on Dask distributed.

A campaign is a folder of experiment TOML files (``*.toml`` in it, and
``*/experiment.toml`` one level down, as ``heap-synth experiment`` writes
them), or a campaign TOML listing them (paths relative to it)::

    name = "glass-steel and ceramic-steel, three feed rates"
    experiments = ["gs-q22/experiment.toml", "gs-q35/experiment.toml", "cs-q36.toml"]

Every experiment is one task, ``heapseg.chain.run_experiment(toml, OUT/<name>)``,
on a Dask ``LocalCluster`` (worker processes, one thread each) or on the
scheduler given as ``tcp://host:port`` (its workers must import heapseg and
see the experiment files and OUT at the same paths: a shared file system).
A failing experiment is reported with its one-line error and the others go on.
Each finished experiment leaves ``OUT/<name>/batch.json`` (its status, its
row and the SHA-256 of its TOML); a re-run skips those whose status is ``ok``,
whose TOML is unchanged and whose result files are still there.

Outputs (written atomically): ``OUT/campaign.csv``, one row per experiment
(:data:`COLUMNS`), and ``OUT/campaign.png``, the fitted Lambda and the
theory-versus-deposit RMS against the density ratio R_D and the feed rate q
(the trends of the paper's Figure 11: Lambda grows with R_D and falls with q).
The numbers are read from the files each run writes (``compare/comparison.json``,
``fit/fit.json``, ``ptv/kinematics.json``), not from ``run_experiment``'s
return value.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import sys
import time
import tomllib
import warnings
from pathlib import Path

from .errors import InputError, require_file
from .io import atomic_path, write_json

__all__ = ["COLUMNS", "load_campaign", "run_campaign", "read_row", "campaign_figure"]

#: campaign.csv columns.  pe, lambda: the model's inputs from the measured
#: kinematics (heap-model compare); lambda_fit with its 95 % interval and
#: pe_fit: least squares on the deposit (heap-model fit); S_D with its 95 %
#: interval, D, delta, q: PTV (heap-ptv track / segregation, SI units when the
#: experiment gives px_size and fps); rms: deposit against theory (compare);
#: R_D: rho_heavy / rho_light from the TOML.  q_used, S_D_used, D_used, delta_used with
#: q_source and S_D_source: the inputs that entered pe and lambda (comparison.json) and where
#: each came from (given, measured, eq. 3.4); sd_fit: S_D = lambda_fit delta^2 / L (fit.json);
#: warnings: every warning of the experiment's run, "; "-separated.  S_D_lo, S_D_hi are
#: empty where the bound lies beyond +-L (unbounded: no segregation length is that long).
COLUMNS = ["name", "status", "error", "R_D", "q", "pe", "lambda", "lambda_fit", "lambda_fit_lo",
           "lambda_fit_hi", "pe_fit", "sd_fit", "S_D", "S_D_lo", "S_D_hi", "D", "delta",
           "q_used", "q_source", "S_D_used", "S_D_source", "D_used", "delta_used", "rms", "rms_fit",
           "units", "warnings", "seconds", "experiment"]

_MARK = "batch.json"


# --- the campaign ------------------------------------------------------------------

def load_campaign(campaign) -> tuple[str, list[Path]]:
    """(name, experiment TOML paths) of a campaign folder or campaign TOML."""
    p = Path(campaign)
    if p.is_dir():
        found = sorted(f for f in set(p.glob("*.toml")) | set(p.glob("*/experiment.toml"))
                       if not _is_campaign(f))
        if not found:
            raise InputError(f"campaign folder {p} holds no experiment TOML (*.toml or */experiment.toml)")
        return p.resolve().name, [f.resolve() for f in found]
    p = require_file(p, "campaign")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not a valid TOML file ({exc})") from None
    table = data.get("campaign", data)
    exps = table.get("experiments")
    if not isinstance(exps, list) or not exps or not all(isinstance(e, str) for e in exps):
        raise InputError(f"{p}: needs 'experiments = [\"a/experiment.toml\", ...]' "
                         "(or give a folder of experiment TOMLs)")
    paths = [(p.parent / e).resolve() for e in exps]
    missing = [str(e) for e in paths if not e.is_file()]
    if missing:
        raise InputError(f"{p}: experiment file(s) not found: {', '.join(missing)}")
    if len(set(paths)) != len(paths):
        raise InputError(f"{p}: an experiment is listed twice")
    return str(table.get("name", p.stem)), paths


def _is_campaign(path: Path) -> bool:
    """A campaign TOML (an ``experiments`` list or a [campaign] table), not an experiment."""
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError):
        return False               # left for load_experiment to report
    return "experiments" in data or "campaign" in data


def _keys(paths: list[Path]) -> list[str]:
    """Output sub-folder names: the file's stem, or its folder's name for experiment.toml."""
    keys, seen = [], {}
    for t in paths:
        k = t.parent.name if t.name == "experiment.toml" else t.stem
        n = seen.get(k, 0) + 1
        seen[k] = n
        keys.append(k if n == 1 else f"{k}-{n}")
    return keys


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# --- one experiment (runs on a worker) ---------------------------------------------

def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _f(v):
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _expected(toml: Path, fit: bool) -> list[str]:
    """Result files a complete run of this experiment leaves (relative to its folder)."""
    from .experiment import load_experiment

    exp = load_experiment(toml, check_files=False)  # which steps ran, not whether inputs still exist
    files = []
    if exp.deposit is not None:
        files.append("deposit/deposit.csv")
        if fit:
            files.append("fit/fit.json")
    if exp.video is not None:
        files.append("ptv/kinematics.json")
    if exp.deposit is not None and exp.video is not None:
        files.append("compare/comparison.json")
    return files


def read_row(out: Path, toml: Path | None = None) -> dict:
    """The campaign.csv numbers of one experiment from the files its run wrote."""
    out = Path(out)
    row = {c: None for c in COLUMNS}
    if toml is not None:
        try:
            from .experiment import load_experiment

            exp = load_experiment(toml)
            row["R_D"] = exp.density_ratio
            row["q"] = exp.feed_rate
        except InputError:
            pass
    kin = _json(out / "ptv" / "kinematics.json") or {}
    cmp_ = _json(out / "compare" / "comparison.json") or {}
    fit = _json(out / "fit" / "fit.json") or {}
    if kin:
        row["units"] = kin.get("units")
        row["D"], row["delta"] = _f(kin.get("D")), _f(kin.get("delta"))
        if row["q"] is None:
            row["q"] = _f(kin.get("q"))
        row["S_D"] = _f(kin.get("S_D"))
        ci = kin.get("S_D_ci")
        if isinstance(ci, (list, tuple)) and len(ci) == 2:
            # a bound beyond +-L (no segregation length is that long) is unbounded: left empty
            lim = abs(_f(kin.get("L")) or math.inf)
            row["S_D_lo"], row["S_D_hi"] = (b if b is not None and abs(b) < lim else None
                                            for b in (_f(ci[0]), _f(ci[1])))
    if cmp_:
        row["pe"], row["lambda"], row["rms"] = _f(cmp_.get("pe")), _f(cmp_.get("lambda")), _f(cmp_.get("rms"))
        inp = cmp_.get("inputs", {})
        for key, col in (("D", "D"), ("delta", "delta")):
            if row[col] is None and isinstance(inp.get(key), dict):
                row[col] = _f(inp[key].get("value"))
        for key in ("q", "S_D", "D", "delta"):  # what entered Pe and Lambda, and from where
            e = inp.get(key) if isinstance(inp.get(key), dict) else {}
            row[f"{key}_used"] = _f(e.get("value"))
            if f"{key}_source" in row:
                row[f"{key}_source"] = e.get("source")
    if fit:
        row["lambda_fit"], row["pe_fit"], row["rms_fit"] = _f(fit.get("lambda")), _f(fit.get("pe")), _f(fit.get("rms"))
        row["sd_fit"] = _f(fit.get("sd"))
        ci = fit.get("lambda_ci")
        if isinstance(ci, (list, tuple)) and len(ci) == 2:
            row["lambda_fit_lo"], row["lambda_fit_hi"] = _f(ci[0]), _f(ci[1])
    return row


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, InputError) else f"{type(exc).__name__}: {text}"


def run_one(toml: str, out: str, name: str, fit: bool = True) -> dict:
    """Run one experiment into ``out`` (a Dask task); returns its campaign row.

    Never raises for a failing experiment: the row has status ``failed`` and
    the one-line error.  The step log goes to ``out/batch.log``.
    """
    from .chain import run_experiment

    toml, out = Path(toml), Path(out)
    t0 = time.perf_counter()
    status, error = "ok", None
    out.mkdir(parents=True, exist_ok=True)
    (out / _MARK).unlink(missing_ok=True)
    with open(out / "batch.log", "w") as log, contextlib.redirect_stderr(log), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            run_experiment(toml, out, fit=fit, log=log)
            missing = [f for f in _expected(toml, fit) if not (out / f).is_file()]
            if missing:
                status, error = "failed", f"finished without {', '.join(missing)}"
        except Exception as exc:  # noqa: BLE001 -- one experiment's failure is its row's
            status, error = "failed", _one_line(exc)
            print(f"[batch] failed: {error}", file=log)
    row = read_row(out, toml)
    row.update(name=name, status=status, error=error, seconds=round(time.perf_counter() - t0, 2),
               experiment=str(toml), warnings=_warning_text(out / "batch.log", caught))
    write_json(out / _MARK, {"status": status, "sha256": _sha(toml), "fit": fit, "row": row})
    return row


def _warning_text(log: Path, caught) -> str | None:
    """Every warning of a run: the step log's ``warning:`` lines and the warnings raised, once each."""
    seen = []
    try:
        lines = log.read_text().splitlines()
    except OSError:
        lines = []
    for line in lines:
        if "warning: " in line:
            seen.append(line.split("warning: ", 1)[1].strip())
    for w in caught:
        if issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning, ResourceWarning)):
            continue
        seen.append(" ".join(str(w.message).split()))
    out = list(dict.fromkeys(t for t in seen if t))
    return "; ".join(out) or None


def _done(toml: Path, out: Path, fit: bool) -> dict | None:
    """The stored row when this experiment's results are complete and current."""
    mark = _json(out / _MARK)
    if not mark or mark.get("status") != "ok" or mark.get("fit") != fit:
        return None
    try:
        if mark.get("sha256") != _sha(toml) or not all((out / f).is_file() for f in _expected(toml, fit)):
            return None
    except (OSError, InputError):
        return None
    return mark.get("row")


# --- the campaign on Dask ------------------------------------------------------------

@contextlib.contextmanager
def _client(scheduler: str | None, workers: int):
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        with client:
            yield client
        return
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        yield client


def run_campaign(campaign, out, *, scheduler: str | None = None, workers: int = 2,
                 fit: bool = True, log=None) -> list[dict]:
    """Run every experiment of ``campaign`` into ``out/<name>`` on Dask.

    Returns the rows (in campaign order) and writes ``out/campaign.csv`` and
    ``out/campaign.png``.  Experiments whose results are complete are skipped
    (status ``ok``, ``skipped`` column in the log only).
    """
    log = log or sys.stderr
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    name, paths = load_campaign(campaign)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keys = _keys(paths)
    rows: dict[int, dict] = {}
    todo = []
    for i, (t, k) in enumerate(zip(paths, keys)):
        row = _done(t, out / k, fit)
        if row is not None:
            rows[i] = row
            print(f"[batch] {k}: done before, skipped", file=log, flush=True)
        else:
            todo.append(i)
    n = len(paths)
    print(f"[batch] campaign {name!r}: {n} experiment(s), {len(todo)} to run, {n - len(todo)} skipped",
          file=log, flush=True)
    if todo:
        from dask.distributed import as_completed

        t0 = time.perf_counter()
        with _client(scheduler, workers) as client:
            futures = {client.submit(run_one, str(paths[i]), str(out / keys[i]), keys[i], fit,
                                     key=f"heapseg-{keys[i]}-{i}", pure=False): i for i in todo}
            done = 0
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 -- e.g. a worker that died
                    row = read_row(out / keys[i], paths[i])
                    row.update(name=keys[i], status="failed", error=_one_line(exc), experiment=str(paths[i]))
                rows[i] = row
                done += 1
                msg = "ok" if row["status"] == "ok" else f"FAILED: {row['error']}"
                print(f"[batch] {done}/{len(todo)} {keys[i]}: {msg} ({row.get('seconds') or 0:.1f} s; "
                      f"{time.perf_counter() - t0:.0f} s elapsed)", file=log, flush=True)
                for text in (row.get("warnings") or "").split("; "):
                    if text:
                        print(f"[batch] {keys[i]}: warning: {text}", file=log, flush=True)
    ordered = [rows[i] for i in range(n)]
    write_csv(ordered, out / "campaign.csv")
    from .io import save_figure

    save_figure(campaign_figure(ordered, name), out / "campaign.png")
    failed = [r["name"] for r in ordered if r["status"] != "ok"]
    print(f"[batch] {n - len(failed)}/{n} ok" + (f"; failed: {', '.join(failed)}" if failed else "")
          + f" -> {out / 'campaign.csv'}", file=log, flush=True)
    return ordered


def write_csv(rows: list[dict], path) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: ("" if r.get(c) is None else (repr(float(r[c])) if isinstance(r[c], float) else r[c]))
                        for c in COLUMNS})


def campaign_figure(rows: list[dict], title: str = ""):
    """Fitted Lambda (95 % interval) and RMS against R_D and q (Figure 11 trends)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(8.0, 6.0), sharex="col")
    ok = [r for r in rows if r["status"] == "ok"]
    for col, (key, label) in enumerate((("R_D", r"density ratio $R_D$"), ("q", r"feed rate $q$ (cm$^2$/s)"))):
        scale = 1e4 if key == "q" else 1.0
        ax_l, ax_r = axes[0, col], axes[1, col]
        pts = [r for r in ok if r.get(key) is not None]
        for r in pts:
            lam = r.get("lambda_fit")
            if lam is not None:
                lo, hi = r.get("lambda_fit_lo"), r.get("lambda_fit_hi")
                yerr = [[lam - lo], [hi - lam]] if lo is not None and hi is not None else None
                ax_l.errorbar([r[key] * scale], [lam], yerr=yerr, fmt="o", color="tab:blue", ms=5, capsize=3)
            if r.get("lambda") is not None:
                ax_l.plot([r[key] * scale], [r["lambda"]], "s", mfc="none", color="tab:orange", ms=6)
            if r.get("rms") is not None:
                ax_r.plot([r[key] * scale], [r["rms"]], "o", color="k", ms=5)
            ax_l.annotate(r["name"], (r[key] * scale, r.get("lambda_fit") or r.get("lambda") or 0),
                          fontsize=6, xytext=(4, 2), textcoords="offset points")
        ax_l.set_ylabel(r"$\Lambda$")
        ax_r.set_ylabel("RMS deposit $-$ theory")
        ax_r.set_xlabel(label)
        for ax in (ax_l, ax_r):
            ax.grid(alpha=0.3)
    axes[0, 0].plot([], [], "o", color="tab:blue", label=r"$\Lambda$ fitted to the deposit (95 %)")
    axes[0, 0].plot([], [], "s", mfc="none", color="tab:orange", label=r"$\Lambda$ from PTV kinematics")
    axes[0, 0].legend(fontsize=7, loc="best", frameon=False)
    nfail = len(rows) - len(ok)
    fig.suptitle((title + ": " if title else "") + f"{len(ok)} experiment(s)"
                 + (f", {nfail} failed (not shown)" if nfail else ""), fontsize=10)
    fig.tight_layout()
    return fig
