"""Species labelling on every synthetic look: the numbers of docs/species.md.

    .venv/bin/python benchmarks/species_looks.py [POLARITY] [--markdown PATH]

(the tables are markdown on stdout; ``--markdown PATH`` also writes them to PATH with the
command that made them, for benchmarks/README.md)

POLARITY is the locator's (default "any": centres of radial symmetry; "both" was the
locator of the first version of these tables).

Per look (synthetic.looks.LOOKS; d = 10 px, RenderStyle.experiment noise/blur/illumination):
pure references (150 x 220 px, ~290 beads each) -> species.train_from_references with the
locator at polarity POLARITY; two mixed 50:50 beds (150 x 300 px, ~480 beads) -> labels at the
located beads matched to a true centre within 0.3 d, and at the true centres (+ 0.05 d
localisation noise); the unsupervised fallback (learn_unsupervised, c0 = 0.5) on the same beads.
"""

from __future__ import annotations

import sys
import warnings

import numpy as np
from scipy.spatial import cKDTree

from heapseg import species as S
from heapseg.ptv import train_from_references
from heapseg.ptv.locate import LocateParams, locate_array
from heapseg.synthetic.looks import LOOKS, TUNING_LOOKS, render_mixed, render_pure

D = 10.0
ARGS = [a for i, a in enumerate(sys.argv[1:]) if a != "--markdown" and (i == 0 or sys.argv[i] != "--markdown")]
LP = LocateParams(D, polarity=ARGS[0] if ARGS else "any")


def interior(img, x, y):
    return (x > D) & (x < img.shape[1] - 1 - D) & (y > D) & (y < img.shape[0] - 1 - D)


def unsup(f, truth):
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        clf, chk = S.learn_unsupervised(f, c0=0.5, diameter_px=D)
    lab, conf = clf.predict(f)
    probs = [p.split(" (")[0].split(",")[0] for p in chk["problems"]]
    return np.mean((lab == "light") == truth), conf, (lab == "light") == truth, probs


def main():
    rows = []
    rel = {"ref_oof": [], "tuning": [], "held_out": [], "unsup": []}
    for name in LOOKS:
        h, hx, hy = render_pure(name, "heavy", seed=11)
        l, lx, ly = render_pure(name, "light", seed=12)
        clf = train_from_references(h, l, D, locate_params=LP)
        # the same references with the beads at their true centres (+ 0.05 d), for labels at centres
        rng0 = np.random.default_rng(1)
        fr = []
        for img, x, y in ((h, hx, hy), (l, lx, ly)):
            k = interior(img, x, y)
            fr.append(S.features_shifted(img, x[k] + 0.05 * D * rng0.standard_normal(k.sum()),
                                         y[k] + 0.05 * D * rng0.standard_normal(k.sum()), D))
        clf_true = S.fit_classifier(fr[0], fr[1], D)
        for r in clf.meta["reliability"]:
            rel["ref_oof"].append(r)
        acc_loc, acc_true, rec_h, rec_l, u_loc, u_true, probs = [], [], [], [], [], [], set()
        rng = np.random.default_rng(0)
        for seed in (21, 22):
            img, x, y, lt = render_mixed(name, seed=seed)
            a = locate_array(img, LP)
            inside = interior(img, x, y)
            dd, _ = cKDTree(a[:, :2]).query(np.c_[x, y])
            rec_h.append(np.mean(dd[inside & ~lt] < 0.3 * D))
            rec_l.append(np.mean(dd[inside & lt] < 0.3 * D))
            dd, j = cKDTree(np.c_[x, y]).query(a[:, :2])
            ok = (dd < 0.3 * D) & interior(img, a[:, 0], a[:, 1])
            a, truth = a[ok], lt[j[ok]]
            fl = S.features_shifted(img, a[:, 0], a[:, 1], D)
            lab, conf = clf.predict(fl)
            cor = (lab == "light") == truth
            acc_loc.append(cor.mean())
            rel["tuning" if name in TUNING_LOOKS else "held_out"].append((conf, cor))
            xt = x[inside] + 0.05 * D * rng.standard_normal(inside.sum())
            yt = y[inside] + 0.05 * D * rng.standard_normal(inside.sum())
            ft = S.features_shifted(img, xt, yt, D)
            lab, _ = clf_true.predict(ft)
            acc_true.append(np.mean((lab == "light") == lt[inside]))
            acc, c, cr, pr = unsup(fl[:, 0], truth)
            u_loc.append(acc)
            rel["unsup"].append((c, cr))
            probs |= set(pr)
            u_true.append(unsup(ft[:, 0], lt[inside])[0])
        rows.append((name, "tuning" if name in TUNING_LOOKS else "held out", clf.n_train, clf.cv_accuracy,
                     np.mean(rec_h), np.mean(rec_l), np.mean(acc_true), np.mean(acc_loc), np.mean(u_true),
                     np.mean(u_loc), "; ".join(sorted(probs)) or "none"))
    print("| look | set | reference beads (h/l) | CV accuracy | locator recall h/l | labels at centres* | "
          "labels at located beads | unsupervised at centres / located | unsupervised warnings |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2][0]}/{r[2][1]} | {r[3]:.4f} | {r[4]:.2f}/{r[5]:.2f} | {r[6]:.4f} | "
              f"{r[7]:.4f} | {r[8]:.3f} / {r[9]:.3f} | {r[10]} |")
    print()

    def table(title, pairs):
        conf = np.concatenate([p[0] for p in pairs])
        cor = np.concatenate([p[1] for p in pairs])
        print(f"**{title}** ({conf.size} beads)\n")
        print("| confidence | beads | mean confidence | fraction correct |")
        print("| --- | --- | --- | --- |")
        for r in S.reliability_table(conf, cor):
            print(f"| {r['conf_lo']:g}-{r['conf_hi']:g} | {r['n']} | {r['mean_conf']:.4f} | {r['accuracy']:.4f} |")
        print()

    # out-of-fold reference beads: pool the per-look tables
    edges = sorted({(r["conf_lo"], r["conf_hi"]) for r in rel["ref_oof"]})
    print("**Reference beads, out of fold (all looks)**\n")
    print("| confidence | beads | mean confidence | fraction correct |")
    print("| --- | --- | --- | --- |")
    for lo, hi in edges:
        rs = [r for r in rel["ref_oof"] if r["conf_lo"] == lo and r["n"]]
        n = sum(r["n"] for r in rs)
        mc = sum(r["n"] * r["mean_conf"] for r in rs) / n if n else float("nan")
        ac = sum(r["n"] * r["accuracy"] for r in rs) / n if n else float("nan")
        print(f"| {lo:g}-{hi:g} | {n} | {mc:.4f} | {ac:.4f} |")
    print()
    table("Mixed beds, located beads, tuning looks", rel["tuning"])
    table("Mixed beds, located beads, held-out looks", rel["held_out"])
    table("Unsupervised (c0 = 0.5), located beads, all looks", rel["unsup"])


def run() -> int:
    """main(), its stdout also written to ``--markdown PATH`` when given."""
    import contextlib
    import io

    from _markdown import Report

    if "--markdown" not in sys.argv[1:-1]:
        return main()
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        main()
    sys.stdout.write(buf.getvalue())
    rep = Report("species_looks.py", "Species labelling on every synthetic look",
                 f"Locator polarity {LP.polarity!r}; d = {D:g} px.")
    rep.text(buf.getvalue())
    rep.write(sys.argv[sys.argv.index("--markdown") + 1])
    return 0


if __name__ == "__main__":
    sys.exit(run())
