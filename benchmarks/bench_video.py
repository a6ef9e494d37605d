"""Per-frame cost of a synthetic heap-flow video (kinematics, rendering, writing) and its memory.

Run: ``python benchmarks/bench_video.py [--frames N] [--markdown PATH]``.  Prints milliseconds per
frame for the default 540x1000 video (~3000 beads) and, as the obvious
alternative to streaming, the peak memory of holding all frames in a list.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

from _markdown import Report, add_option
from heapseg.synthetic.flow import HeapFlow
from heapseg.synthetic.video import HeapVideo
from heapseg.synthetic.writers import write_video


def per_frame(fn, n):
    t = time.perf_counter()
    fn(n)
    return 1e3 * (time.perf_counter() - t) / n


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=100)
    add_option(ap)
    args = ap.parse_args(argv)
    n = args.frames
    v = HeapVideo(n_frames=max(n, 2), D=0.056, sd=0.5, seed=1)
    st = next(v.states(0, 1))
    print(f"video {v.shape[1]}x{v.shape[0]}, {st.x.size} beads ({int(st.flowing.sum())} flowing), {n} frames")

    def steps(relax):
        def run(k):
            f = HeapFlow(HeapVideo(n_frames=max(n, 2), D=0.056, sd=0.5, seed=1, relax=relax).flow_params)
            for _ in range(k):
                f.step()
        return run

    t_kin = per_frame(steps(True), n)
    t_kin0 = per_frame(steps(False), n)
    t_all = per_frame(lambda k: [None for _ in v.frames(0, k)], n)
    print(f"kinematics, relaxation on : {t_kin:7.2f} ms/frame")
    print(f"kinematics, relaxation off: {t_kin0:7.2f} ms/frame  (relaxation costs x{t_kin / t_kin0:.1f})")
    print(f"kinematics + rendering    : {t_all:7.2f} ms/frame  (rendering {100 * (1 - t_kin / t_all):.0f} % of it)")
    with tempfile.TemporaryDirectory() as d:
        t_w = per_frame(lambda k: write_video(v, Path(d) / "v.avi", "avi", stop=k,
                                              trajectories=Path(d) / "t.csv.gz", progress=False), n)
    print(f"+ FFV1 AVI + trajectories : {t_w:7.2f} ms/frame")

    def peak(gen):
        tracemalloc.start()
        gen()
        p = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return p / 1e6
    k = min(n, 60)
    stream = peak(lambda: [None for _ in v.frames(0, k)])
    held = peak(lambda: list(v.frames(0, k)))
    print(f"peak memory, {k} frames: streaming {stream:.1f} MB, list of frames {held:.1f} MB "
          f"(x{held / stream:.1f}; grows with the frame count, streaming does not)")
    rep = Report("bench_video.py", "Synthetic heap-flow video: cost per frame and memory",
                 f"Video {v.shape[1]}x{v.shape[0]} px, {st.x.size} beads, {n} frames, wall time, one process.")
    rep.table(["stage", "ms/frame"],
              [["kinematics, relaxation on", f"{t_kin:.2f}"],
               ["kinematics, relaxation off", f"{t_kin0:.2f}"],
               ["kinematics + rendering", f"{t_all:.2f}"],
               ["+ FFV1 AVI + trajectories", f"{t_w:.2f}"]])
    rep.table(["frames held", "streaming MB", "list of frames MB"],
              [[k, f"{stream:.1f}", f"{held:.1f}"]], caption=f"Peak memory (tracemalloc), {k} frames:")
    rep.write(args.markdown)


if __name__ == "__main__":
    main()
