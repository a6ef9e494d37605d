"""Benchmark: the fixed cost of ``heap-ptv track`` -- a warm 20-frame run as a whole process.

A 20-frame clip of 1200 x 500 PNG frames (a synthetic heap, d = 10 px, about 1900 beads)
is tracked by ``heap-ptv track`` as a user runs it, a fresh process each time, after one
warm-up run (compiled kernels cached on disk).  Printed:

- wall and CPU time (user + system of the process and its workers) of every run, the best
  and the median;
- a per-phase breakdown of one more run (wall and main-process CPU): interpreter, imports,
  the first frames located in the main process (surface, species model), the other frames
  (workers), kinematics and ``tracks.parquet``, the two figures, the rest;
- the imports of that run grouped by top-level package (``python -X importtime``);
- the plain trackpy alternative in a fresh process: ``import trackpy``, read the frames,
  ``tp.batch`` + ``tp.link`` + ``filter_stubs`` (no kinematics, no figures);
- with ``--cold``: first a run with an empty kernel cache (``NUMBA_CACHE_DIR``: the first
  run after an install) and whether it said on stderr that it was compiling.

    python benchmarks/bench_startup.py [--repeat 5] [--cold] [--workdir DIR] [--markdown PATH]

Run it on an idle machine: wall times on a shared one measure the other load too (the
CPU times much less so).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _markdown import Report, add_option  # noqa: E402
from _timers import WRAP, children_cpu as _children_cpu  # noqa: E402

D_PX = 10.0
N_FRAMES = 20


def make_clip(folder: Path) -> Path:
    """The 20-frame PNG clip (made once, kept in ``folder``)."""
    clip = folder / "clip"
    if clip.is_dir() and len(list(clip.glob("*.png"))) == N_FRAMES:
        return clip
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    y0 = 50.0
    v = HeapVideo(shape=(500, 1200), n_frames=N_FRAMES, D=0.05, seed=7,
                  surface=(10.0, y0, 1190.0, y0 + 1180 * math.tan(math.radians(20.0))))
    write_video(v, clip, "png", progress=False)
    return clip


def _track_cmd(clip: Path, out: Path) -> list[str]:
    exe = Path(sys.executable).with_name("heap-ptv")
    head = [str(exe)] if exe.exists() else [sys.executable, "-m", "heapseg.ptv"]
    return head + ["track", str(clip), "--diameter-px", str(D_PX), "--surface", "auto", "--out", str(out)]


def timed(cmd: list[str], env=None) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall and CPU seconds (the process and every descendant it waited for) of ``cmd``."""
    c0, t0 = _children_cpu(), time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:3])} failed:\n{r.stderr[-2000:]}")
    return wall, cpu, r


# The instrumented run: the same command in one process, with timers around the pipeline's steps.
PHASES = r"""
import json, sys, time
t0, c0 = time.perf_counter(), time.process_time()
from heapseg.ptv import pipeline as pl
from heapseg.ptv.cli import main
T = {"imports": [time.perf_counter() - t0, time.process_time() - c0]}
""" + WRAP + r"""wrap(pl, "_run", "locate + link")
wrap(pl.Tracker, "feed", "first frames (main process)")
wrap(pl, "_kinematics_of", "kinematics + tracks.parquet")
wrap(pl, "_plot_both", "figures")
import atexit
def report():  # (after the command's own exit handlers: registered before them)
    print(json.dumps(T), file=sys.stderr, flush=True)
atexit.register(report)
sys.argv[0] = "heap-ptv"
try:
    main()  # as the console script calls it (argv from sys.argv: the command line's exit path)
finally:
    T["total"] = [time.perf_counter() - t0, time.process_time() - c0]
"""

PLAIN = r"""
import json, sys, time
t0, c0 = time.perf_counter(), time.process_time()
T = {}
def lap(name):
    global t0, c0
    t, c = time.perf_counter(), time.process_time()
    T[name] = [t - t0, c - c0]
    t0, c0 = t, c
import trackpy as tp
lap("import trackpy")
from heapseg.frames import open_video
frames = [img for _, img in open_video(sys.argv[1]).frames()]
lap("read frames")
tp.quiet()
d = float(sys.argv[2])
f = tp.batch(frames, int(round(d)) | 1, separation=0.7 * d, processes=1)
lap("tp.batch (locate)")
try:
    tr = tp.link(f, 0.6 * d, memory=0)
except tp.SubnetOversizeException:
    tr = tp.link(f, 0.6 * d, memory=0, adaptive_stop=0.1 * d)
tr = tp.filter_stubs(tr, 3)
lap("tp.link + filter_stubs")
T["features"] = [float(len(f) / len(frames)), 0.0]
print(json.dumps(T), file=sys.stderr)
"""


def _last_json(stderr: str) -> dict:
    for line in reversed(stderr.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise SystemExit(f"no timings in the output:\n{stderr[-2000:]}")


def import_groups(clip: Path, out: Path) -> list[tuple[str, float]]:
    """Cumulative import time (s) of each top-level package in one ``heap-ptv track`` run."""
    cmd = [sys.executable, "-X", "importtime", "-m", "heapseg.ptv"] + _track_cmd(clip, out)[-8:]
    r = subprocess.run(cmd, capture_output=True, text=True)
    groups: dict[str, float] = {}
    for line in r.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cum, name = line.split("|")
        if name.startswith("  "):  # only the outermost imports: their cumulative time
            continue
        try:
            us = float(cum)
        except ValueError:
            continue  # the header
        top = name.strip().split(".")[0]
        groups[top] = groups.get(top, 0.0) + us / 1e6
    return sorted(groups.items(), key=lambda kv: -kv[1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="warm runs timed (default 5)")
    ap.add_argument("--cold", action="store_true", help="first time a run with an empty kernel cache")
    ap.add_argument("--workdir", default=None, help="where the clip and outputs go (default: a temp folder)")
    add_option(ap)
    a = ap.parse_args(argv)
    rep = Report("bench_startup.py", "Fixed cost of heap-ptv track: a warm 20-frame run as a whole process",
                 f"{N_FRAMES} frames 1200x500 PNG, d = {D_PX:g} px; a fresh process per run after one warm-up. "
                 "Wall times on a shared machine include the other load; CPU times much less so.")
    work = Path(a.workdir) if a.workdir else Path(tempfile.gettempdir()) / "heapseg_bench_startup"
    work.mkdir(parents=True, exist_ok=True)
    clip = make_clip(work)
    out = work / "out"
    cmd = _track_cmd(clip, out)
    print(f"clip: {N_FRAMES} frames 1200x500 PNG in {clip}; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}")
    if a.cold:
        cache = Path(tempfile.mkdtemp(prefix="numba_cache_"))
        try:
            w, c, r = timed(cmd, env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
        finally:
            shutil.rmtree(cache, ignore_errors=True)
        said = [ln for ln in r.stderr.splitlines() if "compiling" in ln]
        print(f"cold kernel cache (first run after install): wall {w:.2f} s, CPU {c:.2f} s; "
              f"stderr said: {said[0] if said else '(nothing)'}")
        rep.text(f"Cold kernel cache (first run after install): wall {w:.2f} s, CPU {c:.2f} s.")
    timed(cmd)  # warm-up: the kernels in the cache, the files in the page cache
    runs = [timed(cmd)[:2] for _ in range(max(1, a.repeat))]
    walls, cpus = [r[0] for r in runs], [r[1] for r in runs]
    print(f"\nheap-ptv track, warm, {len(runs)} runs (process + workers):")
    print("  wall  " + "  ".join(f"{w:5.2f}" for w in walls) + f"   best {min(walls):.2f} s, median {statistics.median(walls):.2f} s")
    print("  CPU   " + "  ".join(f"{c:5.2f}" for c in cpus) + f"   best {min(cpus):.2f} s, median {statistics.median(cpus):.2f} s")
    rep.table(["heap-ptv track, warm", "runs", "best s", "median s"],
              [["wall", len(runs), f"{min(walls):.2f}", f"{statistics.median(walls):.2f}"],
               ["CPU (process + workers)", len(runs), f"{min(cpus):.2f}", f"{statistics.median(cpus):.2f}"]])

    w0, c0, _ = timed([sys.executable, "-c", "pass"])
    w, c, r = timed([sys.executable, "-c", PHASES] + cmd[-8:])
    T = _last_json(r.stderr)
    total = T.pop("total")
    first = T.pop("first frames (main process)")
    run = T["locate + link"]
    rows = [("interpreter start-up", [w0, c0]), ("imports (cli, pipeline)", T["imports"]),
            ("first frames, main process (surface, species, numba start-up)", first),
            ("other frames (workers) + linking", [run[0] - first[0], run[1] - first[1]]),
            ("kinematics + tracks.parquet", T["kinematics + tracks.parquet"]), ("figures", T["figures"])]
    known = sum(v[0] for k, v in rows[1:])
    rows.append(("rest (video open, output folder, exit)", [w - w0 - known, float("nan")]))
    print(f"\none instrumented run: wall {w:.2f} s (in-process {total[0]:.2f} s), CPU {c:.2f} s "
          f"(main process {total[1]:.2f} s)")
    print(f"  {'phase':<64} {'wall s':>7} {'CPU s':>7}  (CPU: main process)")
    for k, v in rows:
        print(f"  {k:<64} {v[0]:7.2f} {v[1]:7.2f}")
    rep.table(["phase", "wall s", "CPU s (main process)"], [[k, f"{v[0]:.2f}", f"{v[1]:.2f}"] for k, v in rows],
              caption=f"One instrumented run: wall {w:.2f} s, CPU {c:.2f} s:")

    print("\nimports of one run (python -X importtime, cumulative per top-level package):")
    groups = import_groups(clip, out)
    shown = [(k, v) for k, v in groups if v >= 0.01]
    print("  " + ", ".join(f"{k} {v:.2f}" for k, v in shown[:12])
          + f"; total {sum(v for _, v in groups):.2f} s")

    w, c, r = timed([sys.executable, "-c", PLAIN, str(clip), str(D_PX)])
    P = _last_json(r.stderr)
    nf = P.pop("features")[0]
    print(f"\nplain trackpy (import, read, tp.batch + tp.link; no kinematics, no figures), one process: "
          f"wall {w:.2f} s, CPU {c:.2f} s, {nf:.0f} features/frame")
    for k, v in P.items():
        print(f"  {k:<64} {v[0]:7.2f} {v[1]:7.2f}")
    rep.text(f"Plain trackpy on the same frames (import, read, tp.batch + tp.link; no kinematics, no figures), "
             f"one process: wall {w:.2f} s, CPU {c:.2f} s.")
    rep.write(a.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
