"""D and S_D from rendered, tracked videos with velocity memory, against the exact trajectories.

    .venv/bin/python benchmarks/rendered_truth.py [--frames N] [--markdown PATH]

The hard videos of the tests (``tests/hardvideos.py``: 8 px beads ±10 %, camera noise and
blur, steel against ceramic under oblique light ``steel-oblique-ceramic``, S_D = 1.6 px,
D = 0.05 px²/frame, fluctuation velocity with memory τ = 10 and 25 frames) filmed for
``--frames`` frames after 150 frames of start-up, tracked by ``heapseg.ptv.track`` with the
look's pure reference images and without references.  Truths: with the
overlap relaxation, from the exact trajectories written in the same pass, by the tests' plain
code (``tests/plain_truth.py``, never heapseg's estimators): S_D the plain fit of ``plain_sd``,
D the slope of the exact non-affine path between its two longest lags; without it (``--relax
off``: the AR(1) walk alone) the generator's parameters, which are then the exact drift and
long-time D.  A second S_D column re-fits the same tracks with the generator's kinematics,
which splits S_D's error into the tracked shear rate's share and the rest.  Prints the errors and whether the 95 % interval covers the truth;
a measurement, not a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
import warnings
from pathlib import Path

import pandas as pd

from _markdown import Report, add_option

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import hardvideos as hv  # noqa: E402
from plain_truth import plain_diffusive_D, plain_sd  # noqa: E402

LOOK = "steel-oblique-ceramic"


def one(tau: float, frames: int, tmp: Path, relax: bool = True) -> list:
    """Render, track (with and without references) and compare one video; rows of the table."""
    import cv2

    from heapseg.ptv import TrackParams, track
    from heapseg.segregation import measure_segregation
    from heapseg.synthetic.looks import LOOKS, look_style, render_pure
    from heapseg.synthetic.writers import write_video

    lk = LOOKS[LOOK]
    shape = (330, 440)
    v = dataclasses.replace(hv.make_video(tau, n1=hv.N0 + frames, shape=shape), style=look_style(LOOK, shape, seed=7),
                            heavy_material=lk.heavy, light_material=lk.light, relax=relax)
    out = tmp / f"tau{tau:g}"
    out.mkdir(parents=True, exist_ok=True)
    write_video(v, out / "video.avi", "avi", trajectories=out / "traj.csv.gz", start=hv.N0, stop=hv.N0 + frames,
                bed="none", progress=False)
    for sp in ("heavy", "light"):
        cv2.imwrite(str(out / f"{sp}_ref.png"), render_pure(LOOK, sp, shape=(200, 300), d=hv.D_PX, seed=3)[0])
    tr = v.truth()
    tj = pd.read_csv(out / "traj.csv.gz").rename(columns={"id": "particle"})
    if relax:
        _, curve = plain_diffusive_D(tj, tr["delta_px"], hv.D_PX)
        (n1, m1, _), (n2, m2, _) = curve[-2], curve[-1]
        D_true = (m2 - m1) / (2.0 * (n2 - n1))
    else:
        D_true = hv.DIFF  # no relaxation: the AR(1) walk's long-time D is the parameter, exactly
    surf = hv.view_surface(v).points
    rows = []
    for refs in (True, False):
        kw = dict(heavy_ref=out / "heavy_ref.png", light_ref=out / "light_ref.png") if refs else {}
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as log:
            warnings.simplefilter("always")
            kin = track(out / "video.avi", hv.D_PX, out / ("refs" if refs else "norefs"), surface=surf,
                        params=TrackParams(hv.D_PX, polarity="both"), progress=False, **kw)
            tracks = pd.read_parquet(out / ("refs" if refs else "norefs") / "tracks.parquet")
            r = measure_segregation(tracks, kin, n_boot=200)
            # the same tracks with the generator's kinematics in place of the tracked ones: S_D's
            # error split into the shear rate's (gamma_dot of eq. 3.3) and the rest
            exact_kin = dict(kin.summary, delta=tr["delta_px"], k=tr["k"], us_inlet=tr["us_inlet_px_per_frame"],
                             us_slope=tr["us_slope_px_per_frame_per_px"])
            r_ek = measure_segregation(tracks, exact_kin, n_boot=0, warn=False)
        if relax:   # the one-frame w_i - w of the exact paths (the relaxation answers the drift: no parameter)
            sd_true = plain_sd(tj, {"delta": tr["delta_px"], "k": tr["k"], "us_inlet": tr["us_inlet_px_per_frame"],
                                    "us_slope": tr["us_slope_px_per_frame_per_px"], "L": tr["L_px"],
                                    "L_view": kin.summary["surface_L"]})[0]
        else:       # no relaxation: the imposed drift S_D gamma_dot (1 - c_i) of eq. 3.3, exactly
            sd_true = hv.SD
        lo, hi = r.sd_ci
        warned = [str(w.message).split(":")[0] for w in log if "S_D" in str(w.message) or "D not" in str(w.message)]
        rows.append([f"τ = {tau:g}" + ("" if relax else ", no relaxation"), "references" if refs else "none", frames,
                     f"{kin.D / D_true - 1:+.1%}", "yes" if kin.summary["D_plateau"] else "no",
                     f"{r.sd / sd_true - 1:+.1%}", f"{r_ek.sd / sd_true - 1:+.1%}",
                     f"{kin.summary['us_inlet'] / tr['us_inlet_px_per_frame'] - 1:+.1%}",
                     f"[{lo / sd_true:.2f}, {hi / sd_true:.2f}]",
                     "yes" if lo <= sd_true <= hi else "no", "; ".join(sorted(set(warned))) or "—",
                     f"{time.perf_counter() - t0:.0f}"])
        print(" | ".join(str(c) for c in rows[-1]), file=sys.stderr)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500, help="frames filmed after the start-up (default 500)")
    ap.add_argument("--tau", type=float, nargs="+", default=[10.0, 25.0], help="memory times, frames")
    ap.add_argument("--relax", choices=["on", "off", "both"], default="both",
                    help="the generator's overlap relaxation (off: D and S_D are the parameters exactly)")
    add_option(ap)
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for relax in {"on": [True], "off": [False], "both": [True, False]}[args.relax]:
            for tau in args.tau:
                rows += one(tau, args.frames, Path(d) / str(relax), relax)
    rep = Report("rendered_truth.py", "D and S_D from rendered videos with velocity memory",
                 note=f"{LOOK}, 8 px beads ±10 %, S_D 1.6 px, D 0.05 px²/frame (parameter). Truths: without "
                      "the overlap relaxation the parameters, exact (the imposed drift, the AR(1) walk's D); with "
                      "it, from the exact trajectories by tests/plain_truth.py (S_D: plain_sd; D: the slope "
                      "between the exact path's two longest lags). 'exact γ̇': the same tracks and labels with "
                      "the generator's δ, k and u_s in place of the tracked ones; u_s error: the tracked u_s(0).")
    rep.table(["video", "labels", "frames", "D error", "D converged", "S_D error", "S_D error, exact γ̇",
               "u_s error", "95 % interval / truth",
               "covers", "warnings", "track + S_D (s)"], rows)
    print(rep.render())
    rep.write(args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
