"""Benchmark: per-frame particle locating of ``ptv.locate.locate_frame`` (the numba fast path)
against its straightforward implementation (``tests/reference/locate_reference.py``, the code
before the kernels of ``ptv._kernels``, now the tests' oracle) and against plain ``trackpy.locate``
on the same strips of the band and on the full frame; same frames, same process, CPU time
(``time.process_time``, the methods interleaved in blocks of 10 frames: the machine is
shared); also ``ptv.locate.locate_array`` (the same features as an array, no DataFrame).

``--kernels``: each numba kernel of ``ptv._kernels`` against the NumPy/OpenCV/cKDTree code it
replaces, on the same strip of a frame (best of 7 timings, with a check that the results
are equal): the measurement that justifies keeping each kernel.

Both ptv paths locate in the column strips of the band around the surface that
``ptv.track`` uses (``ptv.run._strips_for``, surface detected on the first frame);
``trackpy.locate`` runs as a user would call it (``diameter = 11``, ``separation = 0.7 d``,
numba engine) on the whole frame.  Printed: CPU ms/frame and ratios, the agreement of the
fast path with the reference (features at the same position within 0.01 px, count
difference), and against the truth (when known) the recall of the beads inside the band,
the fraction of features on a true bead and the median centre error.

    python benchmarks/bench_locate.py [--video /tmp/bw/short/video.avi] [--frames 200] [--repeat 2]
    python benchmarks/bench_locate.py --kernels [--frames 1]
    (either with ``--markdown PATH``: the result table(s) as markdown too)

Without ``--video`` the frames are rendered in memory (``synthetic.video.HeapVideo``, the
default 1000x540 heap with d = 10 px).  With ``--video DIR/video.avi`` the truth is read
from ``DIR/trajectories.csv.gz`` if present.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the reference implementation
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _markdown import Report, add_option  # noqa: E402

D_PX = 10.0


def load(video: str | None, n: int):
    """Frames (list of uint8 arrays) and truth (list of DataFrames with x, y, xs, zs, or None)."""
    if video is None:
        from heapseg.synthetic.video import HeapVideo

        v = HeapVideo(n_frames=n, D=0.05, seed=7)
        frames, truth = [], []
        for st in v.states(0, n):
            frames.append(v.render(st))
            truth.append(pd.DataFrame({"x": st.x.copy(), "y": st.y.copy(), "xs": st.xs.copy(), "zs": st.zs.copy()}))
        return frames, truth, v.truth()["L_px"] if "L_px" in v.truth() else None
    from heapseg.frames import open_video

    frames = [img for _, img in open_video(video, f"0:{n}").frames()]
    traj = Path(video).with_name("trajectories.csv.gz")
    if not traj.exists():
        return frames, None, None
    t = pd.read_csv(traj)
    return frames, [g for _, g in t[t.frame < len(frames)].groupby("frame")], None


def cpu_ms(fns: dict, frames, repeat: int, block: int = 10):
    """CPU ms/frame of each function of ``fns`` over ``frames``, interleaved in blocks of
    ``block`` frames (so that load from other processes falls on all alike, while each runs
    as in a loop of its own between switches; best of ``repeat`` passes), and the outputs
    of the last pass."""
    for fn in fns.values():
        fn(frames[0])  # compile / warm up
    best = {k: np.inf for k in fns}
    out = {}
    for _ in range(repeat):
        tot = dict.fromkeys(fns, 0.0)
        out = {k: [] for k in fns}
        for s in range(0, len(frames), block):
            for k, fn in fns.items():
                t = time.process_time()
                out[k].extend(fn(img) for img in frames[s:s + block])
                tot[k] += time.process_time() - t
        for k in fns:
            best[k] = min(best[k], tot[k] / len(frames) * 1e3)
    return best, out


def agreement(ref, new):
    """Fraction of reference features with a new one within 0.01 px; total |count difference|."""
    n = same = dn = 0
    for a, b in zip(ref, new):
        n += len(a)
        dn += abs(len(a) - len(b))
        if len(a) and len(b):
            dd, _ = cKDTree(b[["x", "y"]].to_numpy()).query(a[["x", "y"]].to_numpy())
            same += int(np.sum(dd < 0.01))
    return same / max(n, 1), dn, n


def accuracy(feats, truth, band):
    """Recall of true beads inside the band, fraction of features on a true bead, median error (px)."""
    rec, prec, err = [], [], []
    for f, t in zip(feats, truth):
        if not len(f):
            continue
        xy = t[["x", "y"]].to_numpy()
        fx = f[["x", "y"]].to_numpy()
        dd, _ = cKDTree(xy).query(fx)
        prec.append(np.mean(dd < 0.3 * D_PX))
        err.append(dd[dd < 0.3 * D_PX])
        inside = band(t)
        if inside.any():
            d2, _ = cKDTree(fx).query(xy[inside])
            rec.append(np.mean(d2 < 0.3 * D_PX))
    return float(np.mean(rec)), float(np.mean(prec)), float(np.median(np.concatenate(err)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--video", default=None, help="video file (default: render frames in memory)")
    ap.add_argument("--frames", type=int, default=200, help="number of frames (default 200)")
    ap.add_argument("--repeat", type=int, default=2, help="timing repeats, best taken (default 2)")
    ap.add_argument("--no-trackpy", action="store_true", help="skip plain trackpy.locate (slow)")
    ap.add_argument("--kernels", action="store_true", help="time each ptv._kernels kernel against the NumPy it replaces")
    add_option(ap)
    a = ap.parse_args(argv)

    import trackpy as tp

    from heapseg.ptv.locate import LocateParams, locate_array, locate_frame
    from reference.locate_reference import _reference_locate
    from heapseg.ptv.tracker import _strips_for
    from heapseg.ptv.surface import surface_from_positions as detect_surface

    tp.quiet()
    frames, truth, _ = load(a.video, a.frames)
    lp = LocateParams(D_PX)
    f0 = locate_frame(frames[0], lp)
    surf = detect_surface([f0[["x", "y"]].to_numpy()], frames[0].shape, D_PX)
    strips = _strips_for(surf, frames[0].shape, D_PX, 14, 3)
    print(f"{len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]}, d = {D_PX:g} px, "
          f"{len(strips)} strips covering {sum((s[1] - s[0]) * (s[3] - s[2]) for s in strips) / frames[0].size:.0%} of the frame")

    if a.kernels:
        return kernels(frames[0], strips, lp, a.markdown)
    fns = {"ptv locate_frame (fast, strips)": lambda im: locate_frame(im, lp, strips=strips),
           "ptv _reference_locate (strips)": lambda im: _reference_locate(im, lp, strips=strips),
           "ptv locate_array (no DataFrame)": lambda im: locate_array(im, lp, strips=strips)}
    if not a.no_trackpy:
        def plain(im):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return tp.locate(im, 11, separation=0.7 * D_PX, engine="numba")
        def same_strips(im):
            # trackpy.locate on each strip window of the band, the features each strip owns
            parts = []
            for r0, r1, c0, c1, lo, hi in strips:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    f = tp.locate(im[r0:r1, c0:c1], 11, separation=0.7 * D_PX, engine="numba")
                f = f.assign(x=f["x"] + c0, y=f["y"] + r0)
                parts.append(f[(f["x"] >= lo) & (f["x"] < hi)])
            return pd.concat(parts, ignore_index=True)
        fns["trackpy.locate (same strips)"] = same_strips
        fns["trackpy.locate (full frame)"] = plain
    ms, outs = cpu_ms(fns, frames, a.repeat)
    t_new, new = ms["ptv locate_frame (fast, strips)"], outs["ptv locate_frame (fast, strips)"]
    t_ref, ref = ms["ptv _reference_locate (strips)"], outs["ptv _reference_locate (strips)"]
    rows = {k: (ms[k], outs[k]) for k in fns if k != "ptv locate_array (no DataFrame)"}
    t_arr = ms["ptv locate_array (no DataFrame)"]
    print(f"\n{'method':36s} {'CPU ms/frame':>13s} {'vs fast':>8s} {'features/frame':>15s}")
    md = []
    for name, (t, out) in rows.items():
        print(f"{name:36s} {t:13.2f} {t / t_new:7.2f}x {np.mean([len(o) for o in out]):15.0f}")
        md.append([name, f"{t:.2f}", f"{t / t_new:.2f}x", f"{np.mean([len(o) for o in out]):.0f}"])
    print(f"{'ptv locate_array (no DataFrame)':36s} {t_arr:13.2f} {t_arr / t_new:7.2f}x")
    md.append(["ptv locate_array (no DataFrame)", f"{t_arr:.2f}", f"{t_arr / t_new:.2f}x", ""])
    rep = Report("bench_locate.py", "Locating per frame: fast path, its reference, trackpy.locate",
                 f"{len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]} px, d = {D_PX:g} px, "
                 f"{len(strips)} strips of the band; CPU time, best of {a.repeat}, methods interleaved.")
    rep.table(["method", "CPU ms/frame", "vs fast", "features/frame"], md)
    same, dn, n = agreement(ref, new)
    print(f"\nfast vs reference: {same:.4%} of {n} reference features within 0.01 px, "
          f"count difference {dn} ({dn / max(n, 1):.4%}); speed-up {t_ref / t_new:.2f}x")
    exact = sum(len(x) == len(y) and np.array_equal(x.to_numpy(float), y.to_numpy(float)) for x, y in zip(ref, new))
    print(f"frames with bit-identical feature tables: {exact} / {len(frames)}")
    rep.text(f"Fast path against the reference: {same:.4%} of {n} reference features within 0.01 px, "
             f"count difference {dn}; bit-identical feature tables on {exact} of {len(frames)} frames.")

    if truth is not None:
        L = surf.length

        def band(t):  # beads of the band the strips cover (surface of frame 0), away from its ends
            xs, zs = surf.to_surface(t["x"].to_numpy(), t["y"].to_numpy())
            return (zs > -13 * D_PX) & (zs < -0.5 * D_PX) & (xs > D_PX) & (xs < L - D_PX)

        print(f"\naccuracy against the truth ({'in-memory render' if a.video is None else a.video}):")
        print(f"{'method':36s} {'recall(band)':>12s} {'on a bead':>10s} {'median err px':>14s}")
        acc = []
        for name, (_, out) in rows.items():
            r, p, e = accuracy(out, truth, band)
            print(f"{name:36s} {r:12.4f} {p:10.4f} {e:14.3f}")
            acc.append([name, f"{r:.4f}", f"{p:.4f}", f"{e:.3f}"])
        rep.table(["method", "recall (band)", "on a bead", "median error px"], acc,
                  caption="Against the rendered truth:")
    rep.write(a.markdown)
    return 0


def _best_us(fn, rep=20):
    fn()
    ts = []
    for _ in range(7):
        t = time.perf_counter()
        for _ in range(rep):
            fn()
        ts.append((time.perf_counter() - t) / rep)
    return min(ts) * 1e6


def kernels(img, strips, lp, markdown=None) -> int:
    """Each kernel of ptv._kernels against the NumPy/OpenCV/cKDTree code it replaces, on the
    largest strip of ``img``; prints microseconds per call and the ratio."""
    import cv2
    from scipy.spatial import cKDTree as KD

    from heapseg.ptv import _kernels as _peaks
    from heapseg.ptv.locate import _footprint, _percentile_or
    from reference.locate_reference import _ref_maxima

    r0, r1, c0, c1, lo, hi = max(strips, key=lambda s: (s[1] - s[0]) * (s[3] - s[2]))
    src = np.ascontiguousarray(img[r0:r1, c0:c1])
    h, w = src.shape
    f = src.astype(np.float32)
    box = int(round(lp.diameter_px)) | 1
    smooth = cv2.GaussianBlur(f, (0, 0), lp.noise_size)
    bg = cv2.blur(f, (box, box), borderType=cv2.BORDER_REFLECT)
    out = np.empty_like(f)
    rows = []

    def row(name, fast, ref, same):
        rows.append((name, _best_us(fast), _best_us(ref), same))

    row("box_mean vs cv2.blur", lambda: _peaks.box_mean(src, box, out),
        lambda: cv2.blur(f, (box, box), dst=out, borderType=cv2.BORDER_REFLECT),
        (_peaks.box_mean(src, box, out), np.array_equal(out, bg))[1])
    a, b = 0, w
    pos, samp, bp = np.empty(h * w, np.float32), np.empty(h * w, np.float32), np.empty_like(f)

    def bp_ref():
        p = np.maximum(smooth - bg, 0)
        q = p[::2, a:b:2]
        return p, q[q > 0], smooth[::4, a:b:4].ravel(), float(p.max())
    vm, npos, ns = _peaks.band_pass(smooth, bg, 1, a, b, bp, pos, 0, samp, 0)
    ref = bp_ref()
    row("band_pass (+ samples) vs NumPy", lambda: _peaks.band_pass(smooth, bg, 1, a, b, bp, pos, 0, samp, 0), bp_ref,
        np.array_equal(bp, ref[0]) and np.array_equal(pos[:npos], ref[1]) and np.array_equal(samp[:ns], ref[2]))
    x = pos[:npos].copy()
    row("percentile: np.partition vs np.percentile", lambda: _percentile_or(x, 50.0, 0.0),
        lambda: np.percentile(x, 50.0), _percentile_or(x, 50.0, 0.0) == np.percentile(x, 50.0))
    thr = np.float32(_percentile_or(x, lp.percentile, 0.0))
    rad = max(1, int(round(0.5 * lp.diameter_px)))
    fr, fdy, fdx, always = _footprint(lp.sep)
    cand, mark, rc = np.empty(h * w, np.int64), np.zeros((h, w), np.uint8), np.empty((h * w, 2), np.int64)

    def fast_max():
        nc = _peaks.candidates(bp, thr, rad + 1, cand)
        return _peaks.maxima(bp, cand, nc, rad + 1, fdy, fdx, fr, mark, rc, always)
    n = fast_max()
    refm = _ref_maxima(bp, lp.sep, rad + 1, lp.percentile, float(thr))
    row("candidates + maxima vs cv2.dilate + cKDTree", fast_max,
        lambda: _ref_maxima(bp, lp.sep, rad + 1, lp.percentile, float(thr)), np.array_equal(rc[:n], refm))
    dark = np.float32(5.0)
    ri = np.empty_like(f)
    row("refine_image vs NumPy", lambda: _peaks.refine_image(smooth, 1, dark, ri),
        lambda: np.maximum(smooth - dark, 0) + np.float32(1e-3),
        (_peaks.refine_image(smooth, 1, dark, ri), np.array_equal(ri, np.maximum(smooth - dark, 0) + np.float32(1e-3)))[1])
    rng = np.random.default_rng(0)
    fx, fy = rc[:n, 1] + rng.uniform(-0.5, 0.5, n), rc[:n, 0] + rng.uniform(-0.5, 0.5, n)
    mass = rng.uniform(1, 10, n)

    def pairs_ref():
        keep = np.ones(n, bool)
        pr = KD(np.c_[fx, fy]).query_pairs(lp.sep, output_type="ndarray")
        if len(pr):
            keep[np.where(mass[pr[:, 0]] >= mass[pr[:, 1]], pr[:, 1], pr[:, 0])] = False
        return keep
    row("close_pairs_keep vs cKDTree.query_pairs", lambda: _peaks.close_pairs_keep(fx, fy, mass, float(lp.sep)),
        pairs_ref, np.array_equal(_peaks.close_pairs_keep(fx, fy, mass, float(lp.sep)), pairs_ref()))
    c = np.c_[fy, fx, mass]
    fo = np.empty((4, n))

    def collect_ref():
        cy, cx = c[:, 0].copy(), c[:, 1].copy()
        far = ~(np.hypot(cx - rc[:n, 1], cy - rc[:n, 0]) <= 2.0)
        cx[far], cy[far] = rc[:n, 1][far], rc[:n, 0][far]
        xx = cx + c0
        own = (xx >= lo) & (xx < hi)
        xi = np.clip(np.rint(cx[own]).astype(int), 0, w - 1)
        yi = np.clip(np.rint(cy[own]).astype(int), 0, h - 1)
        return np.stack([xx[own], cy[own] + r0, c[own, 2], smooth[yi, xi]])
    m = _peaks.collect(c, rc[:n], r0, c0, float(lo), float(hi), 2.0, smooth, fo, 0)
    row("collect vs NumPy", lambda: _peaks.collect(c, rc[:n], r0, c0, float(lo), float(hi), 2.0, smooth, fo, 0),
        collect_ref, np.array_equal(fo[:, :m], collect_ref()))
    from heapseg.ptv.locate import _SYM_GRAD_FRAC, _sym_gradients, _sym_votes
    from reference.locate_reference import _ref_sym_votes

    _, gx, gy, mag = _sym_gradients(src, None, lp.noise_size)
    sthr, srad = max(_SYM_GRAD_FRAC * float(np.percentile(mag, 99)), 1e-12), 0.5 * lp.diameter_px
    row("sym_votes (+ blur) vs NumPy bincounts", lambda: _sym_votes(gx, gy, mag, sthr, srad),
        lambda: _ref_sym_votes(gx, gy, mag, sthr, srad),
        np.array_equal(_sym_votes(gx, gy, mag, sthr, srad), _ref_sym_votes(gx, gy, mag, sthr, srad)))
    print(f"strip {w}x{h} px, {n} maxima; microseconds per call (best of 7):")
    print(f"{'kernel vs what it replaces':46s} {'kernel':>9s} {'NumPy':>9s} {'gain':>6s} {'equal':>6s}")
    for name, t_fast, t_ref, same in rows:
        print(f"{name:46s} {t_fast:9.1f} {t_ref:9.1f} {t_ref / t_fast:5.1f}x {str(bool(same)):>6s}")
    rep = Report("bench_locate.py", "Locator kernels against the NumPy/OpenCV they replace",
                 f"One strip {w}x{h} px, {n} maxima; microseconds per call, best of 7.")
    rep.table(["kernel vs what it replaces", "kernel µs", "NumPy µs", "gain", "equal"],
              [[name, f"{t_fast:.1f}", f"{t_ref:.1f}", f"{t_ref / t_fast:.1f}x", bool(same)]
               for name, t_fast, t_ref, same in rows])
    rep.write(markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
