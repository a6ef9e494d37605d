"""The whole chain on one experiment: deposit profile, PTV, segregation, comparison, fit.

This is the one thin place that ties the packages together.  Each step is a library
call with typed parameters taken from the :class:`~heapseg.experiment.Experiment`
(no subprocess, no argument strings): :func:`heapseg.imaging.measure_deposit`,
:func:`heapseg.ptv.track` (streamed, memory flat in video length),
:func:`heapseg.segregation.run_segregation` (with the inlet fraction ``c0`` as the feed
calibration of the species detection efficiencies), :func:`heapseg.model.compare`
and :func:`heapseg.model.fit`.  Each writes what its command would into its own
sub-folder.  The whole run is written into a staging folder beside ``OUT``, which
replaces ``OUT`` only once every step and the report succeeded: a failure raises
:class:`StepFailed` naming the step and its input and leaves an existing ``OUT`` as it
was (and no ``OUT`` where there was none).

Output layout::

    OUT/deposit/   deposit.csv, deposit.json, deposit.png        (imaging)
    OUT/ptv/       tracks.parquet, field.csv, profiles.csv, diffusion.csv,
                   kinematics.json, kinematics.png, diffusion.png,
                   segregation.csv, segregation_asymmetry.csv, segregation.png  (ptv)
    OUT/compare/   comparison.csv, comparison.json, comparison.png (model)
    OUT/fit/       fit.json, fit.png                             (model)
    OUT/report.md, OUT/report.html
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
import tomllib
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from heapseg import model, progress, ptv, segregation
from heapseg.imaging import deposit_figure, measure_deposit
from heapseg.io import output_dir, save_figure, write_json
from heapseg.model.compare import load_kinematics
from heapseg.ptv import TrackParams, read_tracks
from heapseg.species import SpeciesWarning

from .errors import InputError
from .experiment import Experiment, load_experiment
from .outputs import check_out, commit_tree, experiment_inputs
from .sanity import track_folder_warnings
from .report import write_report

__all__ = ["StepFailed", "Results", "run_experiment"]


class StepFailed(InputError):
    """A step of the chain failed; the message names the step and its input.

    Parameters
    ----------
    step : str
        The step (``"imaging profile"``, ``"ptv track"``, ...).
    input
        What it was reading (a path or a description).
    message : str
        The one-line reason.
    """

    def __init__(self, step: str, input, message: str):
        self.step, self.input = step, input
        super().__init__(f"step '{step}' failed on {input}: {message}")


@dataclass(frozen=True)
class Results:
    """Every step's results of :func:`run_experiment` (None for a step not run).

    Attributes
    ----------
    experiment : Experiment
    out : Path
        The output folder.
    deposit : heapseg.imaging.DepositResult
        The deposit profile (``deposit.profile``: ``x_norm, c_light, stderr, ...``).
    kinematics : heapseg.kinematics.Kinematics
        Fields, profiles and the summary of ``ptv/kinematics.json`` (before segregation).
    segregation : heapseg.segregation.SegregationResult
    comparison : heapseg.model.Comparison
    fit : heapseg.model.Fit
    report : Path
        ``OUT/report.md`` (``report.html`` beside it).
    """

    experiment: Experiment
    out: Path
    deposit: object = None
    kinematics: object = None
    segregation: object = None
    comparison: object = None
    fit: object = None
    report: Path | None = None

    @property
    def tracks(self):
        """The tracks table (read from ``OUT/ptv/tracks.parquet``)."""
        if self.kinematics is None:
            return None

        return read_tracks(self.out / "ptv" / "tracks.parquet")


def _raw_table(exp: Experiment, name: str) -> dict:
    """A table of the TOML as written (keys the parsed Experiment may not carry)."""
    try:
        return tomllib.loads(Path(exp.source).read_text()).get(name, {}) or {}
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return {}


@contextmanager
def _step(name: str, input, log):
    print(f"[heapseg] {name}: {input} ...", file=log, flush=True)
    t0 = time.perf_counter()
    try:
        yield
    except StepFailed:
        raise
    except InputError as exc:
        raise StepFailed(name, input, " ".join(str(exc).split())) from exc
    except (OSError, ValueError, RuntimeError, MemoryError) as exc:
        raise StepFailed(name, input, f"{type(exc).__name__}: {' '.join(str(exc).split())}") from exc
    print(f"[heapseg] {name}: done in {time.perf_counter() - t0:.1f} s", file=log, flush=True)


def _deposit_step(exp: Experiment, folder: Path):

    d = exp.deposit
    res = measure_deposit(d.image, d.heavy_ref, d.light_ref, bins=d.bins, px_size=exp.px_size, **d.box_options())
    with output_dir(folder) as tmp:
        res.profile.to_csv(tmp / "deposit.csv", index=False)
        write_json(tmp / "deposit.json", res.to_json())
        save_figure(deposit_figure(res), tmp / "deposit.png")
    return res


def _video_params(exp: Experiment):
    """TrackParams from the experiment: diameter, and polarity / background where given."""

    v = exp.video
    raw = _raw_table(exp, "video")
    polarity = v.polarity
    background = raw.get("background")
    if background is not None:
        background = Path(exp.source).parent / background
        if not background.is_file():
            raise InputError(f"background image not found: {background}")
    opt = {} if v.link_memory is None else {"memory": int(v.link_memory)}
    if v.close_gaps is not None:
        opt["close_gaps"] = int(v.close_gaps)
    return TrackParams(float(v.diameter_px), polarity=str(polarity),
                       background=None if background is None else str(background), roi=v.roi, **opt)


def _species_refs(exp: Experiment):
    """The species references for the video: ``[video] heavy_ref/light_ref`` when given, else the
    deposit's (pure heavy and light beds in the same lighting and bead size), else none."""
    raw = _raw_table(exp, "video")
    if raw.get("heavy_ref") and raw.get("light_ref"):
        base = Path(exp.source).parent
        return base / raw["heavy_ref"], base / raw["light_ref"]
    if exp.deposit is not None:
        return exp.deposit.heavy_ref, exp.deposit.light_ref
    return None, None


def _c_feed(exp: Experiment):
    """The inlet light fraction for the segregation step's detection-efficiency calibration:
    ``c0`` when the experiment file states it (a measured feed, not the default 0.5)."""
    if "c0" not in _raw_table(exp, "particles"):
        return None
    return exp.c0 if 0.0 < exp.c0 < 1.0 else None


def _kinematics_file(ptv_dir: Path) -> dict:
    """``ptv/kinematics.json`` (with the segregation step's S_D), named as in the output folder."""
    kin = load_kinematics(ptv_dir / "kinematics.json")
    kin["_path"] = "ptv/kinematics.json"
    return kin


def _run_steps(exp: Experiment, out: Path, fit: bool, log) -> dict:

    r: dict = {}
    dep_dir, ptv_dir = out / "deposit", out / "ptv"
    dep_df = None
    if exp.deposit is not None:
        with _step("imaging profile", exp.deposit.image, log):
            r["deposit"] = _deposit_step(exp, dep_dir)
        dep_df = r["deposit"].profile[[c for c in ("x_norm", "c_light", "stderr") if c in r["deposit"].profile]]
        dep_df = dep_df.copy()
        dep_df.attrs["source"] = "deposit/deposit.csv"
    if exp.video is not None:
        v = exp.video
        with _step("ptv track", v.path, log):
            heavy_ref, light_ref = _species_refs(exp)
            with warnings.catch_warnings(record=True) as caught:  # one line each in the log
                warnings.simplefilter("always", SpeciesWarning)
                r["kinematics"] = ptv.track(v.path, v.diameter_px, ptv_dir, surface=v.surface, fps=exp.fps,
                                            px_size=exp.px_size, frames=v.frames, params=_video_params(exp),
                                            progress=True, heavy_ref=heavy_ref, light_ref=light_ref,
                                            c0=_c_feed(exp))
            if v.surface is None:  # no heap: the image frame (ptv.image_frame)
                print(f"[heapseg] ptv track: image frame (surface none): {ptv.NOT_MEASURED}; no segregation "
                      "or model step", file=log, flush=True)
            pol = r["kinematics"].summary.get("polarity") or {}
            if pol.get("reason"):  # polarity "auto": which locator, and why
                print(f"[heapseg] ptv track: {pol['reason']}", file=log, flush=True)
            for w in caught:
                if issubclass(w.category, SpeciesWarning):
                    print(f"[heapseg] ptv track: warning: {w.message}", file=log, flush=True)
                else:  # the others as they were
                    warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
            if v.surface is not None:  # the plausibility of a heap's kinematics
                bg = _video_params(exp).background
                for msg in track_folder_warnings(ptv_dir, video=v.path, background=bg):  # one line each
                    print(f"[heapseg] ptv track: warning: {msg}", file=log, flush=True)
    if exp.video is not None and exp.video.surface is not None:
        v = exp.video
        with _step("ptv segregation", "ptv/tracks.parquet", log):
            # the diameter in the length unit of the kinematics: metres with a pixel size
            diameter = (exp.diameter if exp.px_size else v.diameter_px) if exp.diameter else None
            with warnings.catch_warnings(record=True) as caught:  # one line each in the log
                warnings.simplefilter("always", segregation.SegregationWarning)
                r["segregation"] = segregation.run_segregation(ptv_dir, density_ratio=exp.density_ratio,
                                                               diameter=diameter, c_feed=_c_feed(exp),
                                                               drift=v.segregation_drift)
            for w in caught:
                print(f"[heapseg] ptv segregation: warning: {w.message}", file=log, flush=True)
    heap = exp.video is not None and exp.video.surface is not None
    if dep_df is not None and heap:
        with _step("model compare", "deposit/deposit.csv, ptv/kinematics.json", log):

            # the same call, with the same inputs, as the by-hand heap-model compare and the
            # notebook recipe: the measured kinematics (with the segregation step's S_D) and
            # the experiment's c0, feed rate, density ratio and diameter
            r["comparison"] = model.compare(dep_df, _kinematics_file(ptv_dir), **exp.model_options())
            model.write_comparison(out / "compare", r["comparison"])
    if dep_df is not None and fit:
        with _step("model fit", "deposit/deposit.csv", log):
            # measured k, delta and L (S_D = Lambda delta^2 / L) when the video was tracked
            kin = _kinematics_file(ptv_dir) if heap else None
            r["fit"] = model.fit(dep_df, kinematics=kin, **exp.fit_options())
            model.write_fit(out / "fit", r["fit"])
    return r


def _prepare(out: Path) -> tuple[Path, Path | None]:
    """The parent folder of ``out`` (created if need be) and the first folder created, if any."""
    if out.exists() and not out.is_dir():
        raise InputError(f"out: {out} is a file, not a folder")
    parent = out.absolute().parent
    created = None
    if not parent.exists():
        created = parent
        while not created.parent.exists():
            created = created.parent
        try:
            parent.mkdir(parents=True)
        except OSError as exc:
            raise InputError(f"cannot create output folder {parent}: {exc.strerror or exc}") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"cannot write beside the output folder: {parent} is not writable")
    return parent, created


def run_experiment(experiment, out, fit: bool = True, log=None) -> Results:
    """Run the chain on an experiment TOML file (or parsed :class:`Experiment`).

    Parameters
    ----------
    experiment : path or Experiment
    out : path
        Output folder (replaced as a whole when the run succeeds).
    fit : bool
        Also fit Pe and Lambda to the deposit.
    log : file, optional
        Progress lines (default stderr).

    Returns
    -------
    Results
        Every step's results; ``results.report`` is ``OUT/report.md``.

    Raises
    ------
    StepFailed
        Naming the failing step and its input; ``OUT`` is left as it was.
    """
    log = log or (open(os.devnull, "w") if progress.QUIET[0] else sys.stderr)  # (-q: no step lines)
    exp = experiment if isinstance(experiment, Experiment) else load_experiment(experiment)
    out = check_out(out, experiment_inputs(exp), force=True)  # never into, around or inside an input
    parent, created = _prepare(out)
    stage = Path(tempfile.mkdtemp(prefix=".heapseg-run-", dir=out) if out.is_dir() else   # (--out . works)
                 tempfile.mkdtemp(prefix=f".{out.name}.staging-", dir=parent))
    try:
        r = _run_steps(exp, stage, fit, log)
        write_report(exp, stage)
        os.chmod(stage, 0o777 & ~_umask())
        # file by file: the run's own files replaced, the user's kept (heapseg/outputs.py)
        commit_tree(stage, out, prune=True)
        shutil.rmtree(stage, ignore_errors=True)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
        raise
    return Results(experiment=exp, out=out, report=out / "report.md", **r)


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m
