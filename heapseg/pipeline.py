"""The whole chain on one experiment: deposit profile, PTV, segregation, comparison.

This is the one thin place that ties the packages together.  Each step is the
package's own command (``heap-imaging profile``, ``heap-ptv track``,
``heap-ptv segregation``, ``heap-model compare`` / ``fit``) run on the files
the previous steps wrote, each into its own sub-folder of the output, so the
steps' outputs are exactly what a user would get running them by hand and a
failure keeps everything earlier steps wrote.  The report is written last.

Output layout::

    OUT/deposit/   deposit.csv, deposit.json, deposit.png        (imaging)
    OUT/ptv/       tracks.csv.gz, field.csv, profiles.csv,
                   kinematics.json, kinematics.png, diffusion.png,
                   segregation.csv, segregation.png              (ptv)
    OUT/compare/   comparison.csv, comparison.json, comparison.png (model)
    OUT/fit/       fit.json, fit.png                             (model)
    OUT/report.md, OUT/report.html
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .experiment import Experiment, load_experiment
from .report import write_report

__all__ = ["StepFailed", "run_experiment", "build_steps", "Step"]


class StepFailed(InputError):
    """A step of the chain failed; the message names the step and its input file."""


@dataclass(frozen=True)
class Step:
    name: str          # e.g. "ptv track"
    module: str        # python -m <module>
    args: tuple        # command-line arguments
    input: Path        # the file the step reads (named in errors)
    out: Path          # the folder it writes


def _csv(values) -> str:
    return ",".join(f"{float(v):.6g}" for v in values)


def build_steps(exp: Experiment, out: Path, fit: bool = True) -> list[Step]:
    """The commands the chain runs for ``exp``, in order."""
    out = Path(out)
    steps: list[Step] = []
    dep_dir, ptv_dir = out / "deposit", out / "ptv"
    if exp.deposit is not None:
        d = exp.deposit
        args = [str(d.image), "--heavy-ref", str(d.heavy_ref), "--light-ref", str(d.light_ref),
                "--bins", str(d.bins), "--out", str(dep_dir)]
        if d.box is not None:
            args += ["--box", _csv(v for p in d.box for v in p)]
        else:
            args += ["--surface", d.surface if d.surface == "auto" else _csv(d.surface),
                     "--below", f"{d.below:g}", "--height", f"{d.height:g}"]
            if d.columns is not None:
                args += ["--columns", _csv(d.columns)]
        if exp.px_size:
            args += ["--px-size", f"{exp.px_size:g}"]
        steps.append(Step("imaging profile", "heapseg.imaging", ("profile", *args), d.image, dep_dir))
    if exp.video is not None:
        v = exp.video
        args = [str(v.path), "--diameter-px", f"{v.diameter_px:g}",
                "--surface", v.surface if v.surface == "auto" else _csv(v.surface), "--out", str(ptv_dir)]
        if exp.fps:
            args += ["--fps", f"{exp.fps:g}"]
        if exp.px_size:
            args += ["--px-size", f"{exp.px_size:g}"]
        if v.frames:
            args += ["--frames", str(v.frames)]
        steps.append(Step("ptv track", "heapseg.ptv", ("track", *args), v.path, ptv_dir))
        seg = [str(ptv_dir)]
        if exp.density_ratio:
            seg += ["--density-ratio", f"{exp.density_ratio:.6g}"]
        if exp.diameter:
            # the diameter in the length unit of the kinematics: metres with a pixel size
            seg += ["--diameter", f"{(exp.diameter if exp.px_size else v.diameter_px):.6g}"]
        steps.append(Step("ptv segregation", "heapseg.ptv", ("segregation", *seg), ptv_dir / "tracks.csv.gz", ptv_dir))
    if exp.deposit is not None and exp.video is not None:
        cmp = ["compare", "--deposit", str(dep_dir / "deposit.csv"),
               "--kinematics", str(ptv_dir / "kinematics.json"), "--c0", f"{exp.c0:g}",
               "--out", str(out / "compare")]
        if exp.density_ratio and exp.diameter and exp.px_size:
            cmp += ["--density-ratio", f"{exp.density_ratio:.6g}", "--diameter", f"{exp.diameter:g}"]
        if exp.feed_rate:
            cmp += ["--feed-rate", f"{exp.feed_rate:g}"]
        steps.append(Step("model compare", "heapseg.model", tuple(cmp), dep_dir / "deposit.csv", out / "compare"))
    if exp.deposit is not None and fit:
        steps.append(Step("model fit", "heapseg.model",
                          ("fit", "--deposit", str(dep_dir / "deposit.csv"), "--out", str(out / "fit")),
                          dep_dir / "deposit.csv", out / "fit"))
    return steps


def _run(step: Step, log) -> None:
    """Run one step as ``python -m module args``; stderr passes through, its last line is kept."""
    cmd = [sys.executable, "-m", step.module, *step.args]
    print(f"[heapseg] {step.name}: {' '.join(step.args[:2])} ...", file=log, flush=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE)
    tail: list[str] = []

    def pump(src, dst, keep):
        buf = b""
        for chunk in iter(lambda: src.read1(4096) if hasattr(src, "read1") else src.read(4096), b""):
            dst.write(chunk.decode(errors="replace"))
            dst.flush()
            if keep:
                buf = (buf + chunk)[-4096:]
        if keep:
            tail.extend(buf.decode(errors="replace").replace("\r", "\n").splitlines())

    threads = [threading.Thread(target=pump, args=(proc.stderr, sys.stderr, True)),
               threading.Thread(target=pump, args=(proc.stdout, log, False))]
    for t in threads:
        t.start()
    rc = proc.wait()
    for t in threads:
        t.join()
    if rc != 0:
        last = next((line.strip() for line in reversed(tail) if line.strip()), f"exit status {rc}")
        # the step's own message is "prog: error: what"; keep the "what"
        what = last.split("error: ", 1)[-1]
        raise StepFailed(f"step '{step.name}' failed on {step.input}: {what}")
    print(f"[heapseg] {step.name}: done in {time.perf_counter() - t0:.1f} s -> {step.out}", file=log, flush=True)


def run_experiment(experiment, out, fit: bool = True, log=None) -> Path:
    """Run the chain on an experiment TOML file (or parsed :class:`Experiment`).

    Returns the path of the Markdown report.  Raises :class:`StepFailed` naming
    the failing step and its input file; earlier steps' outputs are kept.
    """
    log = log or sys.stderr
    exp = experiment if isinstance(experiment, Experiment) else load_experiment(experiment)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for step in build_steps(exp, out, fit=fit):
        _run(step, log)
    return write_report(exp, out)
