"""Today's D and S_D estimators against independent analytic truths (exact walks, no rendering).

    .venv/bin/python benchmarks/truth_gap.py [--grains N] [--markdown PATH]

The walks of ``tests/exact_walks.py`` impose the long-time normal diffusivity D (an AR(1)
velocity with correlation time tau frames, plus, for the caged walk, a bounded rattle with
relaxation tau_y = 20 frames whose local MSD slope overshoots D) and the segregation drift
S_D gamma_dot (1 - c_i) of eq. 3.3: the truths are the generator's parameters, exact.  The
exact positions (location noise 0.1 px) go straight to ``heapseg.kinematics.compute_kinematics``
(D) and ``heapseg.segregation.measure_segregation`` with its defaults (S_D, S_D,l, S_D,h).
Prints the relative errors; a measurement, not a test (docs/validation.md holds its table).
The S_D walks are one seed (4): one such walk spreads by about 6 % over seeds (1 sd), so its
errors say little alone; ``benchmarks/sd_seed_scatter.py`` measures the spread.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

from _markdown import Report, add_option

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from exact_walks import D_PX, heap_walks  # noqa: E402

from heapseg.kinematics import Bins, compute_kinematics  # noqa: E402
from heapseg.segregation import measure_segregation  # noqa: E402

WALKS = [("fresh steps", 0.0, {}), ("persistent, tau = 10", 10.0, {}), ("persistent, tau = 25", 25.0, {}),
         ("caged, tau = 10, tau_y = 20", 10.0, {"sigma_y": 1.1, "tau_y": 20.0})]
D_TRUE, D_SEG, SD_TRUE = 0.05, 0.2, 2.0


def d_error(tau, cage, n, frames):
    """D of compute_kinematics against the imposed long-time D (walks without segregation)."""
    tr, truth = heap_walks(n=n, frames=frames, D=D_TRUE, tau=tau, noise=0.1, seed=1, **cage)
    with warnings.catch_warnings(record=True) as log:
        warnings.simplefilter("always")
        s = compute_kinematics(tr, D_PX, 1.0, Bins(), L_surface=truth["L"]).summary
    return s["D"] / truth["D"] - 1.0, len(log)


def sd_error(tau, cage, n, frames, start):
    """S_D, S_D,l, S_D,h of measure_segregation (defaults) against the imposed S_D, on the
    kinematics compute_kinematics measures from the same tracks (D for the Fick drift), as
    the chain runs it."""
    tr, truth = heap_walks(n=n, frames=frames, D=D_SEG, tau=tau, sd=SD_TRUE, noise=0.1, us0=2.0, seed=4, start=start, **cage)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kin = compute_kinematics(tr, D_PX, 1.0, Bins(), L_surface=truth["L"])
        r = measure_segregation(tr, kin, n_boot=0)
    return r.sd / SD_TRUE - 1.0, r.sd_light / SD_TRUE - 1.0, -r.sd_heavy / SD_TRUE - 1.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grains", type=int, default=3000, help="grains per walk (default 3000)")
    ap.add_argument("--frames", type=int, default=400, help="frames of the D walks (default 400)")
    ap.add_argument("--seg-frames", type=int, default=1000,
                    help="frames of the S_D walks, the first half left out as start-up (default 1000)")
    add_option(ap)
    args = ap.parse_args(argv)
    rows = []
    t0 = time.perf_counter()
    for name, tau, cage in WALKS:
        dd, nw = d_error(tau, cage, args.grains, args.frames)
        s, sl, sh = sd_error(tau, cage, args.grains, args.seg_frames, args.seg_frames // 2)
        rows.append([name, f"{dd:+.1%}", str(nw), f"{s:+.1%}", f"{sl:+.1%}", f"{sh:+.1%}"])
        print(" | ".join(rows[-1]), f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    rep = Report("truth_gap.py", "Current D and S_D estimators against independent truths (exact walks)",
                 note=(f"{args.grains} grains; D: {args.frames} frames, D = {D_TRUE} px^2/frame, truth the "
                       f"imposed long-time D; S_D: frames {args.seg_frames // 2}-{args.seg_frames}, S_D = "
                       f"{SD_TRUE} px, D = {D_SEG} px^2/frame, truth the imposed S_D (eq. 3.3), one seed (4): one walk "
                       "of this size spreads by ~6 % over seeds (sd_seed_scatter.py); location noise "
                       "0.1 px; heapseg.kinematics.compute_kinematics and heapseg.segregation."
                       "measure_segregation with their defaults."))
    rep.table(["walk", "D error", "D warnings", "S_D error", "S_D,l error", "S_D,h error"], rows)
    print(rep.render())
    rep.write(args.markdown)


if __name__ == "__main__":
    main()
