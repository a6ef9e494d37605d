"""S_D on exact walks over many seeds: its spread, and on fresh steps its split into the imposed
drift's share and the random steps' share.

    .venv/bin/python benchmarks/sd_seed_scatter.py [--grains N] [--frames F] [--start S]
                                                   [--seeds 0,1,...] [--markdown PATH]

The walks of ``tests/exact_walks.py`` (the segregation walks of ``benchmarks/truth_gap.py``:
S_D = 2 px, D = 0.2 px^2/frame, us0 = 2 px/frame, location noise 0.1 px) go to
``heapseg.segregation.measure_segregation`` with the exact D given (``drift="fick"``, as
``tests/test_d_sd_truth.py`` runs it) and with ``drift="flux"``.  Truth: the imposed S_D.

On fresh steps (tau = 0) the flux estimate (one-frame steps binned one frame before they
start) is linear in the steps, and the generator records each step's two parts
(``heap_walks(steps=True)``): its imposed mean ``w(z) + w_s,i`` and the random step ``v``.
The same bins, species means and weights applied to each part split the estimate exactly into
the imposed drift's share (the truth as the estimator's 10-px bins see it) and the random
steps' share.  A fresh step is drawn after the position it starts from, so that share has
mean zero exactly: whatever it is on one seed is noise.  A measurement, not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from _markdown import Report, add_option

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from exact_walks import heap_walks, layer_kinematics

from heapseg.segregation import measure_segregation

WALKS = [("fresh steps", 0.0, {}), ("persistent, tau = 10", 10.0, {}), ("persistent, tau = 25", 25.0, {}),
         ("caged, tau = 10, tau_y = 20", 10.0, {"sigma_y": 1.1, "tau_y": 20.0})]
D_SEG, SD_TRUE = 0.2, 2.0


def split_flux(tr, res, truth):
    """``(drift share, noise share)`` of the flux estimate ``res`` (S_D/true): the estimator's
    bins (``res.bins``: used, weights 1/w_s_se^2, X) applied to the per-bin species means of
    each part of the one-frame step from t to t + 1, binned at (x_t, z_{t-1}) as the flux mode
    bins it.  Also checks that the parts' sum is the estimator's own bin velocity."""
    t = tr.sort_values(["particle", "frame"], kind="stable")
    p, fr = t["particle"].to_numpy(), t["frame"].to_numpy()
    x, z = t["xs"].to_numpy(float), t["zs"].to_numpy(float)
    light = (t["species"] == "light").to_numpy()
    dz_all = np.r_[z[1:] - z[:-1], 0.0]
    noise = t["step_noise"].to_numpy(float)
    ok = np.zeros(len(t), bool)
    ok[1:-1] = (p[2:] == p[1:-1]) & (fr[2:] == fr[1:-1] + 1) & (p[:-2] == p[1:-1]) & (fr[:-2] == fr[1:-1] - 1)
    i = np.nonzero(ok)[0]
    L, delta = truth["L"], truth["delta"]
    b = res.bins                                   # the default 8 x 8 bins (L/8, delta/8)
    xe, ze = np.linspace(0.0, L, 9), np.linspace(-delta, 0.0, 9)
    ix = np.searchsorted(xe, x[i], side="right") - 1
    iz = np.searchsorted(ze, z[i - 1], side="right") - 1
    inside = (ix >= 0) & (ix < 8) & (iz >= 0) & (iz < 8)
    i, bb, sp = i[inside], (ix * 8 + iz)[inside], light[i[inside]]
    out = {}
    for name, step in (("all", dz_all), ("noise", noise)):
        m = np.zeros((64, 2))
        for k, s in enumerate((sp, ~sp)):
            n = np.bincount(bb[s], minlength=64)
            m[:, k] = np.bincount(bb[s], step[i[s]], minlength=64) / np.maximum(n, 1)
        out[name] = m
    bi = (np.floor(b["x"].to_numpy() / (L / 8)) * 8 + np.floor((b["z"].to_numpy() + delta) / (delta / 8))).astype(int)
    k = np.where(b["species"].to_numpy() == "light", 0, 1)
    assert np.allclose(out["all"][bi, k], b["w_i"].to_numpy(), atol=1e-9), "replica of the flux bins differs"
    used = b["used"].to_numpy()
    wt = np.where(used, 1.0 / np.maximum(b["w_s_se"].to_numpy(), 1e-300) ** 2, 0.0)
    X, cl = b["X"].to_numpy(), b["c_light"].to_numpy()
    shares = {}
    for name in ("all", "noise"):
        dl = out[name][bi, 0] - out[name][bi, 1]
        y = np.where(k == 0, (1 - cl) * dl, -cl * dl)
        s = [np.sum((wt * X * y)[k == j]) / np.sum((wt * X * X)[k == j]) for j in (0, 1)]
        shares[name] = (s[0] - s[1]) / 2 / SD_TRUE
    assert abs(shares["all"] - res.sd / SD_TRUE) < 1e-9, (shares["all"], res.sd / SD_TRUE)
    return shares["all"] - shares["noise"], shares["noise"]


def one(tau, cage, n, frames, start, seed, split, n_boot):
    tr, truth = heap_walks(n=n, frames=frames, D=D_SEG, tau=tau, sd=SD_TRUE, noise=0.1, us0=2.0,
                           steps=split, seed=seed, start=start, **cage)
    kin = layer_kinematics(truth)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fick = measure_segregation(tr, kin, n_boot=n_boot, drift="fick", diffusion=D_SEG)
        flux = measure_segregation(tr, kin, n_boot=0, drift="flux")
    row = {"fick": fick.sd / SD_TRUE, "flux": flux.sd / SD_TRUE}
    if n_boot:
        lo, hi = fick.sd_ci
        row["fick 95 % half-width"] = (hi - lo) / 2 / fick.sd
        row["fick interval covers"] = float(lo <= SD_TRUE <= hi)
    if split:
        row["drift share"], row["noise share"] = split_flux(tr, flux, truth)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grains", type=int, default=3000, help="grains per walk (default 3000)")
    ap.add_argument("--frames", type=int, default=1000, help="frames per walk (default 1000)")
    ap.add_argument("--start", type=int, default=500, help="first frame used (default 500)")
    ap.add_argument("--seeds", default="0-7", help="seeds: comma-separated, ranges a-b (default 0-7)")
    ap.add_argument("--walks", default="0,1,2,3", help="indices of the walks to run (default all four)")
    ap.add_argument("--boot", type=int, default=200,
                    help="bootstrap replicates of the Fick drift's interval (default 200; 0: none)")
    add_option(ap)
    args = ap.parse_args(argv)
    seeds = [v for tok in args.seeds.split(",") for v in
             (range(int(tok.split("-")[0]), int(tok.split("-")[1]) + 1) if "-" in tok else [int(tok)])]
    t0 = time.perf_counter()
    rows, per_seed, extremes = [], [], []
    for w in (int(v) for v in args.walks.split(",")):
        name, tau, cage = WALKS[w]
        res = []
        for seed in seeds:
            r = one(tau, cage, args.grains, args.frames, args.start, seed, split=(tau == 0 and not cage),
                    n_boot=args.boot)
            res.append(r)
            print(name, seed, {k: round(v, 3) for k, v in r.items()}, f"({time.perf_counter() - t0:.0f} s)",
                  file=sys.stderr, flush=True)
        for key in res[0]:
            v = np.array([r[key] for r in res])
            if key == "fick interval covers":
                rows.append([name, key, f"{int(v.sum())} of {v.size}", "", "", ""])
                continue
            rows.append([name, key, f"{v.mean():.3f}", f"{v.std(ddof=1):.3f}",
                         f"{v.std(ddof=1) / np.sqrt(v.size):.3f}", f"{v.min():.3f} to {v.max():.3f}"])
        per_seed.append([name] + [f"{r['fick']:.3f}" for r in res])
        order = np.argsort([r["fick"] for r in res])
        extremes.append(f"{name}: lowest " + ", ".join(f"seed {seeds[j]} {res[j]['fick']:.3f}" for j in order[:3])
                        + "; highest " + ", ".join(f"seed {seeds[j]} {res[j]['fick']:.3f}" for j in order[-3:]))
    walks = [WALKS[int(v)][0] for v in args.walks.split(",")]
    title = (f"S_D of exact walks over seeds ({', '.join(walks)}; {args.grains} grains x "
             f"{args.frames - args.start} frames): spread" + (", fresh-step split" if "fresh steps" in walks else ""))
    rep = Report("sd_seed_scatter.py", title,
                 note=(f"{args.grains} grains, frames {args.start}-{args.frames}, seeds {args.seeds}; S_D/true "
                       f"(truth: the imposed S_D = {SD_TRUE} px of eq. 3.3), D = {D_SEG} px^2/frame given exact to "
                       "the Fick drift; location noise 0.1 px"
                       + (f"; the Fick drift's bootstrap interval over tracks ({args.boot} replicates), its "
                          "half-width relative to the estimate" if args.boot else "")
                       + ". Fresh steps: the flux estimate split into the "
                       "imposed drift's share and the random steps' share (mean zero exactly), same bins and weights."))
    rep.table(["walk", "estimate", "mean", "spread (sd)", "standard error", "range"], rows)
    if len(seeds) <= 16:
        rep.table(["walk"] + [f"seed {s}" for s in seeds], per_seed, caption="Fick drift per seed (S_D/true):")
    else:
        rep.text("Fick drift, extreme seeds (S_D/true): " + "; ".join(extremes) + ".")
    print(rep.render())
    rep.write(args.markdown)


if __name__ == "__main__":
    main()
