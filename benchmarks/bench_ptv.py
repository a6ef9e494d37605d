"""Benchmark: ``heap-ptv track`` against the plain trackpy pipeline, same frames, same process.

Plain pipeline = what a user would write: read the frames, ``trackpy.batch`` on every
frame (default band pass; ``separation = 0.7 d`` because the default ``d + 1`` drops three
beads in four in a dense layer), then ``trackpy.link`` with a search range that covers
the surface speed (0.6 d here; with ``adaptive_stop`` only if plain linking raises
``SubnetOversizeException``) and ``filter_stubs``.  Both are scored against the synthetic truth:
the fraction of correctly linked displacements and the RMS error of u_s(x) (the
plain tracks are analysed with the same ``kinematics`` code, in the true surface
frame, so only tracking differs).  Peak memory of ``ptv.track`` is measured in fresh
subprocesses for two video lengths.

Scaling (``--scaling``; ``--scaling-only`` skips the rest): whole
``heap-ptv track`` processes on a 1200x600 FFV1 clip (~2000 beads, d = 10 px) at two
lengths, each in ``--segment-frames`` segments, with 1 and 2 workers, and whole plain-trackpy
processes (``tp.batch(processes=N)`` + ``tp.link`` + ``filter_stubs``) on the same frames.  A
run's wall time is modelled as ``T(n) = T0 + n / R``: the *fixed cost* ``T0`` (process start,
imports, cached-kernel loading, set-up, figures) and the *steady throughput* ``R`` come from
the two lengths.  One instrumented in-process run splits the per-frame cost into the workers'
decode + locate + link and the main process's serial part (stitching, kinematics,
``tracks.parquet``), which gives the scaling model (Amdahl) for more cores.

    python benchmarks/bench_ptv.py [--frames 200] [--long-frames 500] [--repeat 2] [--memory-frames 100,300,1000] [--workdir DIR]
    python benchmarks/bench_ptv.py --scaling-only [--scaling-frames 300,600] [--segment-frames 150]

Either with ``--markdown PATH``: the result tables as markdown too (for benchmarks/README.md).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _markdown import Report, add_option  # noqa: E402
from _timers import WRAP, children_cpu as _children_cpu  # noqa: E402

D_PX = 10.0


def _cpu() -> float:
    """CPU seconds of this process and its finished children (user + system)."""
    a, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + c.ru_utime + c.ru_stime


def make_video(folder: Path, n_frames: int, tall: bool = False, trajectories: bool = True) -> dict:
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    folder.mkdir(parents=True, exist_ok=True)
    if (folder / "truth.json").exists():
        return json.loads((folder / "truth.json").read_text())
    kw = dict(n_frames=n_frames, D=0.05, seed=7)
    if tall:  # long videos: start lower so that the rising surface stays in view
        y0 = 220.0
        kw.update(shape=(720, 1000), surface=(10.0, y0, 990.0, y0 + 980 * math.tan(math.radians(20))))
    v = HeapVideo(**kw)
    write_video(v, folder / "video.avi", "avi",
                trajectories=folder / "trajectories.csv.gz" if trajectories else None, progress=False)
    t = v.truth()
    (folder / "truth.json").write_text(json.dumps(t))
    return t


def score(tracks: pd.DataFrame, traj: pd.DataFrame) -> float:
    """Fraction of linked displacements whose two detections are the same true particle."""
    tid = np.full(len(tracks), -1)
    tracks = tracks.reset_index(drop=True)
    for f, g in tracks.groupby("frame"):
        t = traj[traj.frame == f]
        dd, ii = cKDTree(t[["x", "y"]].to_numpy()).query(g[["x", "y"]].to_numpy())
        tid[g.index] = np.where(dd < 3.0, t["id"].to_numpy()[ii], -1)
    o = np.lexsort((tracks["frame"].to_numpy(), tracks["particle"].to_numpy()))
    p, fr, ti = tracks["particle"].to_numpy()[o], tracks["frame"].to_numpy()[o], tid[o]
    same = (p[1:] == p[:-1]) & (np.diff(fr) == 1)
    ok = (ti[1:] == ti[:-1]) & (ti[1:] >= 0)
    return float(ok[same].mean()), int(same.sum())


def us_error(tracks_xy: pd.DataFrame, truth: dict) -> float:
    """RMS error of u_s(x) over u_s0, tracks analysed in the true rising surface frame."""
    from heapseg.geometry import Surface
    from heapseg.kinematics import Bins, compute_kinematics

    s = Surface.from_points(truth["surface"])
    xs, zs = s.to_surface(tracks_xy["x"].to_numpy(), tracks_xy["y"].to_numpy())
    t = pd.DataFrame({"frame": tracks_xy["frame"].to_numpy(), "particle": tracks_xy["particle"].to_numpy(),
                      "xs": xs, "zs": zs - truth["rise_velocity_px_per_frame"] * tracks_xy["frame"].to_numpy()})
    kin = compute_kinematics(t, D_PX, 1.0, Bins(), L_surface=s.length)
    p = kin.profiles
    tru = truth["us_inlet_px_per_frame"] * (1 - p["x"] / truth["L_px"])
    return float(np.sqrt(np.mean((p["u_s"] - tru) ** 2)) / truth["us_inlet_px_per_frame"])


def run_plain(video_path: Path, n: int):
    import trackpy as tp

    from heapseg.frames import open_video

    tp.quiet()
    c0 = _cpu()
    t0 = time.perf_counter()  # reading the frames counts, as it does for heap-ptv
    frames = [img for _, img in open_video(video_path, f"0:{n}").frames()]
    # a dense layer: separation below the diameter (the default d + 1 would drop 3 in 4 beads)
    f = tp.batch(frames, 11, separation=0.7 * D_PX, processes=1)
    try:
        tr = tp.link(f, 0.6 * D_PX, memory=0)
        note = "tp.link(search_range=0.6 d)"
    except tp.SubnetOversizeException:
        tr = tp.link(f, 0.6 * D_PX, memory=0, adaptive_stop=0.1 * D_PX)
        note = "tp.link(search_range=0.6 d, adaptive_stop=0.1 d) (plain raised SubnetOversizeException)"
    tr = tp.filter_stubs(tr, 3)
    dt = time.perf_counter() - t0
    run_plain.cpu = _cpu() - c0
    return tr.reset_index(drop=True), dt, note


def run_ptv(video_path: Path, n: int, out: Path, workers: int = 2):
    from heapseg.ptv import TrackParams, track

    c0 = _cpu()
    t0 = time.perf_counter()
    track(video_path, D_PX, out, surface="auto", frames=f"0:{n}",
          params=TrackParams(D_PX, workers=workers), progress=False)
    dt = time.perf_counter() - t0
    run_ptv.cpu = _cpu() - c0
    return pd.read_parquet(out / "tracks.parquet"), dt, json.loads((out / "kinematics.json").read_text())


def fastest(video_path: Path, n: int, out: Path, repeat: int):
    """Both pipelines timed ``repeat`` times, alternately; each one's fastest run
    ``(tracks, seconds, extra)`` (the tracks are the same in every run)."""
    best_ptv = best_plain = (None, math.inf, None)
    cpu = {}
    for _ in range(max(1, repeat)):
        r = run_ptv(video_path, n, out)
        if r[1] < best_ptv[1]:
            best_ptv, cpu["ptv"] = r, run_ptv.cpu
        r = run_plain(video_path, n)
        if r[1] < best_plain[1]:
            best_plain, cpu["plain"] = r, run_plain.cpu
    run_ptv.cpu, run_plain.cpu = cpu["ptv"], cpu["plain"]  # the CPU of the runs reported
    return best_ptv, best_plain


def peak_memory(video_path: Path, n: int, out: Path) -> tuple[float, float]:
    """Peak resident memory (MB) of a fresh process running ``ptv.track`` on n frames.

    Main process: ``VmHWM`` of /proc/self/status (a fresh address space after exec;
    ``ru_maxrss`` would carry over the parent's peak).  Workers: ``ru_maxrss`` of the
    largest child (which includes what they share with the main process at fork).
    """
    code = (f"import resource, sys; sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r});"
            f"from heapseg.ptv.run import track;"
            f"track({str(video_path)!r}, {D_PX}, {str(out)!r}, frames='0:{n}', progress=False);"
            f"hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1];"
            f"c = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss;"
            f"print(hwm, c)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    r, c = map(float, res.stdout.split()[-2:])
    return r / 1024, c / 1024


# --- fixed cost and steady throughput, 1 and 2 workers -----------------------------------

def make_clip(folder: Path, n_frames: int) -> Path:
    """A 1200x600 FFV1 clip of ``n_frames`` (made once, kept in ``folder``; the surface starts
    100 px down so that it can rise for ~900 frames)."""
    clip = folder / f"clip_{n_frames}.avi"
    if clip.is_file():
        return clip
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    folder.mkdir(parents=True, exist_ok=True)
    y0 = 100.0
    v = HeapVideo(shape=(600, 1200), n_frames=n_frames, D=0.05, seed=7,
                  surface=(10.0, y0, 1190.0, y0 + 1180 * math.tan(math.radians(20.0))))
    write_video(v, clip, "avi", progress=False)
    return clip


def _timed(cmd, env=None):
    """Wall and CPU seconds (the process and every descendant it waited for) of ``cmd``."""
    c0, t0 = _children_cpu(), time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd[:4]))} failed:\n{r.stderr[-2000:]}")
    return wall, cpu, r


def _ptv_cmd(clip, n, out, workers, seg):
    exe = Path(sys.executable).with_name("heap-ptv")
    head = [str(exe)] if exe.exists() else [sys.executable, "-m", "heapseg.ptv"]
    return head + ["track", str(clip), "--diameter-px", str(D_PX), "--surface", "auto", "--frames", f"0:{n}",
                   "--workers", str(workers), "--segment-frames", str(seg), "--out", str(out)]


PLAIN_PROCESS = r"""
import sys, time
import trackpy as tp
from heapseg.frames import open_video
tp.quiet()
n, d, procs = int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
frames = [img for _, img in open_video(sys.argv[1], f"0:{n}").frames()]
f = tp.batch(frames, int(round(d)) | 1, separation=0.7 * d, processes=procs)
try:
    tr = tp.link(f, 0.6 * d, memory=0)
except tp.SubnetOversizeException:
    tr = tp.link(f, 0.6 * d, memory=0, adaptive_stop=0.1 * d)
tr = tp.filter_stubs(tr, 3)
print(len(f) / n)
"""

# one heap-ptv track in this process with timers around its steps (the serial share)
PHASES = r"""
import json, sys, time
from heapseg.ptv import pipeline as pl, segments as sg
T = {}
""" + WRAP + r"""wrap(sg, "_pool", "segments in the workers")
wrap(sg, "stitch", "stitch")
wrap(pl, "_kinematics_of", "kinematics + tracks.parquet")
wrap(pl, "_plot_both", "figures")
clip, n, out, workers, seg = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
w, c = time.perf_counter(), time.process_time()
pl.track(clip, 10.0, out, frames=f"0:{n}", params=pl.TrackParams(10.0, workers=workers), progress=False,
         segment_frames=seg)
T["track (in process)"] = [time.perf_counter() - w, time.process_time() - c]
from heapseg.frames import open_video
w, c = time.perf_counter(), time.process_time()
k = sum(1 for _ in open_video(clip, f"0:{n}").frames())
T["decode only"] = [time.perf_counter() - w, time.process_time() - c]
print(json.dumps(T))
"""


def _fit(n1, t1, n2, t2):
    """``T(n) = T0 + n / R`` through two runs: (T0 s, per-frame s)."""
    per = (t2 - t1) / (n2 - n1)
    return t1 - n1 * per, per


def scaling(work: Path, lengths: tuple[int, int], seg: int, repeat: int = 2, rep: Report | None = None) -> None:
    from heapseg.ptv.parallel.plan import OVERLAP, plan

    n1, n2 = lengths
    clip = make_clip(work / "scaling", n2)
    for n in (n1, n2):
        if len(plan(n, 2, seg)) < 2:
            raise SystemExit(f"--scaling-frames {n}: needs at least two segments of --segment-frames {seg}")
    # warm: kernels compiled and cached, files in the page cache
    _timed(_ptv_cmd(clip, 40, work / "scaling" / "warm", 2, seg))
    _timed([sys.executable, "-c", PLAIN_PROCESS, str(clip), "5", str(D_PX), "1"])
    py = _timed([sys.executable, "-c", "pass"])[0]
    imp = _timed([sys.executable, "-c", "import heapseg.ptv.run, heapseg.ptv.locate, heapseg.ptv.link, "
                                        "heapseg.ptv.parallel, matplotlib.figure"])[0] - py
    imp_tp = _timed([sys.executable, "-c", "import trackpy"])[0] - py
    rows = []

    def best(cmd, k):  # the fastest of k runs (other load on the machine only adds)
        runs = [_timed(cmd) for _ in range(k)]
        return min(r[0] for r in runs), min(r[1] for r in runs)

    for w in (1, 2):
        t = {n: best(_ptv_cmd(clip, n, work / "scaling" / f"out_{w}_{n}", w, seg), repeat) for n in (n1, n2)}
        rows.append((f"heap-ptv track --workers {w}", w, *_fit(n1, t[n1][0], n2, t[n2][0]),
                     *_fit(n1, t[n1][1], n2, t[n2][1])))
    for w in (1, 2):
        t = {n: best([sys.executable, "-c", PLAIN_PROCESS, str(clip), str(n), str(D_PX), str(w)], 1) for n in (n1, n2)}
        rows.append((f"trackpy batch(processes={w}) + link", w, *_fit(n1, t[n1][0], n2, t[n2][0]),
                     *_fit(n1, t[n1][1], n2, t[n2][1])))
    print(f"\nfixed cost and steady throughput: 1200x600 FFV1 clip, d = {D_PX:g} px, runs of {n1} and {n2} frames "
          f"as whole processes (segments of {seg} frames + {OVERLAP} warm-up), T(n) = T0 + n/R")
    print(f"  interpreter start {py:.2f} s; imports of heap-ptv track {imp:.2f} s; import trackpy {imp_tp:.2f} s (wall)")
    print(f"{'':<38}{'T0 wall s':>10}{'frames/s':>10}{'T0 CPU s':>10}{'CPU ms/fr':>10}")
    for name, w, t0, per, c0, cper in rows:
        print(f"{name:<38}{t0:>10.2f}{1 / per:>10.1f}{c0:>10.2f}{cper * 1e3:>10.1f}")
    by = {(r[0].startswith("heap"), r[1]): r for r in rows}
    for w in (1, 2):
        a, b = by[(True, w)], by[(False, w)]
        print(f"  {w} worker(s): heap-ptv / trackpy throughput {b[3] / a[3]:.2f}x, fixed cost {a[2]:.2f} vs {b[2]:.2f} s")
    s12 = by[(True, 1)][3] / by[(True, 2)][3]
    print(f"  heap-ptv 2 workers / 1 worker throughput: {s12:.2f}x")
    # the serial share, one instrumented run with 2 workers
    r = subprocess.run([sys.executable, "-c", PHASES, str(clip), str(n2), str(work / "scaling" / "phases"), "2", str(seg)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(r.stderr[-2000:])
    T = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"  one {n2}-frame run in process, 2 workers (wall s / main-process CPU s):")
    for k, (wl, cp) in T.items():
        print(f"    {k:<34}{wl:>8.2f}{cp:>8.2f}")
    # model: per frame = serial (main) + parallel (decode + locate + link, with the warm-up share) / N
    serial = (T.get("stitch", [0, 0])[1] + T.get("kinematics + tracks.parquet", [0, 0])[1]) / n2
    # (the extra frames from n1 to n2 bring their segments' extra warm-ups with them)
    warm = 1 + OVERLAP * (len(plan(n2, 2, seg)) - len(plan(n1, 2, seg))) / (n2 - n1)
    par1 = by[(True, 1)][5] - serial  # CPU per frame of one worker, warm-up included
    dec = T["decode only"][1] / n2
    f = serial / (serial + par1)
    print(f"  model (CPU per frame): decode {dec * 1e3:.1f} ms + locate/link {(par1 / warm - dec) * 1e3:.1f} ms in a "
          f"worker (x{warm:.3f} for the warm-ups here), serial in the main process {serial * 1e3:.2f} ms "
          f"(stitch {T.get('stitch', [0, 0])[1] / n2 * 1e3:.2f} ms); serial fraction {f:.4f}")
    w0 = par1 / warm  # without warm-ups
    for cores in (1, 2, 16):
        # default layout on a long video: 1000-frame segments (or shorter, one per worker), 20-frame warm-ups
        per = serial + w0 * (1 + OVERLAP / 1000) / cores
        print(f"    {cores:>2} cores, long video, default segments: {1 / per:7.1f} frames/s of CPU-bound throughput "
              f"(speed-up {(serial + w0) / per:.2f}x over one core; Amdahl limit {1 + w0 / serial:.0f}x)")
    print(f"    here, 2 workers: measured {1 / by[(True, 2)][3]:.1f} frames/s wall, "
          f"{2 / by[(True, 2)][5]:.1f} frames/s if both cores were ours (CPU); predicted {1 / (serial + par1 / 2):.1f}")
    if rep is not None:
        rep.table(["whole process", "fixed cost T0 wall s", "frames/s", "T0 CPU s", "CPU ms/frame"],
                  [[name, f"{t0:.2f}", f"{1 / per:.1f}", f"{c0:.2f}", f"{cper * 1e3:.1f}"]
                   for name, w, t0, per, c0, cper in rows],
                  caption=f"Fixed cost and steady throughput, T(n) = T0 + n/R: 1200x600 FFV1 clip, d = {D_PX:g} px, "
                          f"runs of {n1} and {n2} frames in segments of {seg}:")
        rep.text(f"Scaling model (CPU per frame): decode {dec * 1e3:.1f} ms + locate/link "
                 f"{(par1 / warm - dec) * 1e3:.1f} ms in a worker, serial {serial * 1e3:.2f} ms in the main "
                 f"process; serial fraction {f:.4f}, so "
                 + ", ".join(f"{1 / (serial + w0 * (1 + OVERLAP / 1000) / c):.0f} frames/s on {c} cores"
                             for c in (1, 2, 16)) + f" (Amdahl limit {1 + w0 / serial:.0f}x).")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200, help="frames for the throughput comparison")
    ap.add_argument("--memory-frames", default="100,300,1000", help="video lengths for the peak-memory check")
    ap.add_argument("--long-frames", type=int, default=500,
                    help="frames of the long video for a second throughput comparison (0: skip)")
    ap.add_argument("--workdir", default=None, help="folder for the synthetic videos (kept; default a temp dir)")
    ap.add_argument("--repeat", type=int, default=2,
                    help="time each pipeline this many times, alternating, and keep each one's fastest run "
                         "(a shared machine's load otherwise decides the ratio)")
    ap.add_argument("--scaling", action="store_true", help="also the fixed cost / throughput split, 1 and 2 workers")
    ap.add_argument("--scaling-only", action="store_true", help="only the fixed cost / throughput split")
    ap.add_argument("--scaling-frames", default="300,600", help="the two run lengths of the split")
    ap.add_argument("--segment-frames", type=int, default=150, help="segment length in the split's runs")
    ap.add_argument("--render-only", action="store_true", help="only make the scaling clip (kept in --workdir)")
    add_option(ap)
    args = ap.parse_args(argv)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_ptv_"))
    rep = Report("bench_ptv.py", "heap-ptv track against plain trackpy batch + link")
    if args.scaling or args.scaling_only or args.render_only:
        n1, n2 = (int(v) for v in args.scaling_frames.split(","))
        if args.render_only:
            print(make_clip(work / "scaling", n2))
            return
        scaling(work, (n1, n2), args.segment_frames, args.repeat, rep)
        if args.scaling_only:
            rep.write(args.markdown)
            return
    mem_n = [int(v) for v in args.memory_frames.split(",") if v]
    print(f"workdir {work}")
    truth = make_video(work / "short", args.frames)
    video = work / "short" / "video.avi"
    traj = pd.read_csv(work / "short" / "trajectories.csv.gz")
    n = args.frames
    # warm-up: imports and numba compilation of both pipelines happen outside the timings
    run_ptv(video, 12, work / "out_warm")
    run_plain(video, 3)
    (tr_ptv, t_ptv, kin), (tr_plain, t_plain, note) = fastest(video, n, work / "out_ptv", args.repeat)
    a_ptv, n_ptv = score(tr_ptv, traj)
    a_plain, n_plain = score(tr_plain, traj)
    e_ptv, e_plain = us_error(tr_ptv, truth), us_error(tr_plain, truth)
    print(f"\n{n} frames of {truth['shape'][1]}x{truth['shape'][0]} px, ~{len(traj) // n} beads in view, "
          f"u_s0 = {truth['us_inlet_px_per_frame'] / D_PX:.2f} d/frame")
    print(f"{'pipeline':<44}{'frames/s':>10}{'links':>10}{'correct':>10}{'u_s RMS':>10}")
    print(f"{'heap-ptv track (full: + kinematics, figures)':<44}{n / t_ptv:>10.2f}{n_ptv:>10d}"
          f"{a_ptv:>10.4f}{e_ptv:>10.4f}")
    print(f"{'plain trackpy batch + link':<44}{n / t_plain:>10.2f}{n_plain:>10d}{a_plain:>10.4f}{e_plain:>10.4f}")
    print(f"  plain linking: {note}")
    print(f"speed ratio heap-ptv / plain = {t_plain / t_ptv:.2f}x")
    c_ptv, c_plain = run_ptv.cpu, run_plain.cpu
    print(f"CPU per frame: heap-ptv {c_ptv / n * 1e3:.1f} ms (all processes), plain {c_plain / n * 1e3:.1f} ms; "
          f"on two otherwise idle cores at most {2 * c_plain / c_ptv:.2f}x "
          f"(plain CPU / (heap-ptv CPU / 2); the wall-clock ratio above depends on the load)")
    print(f"heap-ptv kinematics: us_inlet {kin['us_inlet']:.3f} (truth {truth['us_inlet_px_per_frame']}), "
          f"delta {kin['delta']:.1f} ({truth['delta_px']}), k {kin['k']:.2f} ({truth['k']}), "
          f"rise {kin['rise_velocity']:.4f} ({truth['rise_velocity_px_per_frame']:.4f})")
    rows = [["heap-ptv track (full: + kinematics, figures)", f"{n / t_ptv:.2f}", n_ptv, f"{a_ptv:.4f}", f"{e_ptv:.4f}",
             f"{c_ptv / n * 1e3:.1f}"],
            ["plain trackpy batch + link", f"{n / t_plain:.2f}", n_plain, f"{a_plain:.4f}", f"{e_plain:.4f}",
             f"{c_plain / n * 1e3:.1f}"]]
    big = max(mem_n + [args.long_frames])
    if mem_n or args.long_frames:
        make_video(work / "long", big, tall=True, trajectories=False)
    if args.long_frames:
        nl = args.long_frames
        lv = work / "long" / "video.avi"
        lt = json.loads((work / "long" / "truth.json").read_text())
        (trl_ptv, tl_ptv, _), (trl_plain, tl_plain, _) = fastest(lv, nl, work / "out_long", args.repeat)
        print(f"\nlong video, {nl} frames of 1000x720 px (rising surface): heap-ptv {nl / tl_ptv:.2f} frames/s, "
              f"plain {nl / tl_plain:.2f} frames/s, ratio {tl_plain / tl_ptv:.2f}x; "
              f"u_s RMS heap-ptv {us_error(trl_ptv, lt):.4f}, plain {us_error(trl_plain, lt):.4f}")
        rows += [[f"heap-ptv track, long video ({nl} frames 1000x720)", f"{nl / tl_ptv:.2f}", "", "",
                  f"{us_error(trl_ptv, lt):.4f}", ""],
                 [f"plain trackpy, long video ({nl} frames 1000x720)", f"{nl / tl_plain:.2f}", "", "",
                  f"{us_error(trl_plain, lt):.4f}", ""]]
    rep.table(["pipeline", "frames/s (wall)", "links", "correct", "u_s RMS", "CPU ms/frame"], rows,
              caption=f"{n} frames of {truth['shape'][1]}x{truth['shape'][0]} px, ~{len(traj) // n} beads in view; "
                      f"fastest of {args.repeat} alternating runs, in process. Ratio heap-ptv / plain "
                      f"{t_plain / t_ptv:.2f}x.")
    mem = []
    if mem_n:
        for m in mem_n:
            r, c = peak_memory(work / "long" / "video.avi", m, work / f"out_mem_{m}")
            print(f"peak memory, ptv.track on {m:>5d} frames: main {r:7.1f} MB, largest worker {c:7.1f} MB")
            mem.append([m, f"{r:.1f}", f"{c:.1f}"])
    if mem:
        rep.table(["frames", "main process MB", "largest worker MB"], mem, caption="Peak memory of ptv.track:")
    rep.write(args.markdown)


if __name__ == "__main__":
    main()
