"""Benchmark: ``synthetic.render.render_frame`` vs a per-particle Python loop.

A 1000 x 500 frame with ~3000 beads (d = 10 px, +-10 %) from a dense packing.
Compared in the same process:

* ``render_frame``: all beads' patches at once (numpy broadcasting + bincount),
  with the camera preset (noise, blur, gradient, vignette) at the default
  ``supersample=1`` and at 2, and an ideal camera;
* ``loop-numpy``: the same shading model, one bead at a time in a Python loop
  (a patch per bead, painted into the frame) -- the obvious alternative;
* ``loop-cv2``: ``cv2.circle`` per bead, anti-aliased flat discs without any
  shading (a lower bound for a loop that draws something).

Run: ``python benchmarks/bench_render.py [--repeat N] [--markdown PATH]``; prints ms/frame and
ratios (``--markdown``: the same table as markdown, for benchmarks/README.md).
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np

from _markdown import Report, add_option
from heapseg.synthetic.packing import pack_discs
from heapseg.synthetic.render import MATERIALS, RenderStyle, _shade, finish_frame, render_frame


def beads(n_target=3000, seed=0):
    p = pack_discs((0, 0, 999, 499), 10.0, 0.10, rng=seed)
    keep = np.random.default_rng(seed).permutation(len(p))[:n_target]
    light = np.random.default_rng(seed + 1).random(keep.size) < 0.5
    return p.x[keep], p.y[keep], p.diameter[keep], light


def loop_numpy(shape, x, y, d, light, style):
    """Per-bead loop with the same shading (no supersampling), painted in order."""
    h, w = shape
    frame = np.full((h, w), style.background, dtype=np.float32)
    lvec = style.light.astype(np.float32)
    half = lvec + np.float32([0, 0, 1])
    half /= np.linalg.norm(half)
    for cx, cy, di, lt in zip(x, y, d, light):
        mat = MATERIALS["ceramic" if lt else "steel"]
        r = 0.5 * di
        j0, j1 = max(int(math.floor(cx - r - 1)), 0), min(int(math.ceil(cx + r + 1)) + 1, w)
        i0, i1 = max(int(math.floor(cy - r - 1)), 0), min(int(math.ceil(cy + r + 1)) + 1, h)
        dx = (np.arange(j0, j1, dtype=np.float32) - cx)[None, :]
        dy = (np.arange(i0, i1, dtype=np.float32) - cy)[:, None]
        cov, inten = _shade(dx, dy, np.float32(r), mat, lvec, half, style.background)
        sub = frame[i0:i1, j0:j1]
        sub[:] = sub * (1 - cov) + cov * inten
    return finish_frame(frame, style, 0)


def loop_cv2(shape, x, y, d, light, style):
    img = np.full(shape, int(style.background * 255), np.uint8)
    for cx, cy, di, lt in zip(x, y, d, light):
        cv2.circle(img, (int(round(cx * 16)), int(round(cy * 16))), int(round(di * 8)),
                   230 if lt else 40, -1, cv2.LINE_AA, shift=4)
    return img


def timeit(fn, repeat):
    fn()  # warm-up
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return 1000 * float(np.median(t))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=7)
    add_option(ap)
    args = ap.parse_args()
    shape = (500, 1000)
    x, y, d, light = beads()
    style = RenderStyle.experiment()
    runs = {
        "render_frame (supersample 1)": lambda: render_frame(shape, x, y, d, light, style=style),
        "render_frame (supersample 2)": lambda: render_frame(shape, x, y, d, light, style=style.with_(supersample=2)),
        "render_frame (clean, ss 1)": lambda: render_frame(shape, x, y, d, light, style=RenderStyle(supersample=1)),
        "loop-numpy (same shading, ss 1)": lambda: loop_numpy(shape, x, y, d, light, style),
        "loop-cv2 (flat AA circles)": lambda: loop_cv2(shape, x, y, d, light, style),
    }
    print(f"frame {shape[1]}x{shape[0]} px, {x.size} beads, d = 10 px +-10 %, median of {args.repeat}")
    res = {k: timeit(f, args.repeat) for k, f in runs.items()}
    ref = res["loop-numpy (same shading, ss 1)"]
    for k, ms in res.items():
        print(f"  {k:34s} {ms:8.1f} ms/frame   loop-numpy / this = {ref / ms:5.1f}x")
    rep = Report("bench_render.py", "Bead renderer against a per-bead loop",
                 f"A {shape[1]}x{shape[0]} px frame, {x.size} beads (d = 10 px +-10 %), wall time, "
                 f"median of {args.repeat}, one process.")
    rep.table(["method", "ms/frame", "loop-numpy / this"],
              [[k, f"{ms:.1f}", f"{ref / ms:.1f}x"] for k, ms in res.items()])
    rep.write(args.markdown)


if __name__ == "__main__":
    main()
