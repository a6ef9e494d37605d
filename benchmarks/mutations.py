"""Planted defects: does the test suite fail for real defects?

Each defect is a small edit of the source text, applied to a temporary copy of the
tree (never to the tree itself); the selected test files are run there with the copy
first on ``PYTHONPATH`` (it shadows the editable install), and the failing tests are
reported.  A defect counts as caught when at least one *physics* test fails -- a test
that is not only about numerical resolution (grid convergence, default-resolution
accuracy against a finer solve of the same code), which a defect may trip by accident.

    python benchmarks/mutations.py                   # all defects, table on stdout
    python benchmarks/mutations.py --only model-D-halved --baseline
    python benchmarks/mutations.py --tree /path/to/other/checkout --markdown out.md

``--baseline`` also runs the union of the selected files on the unmodified copy, so a
test that fails anyway is not credited to a defect.  Nothing here is part of the test
suite (it runs the suite several times: minutes).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# source folder -> the heapseg sub-package it is installed as (pyproject package-dir)
PACKAGES = {"model": "model", "ptv": "ptv", "imaging": "imaging", "synthetic": "synthetic"}

# tests that only check numerical resolution: failing them alone does not count
RESOLUTION_ONLY = re.compile(r"grid_convergence|default_grid_accuracy|default_accuracy|default_resolution_rule")


@dataclass(frozen=True)
class Defect:
    name: str
    what: str
    file: str                 # relative to the tree
    patterns: tuple           # (regex, replacement) alternatives; the first that matches once is used
    tests: tuple              # test files to run
    extra: dict = field(default_factory=dict)
    matches: int = 1          # how many places the pattern must match (all are patched)


DEFECTS = [
    Defect("model-D-halved", "D halved in the model: Pe doubled in model.solve's kernel call",
           "model/solver.py",
           ((r"_kernel\.march\(\s*\n(\s*)pe,", r"_kernel.march(\n\g<1>2.0 * pe,"),
            (r"_kernel\.march\(pe,", r"_kernel.march(2.0 * pe,")),
           ("tests/test_model_solver.py", "tests/test_model_cli.py", "tests/test_model_reference.py",
            "tests/test_chain_theory.py", "tests/test_model_compare_fit.py"),
           matches=2),          # the march and its second-order fallback
    Defect("model-SD-x1.3", "S_D x 1.3 in the model parameters (eq. 3.4, segregation_length)",
           "model/params.py",
           ((r"return C \* d \* math\.log\(r\)", "return 1.3 * C * d * math.log(r)"),),
           ("tests/test_model_params.py", "tests/test_model_cli.py", "tests/test_model_compare_fit.py",
            "tests/test_chain_theory.py")),
    Defect("ptv-SD-x1.3", "S_D x 1.3 in the PTV segregation estimator (measure_segregation)",
           "ptv/segregation.py",
           ((r"sd=float\(est\[2\]\)", "sd=1.3 * float(est[2])"),),
           ("tests/test_ptv_segregation.py", "tests/test_heapseg_pipeline.py")),
    Defect("ptv-D-x0.5", "D estimator x 0.5 (kinematics, the summary D of the MSD fit)",
           "ptv/fields.py",
           ((r'summary = \{"D": ([^,]+), "D_err"', r'summary = {"D": 0.5 * (\g<1>), "D_err"'),
            (r"(\n(\s*)D, D_err, c = fit\(pts\)\n)", r"\g<1>\g<2>D = 0.5 * D\n")),
           ("tests/test_ptv_fields.py", "tests/test_ptv_pipeline.py", "tests/test_synthetic_video.py")),
    Defect("ptv-us-x0.95", "u_s estimator x 0.95 (kinematics.surface_profiles)",
           "ptv/fields.py",
           ((r"us = float\(math\.exp\(coef\[0\]\)\)", "us = 0.95 * float(math.exp(coef[0]))"),),
           ("tests/test_ptv_fields.py", "tests/test_ptv_pipeline.py", "tests/test_synthetic_video.py")),
    Defect("imaging-cal-offset", "deposit calibration offset +0.05 (imaging.calibrate, c_light = s + 0.05)",
           "imaging/calibrate.py",
           ((r"return s\.copy\(\) if self\.curve is None else np\.polyval\(self\.curve, s\)",
             "return s.copy() + 0.05 if self.curve is None else np.polyval(self.curve, s) + 0.05"),),
           ("tests/test_imaging_calibrate.py", "tests/test_imaging_deposit.py", "tests/test_imaging_synthetic.py",
            "tests/test_imaging_cli.py", "tests/test_chain_theory.py")),
]


def copy_tree(src: Path, dst: Path) -> Path:
    """Copy the source tree (no venv, git, caches) and lay out an import root for it."""
    ignore = shutil.ignore_patterns(".venv", ".git", "__pycache__", "*.egg-info", ".pytest_cache",
                                    "demo", "build", "dist", "*.pyc")
    tree = dst / "tree"
    shutil.copytree(src, tree, ignore=ignore, symlinks=True)
    # heapseg.<pkg> lives in the top-level <pkg>/ folder: link it into the copy's heapseg/
    # so that the copy imports as installed, both from PYTHONPATH and from its own cwd
    for folder, sub in PACKAGES.items():
        (tree / "heapseg" / sub).symlink_to(Path("..") / folder, target_is_directory=True)
    return tree


def apply(defect: Defect, tree: Path) -> str:
    path = tree / defect.file
    text = path.read_text()
    for pat, rep in defect.patterns:
        new, n = re.subn(pat, rep, text)
        if n == defect.matches:
            path.write_text(new)
            return pat
    raise SystemExit(f"{defect.name}: none of its patterns matches {defect.file} exactly {defect.matches}x "
                     "(the source changed: update the defect)")


def run_tests(tree: Path, files, junit: Path, workers: str) -> tuple[dict, float]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["NUMBA_CACHE_DIR"] = str(tree.parent / "numba-cache")
    env.pop("PYTEST_ADDOPTS", None)
    probe = "import heapseg.model, heapseg.ptv, heapseg.imaging; print(heapseg.model.__file__, heapseg.ptv.__file__)"
    check = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, cwd=tree)
    if check.stdout.count(str(tree)) != 2:
        raise SystemExit(f"the copy does not shadow the install: {check.stdout.strip()} {check.stderr.strip()}")
    files = [f for f in files if (tree / f).exists()]
    t0 = time.time()
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", workers,
                    "--dist", "loadgroup", f"--junitxml={junit}", *files],
                   env=env, cwd=tree, capture_output=True, text=True)
    wall = time.time() - t0
    results = {}
    if junit.exists():
        for case in ET.parse(junit).getroot().iter("testcase"):
            nid = f"{case.get('classname')}::{case.get('name')}"
            failed = case.find("failure") is not None or case.find("error") is not None
            results[nid] = "failed" if failed else ("skipped" if case.find("skipped") is not None else "passed")
    return results, wall


def short(nid: str) -> str:
    mod, name = nid.split("::", 1)
    return f"{mod.split('.')[-1]}::{name}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=ROOT, help="source tree to copy (default: this one)")
    ap.add_argument("--only", nargs="*", help="defect names to run")
    ap.add_argument("--baseline", action="store_true", help="also run the selected files unmodified")
    ap.add_argument("--workers", default="2", help="pytest-xdist workers (default 2)")
    ap.add_argument("--markdown", type=Path, help="write the result table here too")
    args = ap.parse_args(argv)
    defects = [d for d in DEFECTS if not args.only or d.name in args.only]
    rows = []
    with tempfile.TemporaryDirectory(prefix="heapseg-mut-") as tmpd:
        tmp = Path(tmpd)
        base = {}
        if args.baseline:
            files = sorted({f for d in defects for f in d.tests})
            tree = copy_tree(args.tree, tmp / "baseline")
            base, wall = run_tests(tree, files, tmp / "baseline.xml", args.workers)
            bad = sorted(k for k, v in base.items() if v == "failed")
            print(f"baseline: {len(base)} tests, {len(bad)} failing, {wall:.0f} s", flush=True)
            for b in bad:
                print(f"  baseline failure: {short(b)}")
        for d in defects:
            tree = copy_tree(args.tree, tmp / d.name)
            apply(d, tree)
            res, wall = run_tests(tree, d.tests, tmp / f"{d.name}.xml", args.workers)
            failed = [k for k, v in res.items() if v == "failed" and base.get(k) != "failed"]
            failed.sort()
            physics = [k for k in failed if not RESOLUTION_ONLY.search(k)]
            rows.append((d, len(res), failed, physics, wall))
            print(f"{d.name}: {len(res)} tests run, {len(failed)} fail ({len(physics)} physics), {wall:.0f} s",
                  flush=True)
            for k in failed:
                print(f"    {short(k)}{'' if k in physics else '   (resolution only)'}")
    lines = ["| planted defect | tests run | fail | physics tests failing (first few) | caught |",
             "| --- | --- | --- | --- | --- |"]
    for d, n, failed, physics, _ in rows:
        shown = ", ".join(f"`{short(k)}`" for k in physics[:4]) + (f" + {len(physics) - 4} more" if len(physics) > 4 else "")
        lines.append(f"| {d.what} | {n} | {len(failed)} | {shown or '—'} | {'yes' if physics else '**no**'} |")
    lines += ["", "Every failing test, per defect:", ""]
    for d, n, failed, physics, wall in rows:
        lines.append(f"- **{d.name}** ({len(failed)} of {n}, {wall:.0f} s): "
                     + (", ".join(f"`{short(k)}`" + ("" if k in physics else " (resolution)") for k in failed) or "none"))
    table = "\n".join(lines)
    print()
    print(table)
    if args.markdown:
        args.markdown.write_text(table + "\n")
    return 0 if all(r[3] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
