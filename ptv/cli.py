"""Command line ``heap-ptv``: ``track`` a heap video, recompute ``fields`` from saved tracks,
measure the species ``segregation`` velocity from them.

Only parses arguments and calls :mod:`heapseg.ptv.run` and :mod:`heapseg.segregation`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings
from pathlib import Path

from heapseg import __version__
from heapseg.errors import (
    CliParser,
    HeapsegWarning,
    InputError,
    cli_flags,
    cli_terms,
    float_list,
    fraction,
    positive_float,
    run_cli,
)
from heapseg.inputs import check_input
from heapseg.kinematics.fields import Bins
from heapseg.outputs import add_force, check_out, out_arg
from heapseg.ptv.run import rebin, track
from heapseg.ptv.tracker import TrackParams
from heapseg.sanity import track_folder_warnings

__all__ = ["FLAGS", "build_parser", "main"]

#: library parameters (named in its errors) -> this CLI's flags
FLAGS = cli_flags("diameter_px", "px_size", "fps", "frames", "surface", "background", "polarity", "workers",
                  "density_ratio", "diameter", "max_lag", "heavy_ref", "light_ref", "label_every",
                  "segment_frames", "close_gaps", memory="--link-memory")


def _bins_args(p):
    p.add_argument("--bin-x", type=positive_float, default=5.0, help="streamwise bin width, particle diameters (default 5)")
    p.add_argument("--bin-z", type=positive_float, default=0.5, help="normal bin height, particle diameters (default 0.5)")
    p.add_argument("--depth", type=positive_float, default=14.0,
                   help="deepest bin below the surface, particle diameters (default 14)")


def _surface(text):
    if text.strip().lower() in ("auto", "none"):
        return text.strip().lower()
    return float_list(4)(text)


def _roi(text):
    try:
        v = [float(a) for a in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not numbers: {text!r}") from None
    if len(v) < 6 or len(v) % 2:
        raise argparse.ArgumentTypeError(f"need x,y pairs of three or more vertices, got {len(v)} numbers")
    return tuple(zip(v[0::2], v[1::2]))


def build_parser() -> argparse.ArgumentParser:
    ap = CliParser(prog="heap-ptv", description=(
        "Particle tracking velocimetry in the flowing layer of a bounded heap (paper §2b, §3): "
        "u(x,z), u_s(x), delta, k, w(z), q, rise velocity and diffusivity D."))
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("track", help="locate, link and measure the kinematics of a video",
                       description="Track particles in VIDEO and write tracks.parquet, field.csv, profiles.csv, "
                                   "kinematics.json, kinematics.png, diffusion.png into --out (atomically). "
                                   "With --fps and --px-size all results are in metres and seconds, "
                                   "otherwise in pixels and frames (kinematics.json 'units' says which).")
    t.add_argument("video", help="video file (AVI/MP4...), multi-page TIFF, Phantom .cine, or a folder of numbered images")
    t.add_argument("--diameter-px", type=float, required=True, help="particle diameter, pixels")
    t.add_argument("--surface", type=_surface, required=True,
                   help="free surface at the first frame as X0,Y0,X1,Y1 image pixels (upstream/feed-zone edge first), "
                        "or 'auto' to detect it (repose angle and position), or 'none' for any granular video without a heap: "
                        "tracked in the image frame (whole frame or --roi), writing tracks.parquet and image_field.csv "
                        "(square bins of --bin-x diameters); the heap kinematics are then not measured")
    t.add_argument("--fps", type=float, default=None, help="frame rate, frames per second (with --px-size: SI output)")
    t.add_argument("--px-size", type=float, default=None, help="pixel size, metres per pixel (with --fps: SI output)")
    t.add_argument("--frames", default=None, help="frame range A:B[:S] (0-based, B exclusive, step S)")
    t.add_argument("--background", default=None,
                   help="static background image (same size as the frames) subtracted before locating")
    t.add_argument("--polarity", choices=("auto", "bright", "dark", "both", "any"), default="auto",
                   help="auto (default): bright or any, whichever finds the beads of the references (or of the "
                        "first frames), said on stderr and in kinematics.json; bright: beads brighter than their "
                        "surroundings; dark; both; any: centres of radial symmetry of the edges, for clear glass "
                        "(a bright rim around what lies behind it) next to steel; give --background when a "
                        "textured backdrop is in view")
    t.add_argument("--roi", type=_roi, default=None, metavar="X0,Y0,X1,Y1,...",
                   help="polygon (three or more vertices, image pixels): detections outside it are dropped")
    t.add_argument("--heavy-ref", default=None, metavar="IMG",
                   help="still or short video of a pure heavy bed (same lighting and bead size): with --light-ref, "
                        "the species are labelled by a classifier trained on them (cross-validated accuracy in "
                        "kinematics.json species_model)")
    t.add_argument("--light-ref", default=None, metavar="IMG", help="still or short video of a pure light bed")
    t.add_argument("--label-every", type=int, default=3, metavar="K",
                   help="with references, label the beads of every K-th frame; each track takes the mean of its "
                        "labelled rows (default 3)")
    t.add_argument("--feed-light-fraction", type=fraction, default=None, dest="c0",
                   help="light fraction of the feed c0: without references, the labels near the inlet are checked "
                        "against it")
    t.add_argument("--workers", type=int, default=2,
                   help="processes (default 2; 0 = in the main process): a long video is cut into segments, each "
                        "decoded, located and linked by one of them, then stitched; a shorter one is decoded once "
                        "and located by them")
    t.add_argument("--segment-frames", type=int, default=None, metavar="N",
                   help="frames per segment of a long video (default 1000; 0 = never segment); finished segments "
                        "are kept under OUT/.heapseg-staging, so the same command after a crash resumes")
    memory = TrackParams.__dataclass_fields__["memory"].default
    t.add_argument("--link-memory", type=int, default=memory, metavar="FRAMES", dest="memory",
                   help=f"frames a bead may go undetected and keep its track (default {memory}); the frames a bead "
                        "is missed in are not random, and tracks cut there bias D (docs/ptv.md)")
    gaps = TrackParams.__dataclass_fields__["close_gaps"].default
    t.add_argument("--close-gaps", type=int, default=gaps, metavar="FRAMES",
                   help=f"after linking, join the tracks of a bead missed for up to FRAMES frames where the two "
                        f"extrapolate onto each other within half a diameter (default {gaps}: off; docs/ptv.md)")
    t.add_argument("--max-lag", type=positive_float, default=None, metavar="SECONDS",
                   help="longest lag of the MSD for D, seconds (needs --fps; default 256 frames)")
    t.add_argument("--out", required=True, type=out_arg, help="output folder")
    add_force(t)
    _bins_args(t)
    f = sub.add_parser("fields", help="recompute fields, profiles and kinematics.json from a track folder",
                       description="Re-bin the saved tracks of a 'heap-ptv track' folder DIR (no tracking) and "
                                   "rewrite field.csv, profiles.csv, kinematics.json and the figures.")
    f.add_argument("dir", help="output folder of 'heap-ptv track'")
    _bins_args(f)
    g = sub.add_parser("segregation", help="segregation velocity and S_D per species (paper Figure 7a)",
                       description="From the tracks of a 'heap-ptv track' folder DIR: the segregation velocity "
                                   "w_s,i = w_i - w per bin and species against gamma_dot (1 - c_i), its slope S_D "
                                   "for light and heavy (eq. 3.3) with a bootstrap 95 % interval over tracks, "
                                   "C = S_D/(d ln R_D) (eq. 3.4) and S_D(c). Writes DIR/segregation.csv, "
                                   "DIR/segregation_asymmetry.csv, DIR/segregation.png and adds S_D, S_D_light, "
                                   "S_D_heavy, S_D_ci, C to DIR/kinematics.json (atomically; lengths in its units).")
    g.add_argument("dir", help="output folder of 'heap-ptv track'")
    g.add_argument("--density-ratio", type=positive_float, default=None,
                   help="R_D = rho_heavy / rho_light; with the diameter gives C = S_D/(d ln R_D)")
    g.add_argument("--diameter", type=positive_float, default=None,
                   help="particle diameter in the length unit of DIR/kinematics.json (metres if tracked with "
                        "--px-size, else pixels); default: the diameter recorded there")
    g.add_argument("--feed-light-fraction", type=fraction, default=None,
                   help="light volume fraction of the feed (e.g. 0.5): calibrates the species detection ratio "
                        "on the inlet flux instead of on the gaps inside tracks")
    # (segregation.estimate.DRIFTS, written out: building the parser must not load the estimator;
    # a test keeps the two equal)
    g.add_argument("--drift", choices=("auto", "fick", "lag", "flux"), default="auto",
                   help="what a bin's normal velocity is: 'fick' the one-frame flux plus D dln(c_i)/dz (the "
                        "default 'auto' when D is known), 'lag' displacements over 3 memory times, 'flux' "
                        "one-frame displacements (docs/segregation.md: on exact walks 'fick' is right, on the "
                        "DEM 'lag' is)")
    _preview_parser(sub)
    return ap


# --- heap-ptv preview (heapseg/inspect.py's video overlays) ---------------------------------------
def _preview_parser(sub):
    v = sub.add_parser("preview", help="the surface line, tracked band and a few frames' tracks drawn (seconds)",
                       description="Track a few frames at each end of VIDEO with the options of 'heap-ptv track' "
                                   "and draw them (DIR/video_first.png, video_last.png, preview.html): the surface "
                                   "line as the tracker follows it, the tracked band, the detections coloured by "
                                   "species, their displacements, the surface detected from the beads, and every "
                                   "problem found. Exit status 1 if a problem was found.")
    v.add_argument("video", help="video file, multi-page TIFF, Phantom .cine, or a folder of numbered images")
    v.add_argument("--diameter-px", type=positive_float, required=True, help="particle diameter, pixels")
    v.add_argument("--surface", type=_surface, default="auto",
                   help="free surface at the first frame as X0,Y0,X1,Y1 image pixels (upstream first), or 'auto'")
    v.add_argument("--roi", type=_roi, default=None, metavar="X0,Y0,X1,Y1,...",
                   help="polygon (three or more vertices, image pixels): detections outside it are dropped")
    v.add_argument("--polarity", choices=("auto", "bright", "dark", "both", "any"), default="auto",
                   help="the locator, as for 'heap-ptv track' (default auto)")
    v.add_argument("--frames", default=None, help="frame range A:B[:S] (0-based, B exclusive, step S)")
    v.add_argument("--background", default=None, help="static background image subtracted before locating")
    v.add_argument("--heavy-ref", default=None, metavar="IMG", help="pure heavy bed (with --light-ref: species)")
    v.add_argument("--light-ref", default=None, metavar="IMG", help="pure light bed")
    v.add_argument("--n-frames", type=int, default=4, metavar="K", help="frames tracked at each end (default 4)")
    v.add_argument("--out", required=True, help="output folder")


def _preview(args) -> int:
    from heapseg.inspect import preview_video  # lazy: matplotlib, only for this command

    if args.surface == "none":
        raise InputError("--surface none: preview draws a heap's surface; give X0,Y0,X1,Y1 or auto")
    if (args.heavy_ref is None) != (args.light_ref is None):
        raise InputError("give both --heavy-ref and --light-ref or neither")
    check_out(args.out, [args.video, args.background, args.heavy_ref, args.light_ref], force=True)
    res = preview_video(args.video, args.diameter_px, args.out, surface=args.surface, roi=args.roi,
                        polarity=args.polarity, frames=args.frames, background=args.background,
                        heavy_ref=args.heavy_ref, light_ref=args.light_ref, n_frames=max(3, args.n_frames))
    for q in res.problems:
        print(f"heap-ptv: {q.severity}: {q.picture}: {' '.join(q.message.split())}", file=sys.stderr)
    print(f"preview: {res.html}  ({len(res.pictures)} pictures, {res.seconds:.1f} s)")
    return 0 if res.ok else 1
# --- end heap-ptv preview -------------------------------------------------------------------------


@cli_terms(FLAGS)
def _main(argv=None):
    args = build_parser().parse_args(argv)
    if args.cmd == "segregation":
        return _segregation(args)
    if args.cmd == "preview":
        return _preview(args)

    bins = Bins(args.bin_x, args.bin_z, args.depth)
    if args.cmd == "track":
        # values checked by the library (one-line InputError naming the option)

        if args.max_lag is not None and args.fps is None:
            raise InputError("--max-lag is in seconds: give --fps (and --px-size) too")
        if (args.heavy_ref is None) != (args.light_ref is None):
            raise InputError("give both --heavy-ref and --light-ref or neither")
        if args.segment_frames is not None and args.segment_frames < 0:
            raise InputError(f"--segment-frames must be >= 0, got {args.segment_frames}")
        if args.label_every < 1:
            raise InputError(f"--label-every must be >= 1, got {args.label_every}")
        _check_line(args.surface, args.diameter_px)
        for what, pth in (("video", args.video), ("--heavy-ref", args.heavy_ref), ("--light-ref", args.light_ref),
                          ("--background", args.background)):
            if pth is not None:
                check_input(pth, what)
        check_out(args.out, [args.video, args.heavy_ref, args.light_ref, args.background], force=args.force)
        # (warnings, e.g. the species check's, are printed one line each by run_cli)
        s = track(args.video, args.diameter_px, args.out, surface=args.surface, fps=args.fps,
                  px_size=args.px_size, frames=args.frames, bins=bins,
                  params=TrackParams(args.diameter_px, depth=args.depth, workers=max(0, args.workers),
                                     polarity=args.polarity, background=args.background, roi=args.roi,
                                     memory=args.memory, close_gaps=args.close_gaps),
                  max_lag=args.max_lag, heavy_ref=args.heavy_ref, light_ref=args.light_ref, c0=args.c0,
                  label_every=args.label_every, segment_frames=args.segment_frames).summary
        _warn_implausible(args.out, args.video, args.background)
    else:
        s = rebin(args.dir, bins).summary
    pol = s.get("polarity") or {}
    if pol.get("reason"):  # polarity auto's choice: an information line on stderr (-q hides it)
        logging.getLogger("heapseg.ptv").info(pol["reason"])
    u = s["units"]
    if s.get("frame") == "image":
        print(f"units {u}: image frame, {s['n_tracks']} tracks in {s['n_frames']} frames, "
              f"{s['n_rows'] / max(s['n_frames'], 1):.1f} detections per frame; heap kinematics {s['heap_kinematics']}")
        return 0
    print(f"units {u}: alpha {s['alpha_deg']:.2f} deg, u_s(0) {s['us_inlet']:.4g}, L {s['L']:.4g}, "
          f"delta {s['delta']:.4g}, k {s['k']:.3g}, q {s['q']:.4g}, rise {s['rise_velocity']:.4g}, "
          f"D {s['D']:.4g}, {s['n_tracks']} tracks in {s['n_frames']} frames")
    sm = s.get("species_model") or {}
    if sm.get("cv_accuracy") is not None:
        print(f"species: reference-trained, cross-validated accuracy {sm['cv_accuracy']:.4f}")
    return 0


def _check_line(surface, diameter_px) -> None:
    """A hand-drawn surface line as the experiment file's: at least 20 px and 3 diameters long."""
    if not isinstance(surface, (list, tuple)):
        return
    length = float(((surface[2] - surface[0]) ** 2 + (surface[3] - surface[1]) ** 2) ** 0.5)
    need = max(20.0, 3.0 * float(diameter_px or 0))
    if not length >= need:
        raise InputError(f"--surface line is {length:.3g} px long: too short to give the repose angle and L "
                         f"(need at least {need:g} px: 20 px and 3 bead diameters)")


def _warn_implausible(folder, video, background) -> None:
    """One warning line for each physically implausible number of the track (heapseg/sanity.py)."""
    for msg in track_folder_warnings(folder, video=video, background=background):
        warnings.warn(msg, HeapsegWarning, stacklevel=2)


def _segregation(args) -> int:
    # (the segregation analysis is loaded only by this command: heap-ptv track does not need it)
    from heapseg.segregation import SegregationWarning, run_segregation, summary_line


    if args.density_ratio is not None and args.density_ratio < 1:
        raise InputError(f"--density-ratio = {args.density_ratio:g} < 1: R_D is rho_heavy / rho_light (>= 1); "
                         f"label the denser species as heavy")

    with warnings.catch_warnings(record=True) as caught:  # warnings as one line each
        warnings.simplefilter("always", SegregationWarning)
        res = run_segregation(args.dir, density_ratio=args.density_ratio, diameter=args.diameter,
                              c_feed=args.feed_light_fraction, drift=args.drift)
    for w in caught:
        if issubclass(w.category, SegregationWarning):
            print(f"heap-ptv: warning: {w.message}", file=sys.stderr)
    kin = json.loads((Path(args.dir) / "kinematics.json").read_text())
    print(summary_line(res, kin.get("units", "px,frame"), kin.get("C")))
    return 0


def main(argv=None) -> int:
    return run_cli(_main, argv)
