"""S_D of a glass-steel synthetic video with segregation, with the reference-trained species labels.

    .venv/bin/python benchmarks/species_sd.py OUT_DIR [LOOK] [N1]

A streamed HeapVideo (as tests/test_ptv_segregation_long.py: 3300 frames, the first 300
start-up; S_D = 1 px = 0.1 d, the paper's glass-steel ratio) rendered in a glass-steel look of
synthetic.looks (clear glass, default over a dark backdrop under frontal light), written as a
lossless TIFF stack, tracked by heapseg.ptv.track (its own labels: learn_species on one
appearance number), then relabelled frame by frame with species (a classifier trained on
pure heavy and pure light reference images of the same look, full frames) and analysed with
measure_segregation.  Prints per-detection label accuracy against the truth (nearest true bead
within 0.3 d), and S_D with both labellings and from the exact trajectories.

    .venv/bin/python benchmarks/species_sd.py OUT_DIR LOOK N1 wired [POLARITY [bg]]

The wired chain instead: ``track(..., heavy_ref=, light_ref=, c0=0.5)`` with the locator at
POLARITY (default "any"), i.e. the tracker's own reference-trained labels and ``p_light``
per row, then measure_segregation (whose interval includes the labelling uncertainty).
``bg``: subtract the static background (the empty cell: the look's backdrop rendered without
beads, mean of four noise draws), as ``heap-ptv track --background`` does.

Either form takes ``--markdown PATH``: the result as a markdown table too (benchmarks/README.md).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from heapseg.geometry import Surface
from heapseg import species as S
from heapseg.ptv import train_from_references
from heapseg.frames import open_video
from heapseg.ptv.locate import LocateParams
from heapseg.ptv import TrackParams, load_tracks, track
from heapseg.segregation import measure_segregation
from heapseg.synthetic.looks import LOOKS, look_style, render_pure
from heapseg.synthetic.video import HeapVideo
from heapseg.synthetic.writers import write_video

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_ptv_segregation import truth_tracks  # noqa: E402

N0, SD, D = 300, 1.0, 10.0


def label_accuracy(tracks, video, start):
    """Fraction of tracked rows whose label matches the nearest true bead (within 0.3 d)."""
    by_frame = tracks.groupby("frame").indices
    ok = n = 0
    for st in video.states(start, video.n_frames):
        idx = by_frame.get(st.frame - start)
        if idx is None:
            continue
        sub = tracks.iloc[idx]
        dd, j = cKDTree(np.c_[st.x, st.y]).query(sub[["x", "y"]].to_numpy(float))
        m = dd < 0.3 * D
        ok += int(np.sum((sub["species"].to_numpy()[m] == "light") == st.light[j[m]]))
        n += int(m.sum())
    return ok / max(n, 1), n


def _rendered(out, look, n1):
    """The glass-steel video with segregation as a TIFF stack in OUT (rendered once)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lk = LOOKS[look]
    shape = (580, 560)
    style = look_style(look, shape, seed=101)
    video = HeapVideo.fitting(n1, shape=shape, x1=1600.0, diameter_px=D, us_inlet=4.0, delta=80.0, D=0.08,
                              sd=SD, heavy_material=lk.heavy, light_material=lk.light, style=style, seed=3)
    t = time.time()
    tif = out / "video.tiff"
    if not tif.exists():
        write_video(video, tif, "tiff", start=N0, stop=n1, progress=False)
    print(f"rendered {n1 - N0} frames in {time.time() - t:.0f} s", flush=True)
    return out, video, tif, shape


def main(out, look="steel-clearglass-dark-frontal", n1=3300):
    out, video, tif, shape = _rendered(out, look, n1)
    s0 = video.surface_at(N0)
    x_end = shape[1] - 10.0
    trk = out / "trk"
    t = time.time()
    if not (trk / "kinematics.json").exists():
        track(tif, D, trk, surface=Surface(s0.x0, s0.y0, x_end, float(s0.y_at(x_end))).points,
              params=TrackParams(D, polarity="both"), progress=False)
    print(f"tracked in {time.time() - t:.0f} s", flush=True)
    tracks, kin = load_tracks(trk)
    res = {"look": look, "n_frames": n1 - N0, "sd_set_px": SD}
    exact = measure_segregation(*truth_tracks(video, start=N0), n_boot=50, warn=False)
    res["exact"] = {"sd": exact.sd, "sd_light": exact.sd_light, "sd_heavy": exact.sd_heavy}
    acc, n = label_accuracy(tracks, video, N0)
    base = measure_segregation(tracks, kin, n_boot=50, warn=False, c_feed=0.5)
    res["tracker_labels"] = {"accuracy": acc, "n": n, "light_fraction": float(np.mean(tracks["species"] == "light")),
                             "sd": base.sd, "sd_light": base.sd_light, "sd_heavy": base.sd_heavy,
                             "sd_ci": list(base.sd_ci)}
    print("tracker labels", res["tracker_labels"], flush=True)
    # pure references: full frames of the same look and size, another backdrop realisation
    hs = [render_pure(look, "heavy", shape=shape, seed=s)[0] for s in (41, 43)]
    ls = [render_pure(look, "light", shape=shape, seed=s)[0] for s in (42, 44)]
    clf = train_from_references(hs, ls, D, locate_params=LocateParams(D, polarity="both"))
    t = time.time()
    rel = S.label_tracks(tracks, open_video(tif), clf)
    print(f"relabelled in {time.time() - t:.0f} s", flush=True)
    acc, n = label_accuracy(rel, video, N0)
    mine = measure_segregation(rel, kin, n_boot=50, warn=False, c_feed=0.5)
    res["species_labels"] = {"cv_accuracy": clf.cv_accuracy, "n_train": list(clf.n_train), "accuracy": acc, "n": n,
                             "light_fraction": float(np.mean(rel["species"] == "light")),
                             "median_conf": float(rel["species_conf"].median()),
                             "sd": mine.sd, "sd_light": mine.sd_light, "sd_heavy": mine.sd_heavy,
                             "sd_ci": list(mine.sd_ci)}
    print("species labels", res["species_labels"], flush=True)
    (out / "result.json").write_text(json.dumps(res, indent=1, default=float))
    print(json.dumps(res, indent=1, default=float))
    return res


def main_wired(out, look, n1, polarity="any", bg=""):
    out, video, tif, shape = _rendered(out, look, n1)
    s0 = video.surface_at(N0)
    x_end = shape[1] - 10.0
    hs = [render_pure(look, "heavy", shape=shape, seed=s)[0] for s in (41, 43)]
    ls = [render_pure(look, "light", shape=shape, seed=s)[0] for s in (42, 44)]
    background = None
    if bg == "bg":
        import cv2

        from heapseg.synthetic.render import render_frame
        e = np.zeros(0)
        lk, style = LOOKS[look], look_style(look, shape, seed=101)
        b = np.mean([render_frame(shape, e, e, e, e.astype(bool), heavy_material=lk.heavy,
                                  light_material=lk.light, style=style, rng=k).astype(float) for k in range(4)], axis=0)
        background = out / "background.png"
        cv2.imwrite(str(background), np.clip(np.rint(b), 0, 255).astype(np.uint8))
    trk = out / f"trk-{polarity}{'-bg' if background else ''}"
    t = time.time()
    if not (trk / "kinematics.json").exists():
        track(tif, D, trk, surface=Surface(s0.x0, s0.y0, x_end, float(s0.y_at(x_end))).points,
              params=TrackParams(D, polarity=polarity, background=str(background) if background else None), progress=False,
              heavy_ref=hs, light_ref=ls, c0=0.5)
    print(f"tracked with references in {time.time() - t:.0f} s", flush=True)
    tracks, kin = load_tracks(trk)
    exact = measure_segregation(*truth_tracks(video, start=N0), n_boot=50, warn=False, c_feed=0.5)
    acc, n = label_accuracy(tracks, video, N0)
    soft = measure_segregation(tracks, kin, n_boot=100, warn=False, c_feed=0.5)
    hard = measure_segregation(tracks.drop(columns=["p_light"]), kin, n_boot=100, warn=False, c_feed=0.5)
    res = {"look": look, "polarity": polarity, "background": bool(background), "n_frames": n1 - N0, "sd_set_px": SD, "rows": len(tracks),
           "matched_rows": n, "accuracy": acc, "light_fraction": float(np.mean(tracks["species"] == "light")),
           "species_model": {k: kin["species_model"].get(k) for k in ("kind", "cv_accuracy", "n_train", "max_conf")},
           "exact": {"sd": exact.sd, "sd_ci": list(exact.sd_ci)},
           "with_p_light": {"sd": soft.sd, "sd_light": soft.sd_light, "sd_heavy": soft.sd_heavy,
                            "sd_ci": list(soft.sd_ci), "sd_corrected": soft.sd_corrected,
                            "label_error": soft.label_error},
           "labels_as_certain": {"sd": hard.sd, "sd_ci": list(hard.sd_ci)}}
    (out / f"result-wired-{polarity}{'-bg' if background else ''}.json").write_text(json.dumps(res, indent=1, default=float))
    print(json.dumps(res, indent=1, default=float))
    return res


def markdown(res, path) -> None:
    """The result of either form as a markdown table (S_D in px against the set value)."""
    from _markdown import Report

    rep = Report("species_sd.py", "S_D of a glass-steel video with segregation, by labelling",
                 f"Look {res['look']}, {res['n_frames']} frames, S_D set to {res['sd_set_px']:g} px.")
    rows = [["exact trajectories", "", f"{res['exact']['sd']:.3f}"]]
    for key in ("tracker_labels", "species_labels", "with_p_light", "labels_as_certain"):
        if key in res:
            r = res[key]
            rows.append([key.replace("_", " "), f"{r['accuracy']:.4f}" if "accuracy" in r else "", f"{r['sd']:.3f}"])
    if "accuracy" in res:
        rows[1][1] = f"{res['accuracy']:.4f}"
    rep.table(["labels", "right (per detection)", "S_D px"], rows)
    rep.write(path)


if __name__ == "__main__":
    argv = sys.argv[1:]
    md = None
    if "--markdown" in argv:
        i = argv.index("--markdown")
        md, argv = argv[i + 1], argv[:i] + argv[i + 2:]
    if len(argv) > 3 and argv[3] == "wired":
        res = main_wired(argv[0], argv[1], int(argv[2]), *(argv[4:6]))
    else:
        res = main(*argv[0:1], *(argv[1:2]), *(int(v) for v in argv[2:3]))
    if md:
        markdown(res, md)
