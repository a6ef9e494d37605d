"""Command line ``heap-ptv``: ``track`` a heap video, recompute ``fields`` from saved tracks.

Only parses arguments and calls :mod:`ptv.pipeline`.
"""

from __future__ import annotations

import argparse

from heapseg.errors import float_list, positive_float, run_cli


def _bins_args(p):
    p.add_argument("--bin-x", type=positive_float, default=5.0, help="streamwise bin width, particle diameters (default 5)")
    p.add_argument("--bin-z", type=positive_float, default=0.5, help="normal bin height, particle diameters (default 0.5)")
    p.add_argument("--depth", type=positive_float, default=14.0,
                   help="deepest bin below the surface, particle diameters (default 14)")


def _surface(text):
    if text.strip().lower() == "auto":
        return "auto"
    return float_list(4)(text)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="heap-ptv", description=(
        "Particle tracking velocimetry in the flowing layer of a bounded heap (paper §2b, §3): "
        "u(x,z), u_s(x), delta, k, w(z), q, rise velocity and diffusivity D."))
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("track", help="locate, link and measure the kinematics of a video",
                       description="Track particles in VIDEO and write tracks.csv.gz, field.csv, profiles.csv, "
                                   "kinematics.json, kinematics.png, diffusion.png into --out (atomically). "
                                   "With --fps and --px-size all results are in metres and seconds, "
                                   "otherwise in pixels and frames (kinematics.json 'units' says which).")
    t.add_argument("video", help="video file (AVI/MP4...), multi-page TIFF, Phantom .cine, or a folder of numbered images")
    t.add_argument("--diameter-px", type=float, required=True, help="particle diameter, pixels")
    t.add_argument("--surface", type=_surface, required=True,
                   help="free surface at the first frame as X0,Y0,X1,Y1 image pixels (upstream/feed-zone edge first), "
                        "or 'auto' to detect it (repose angle and position)")
    t.add_argument("--fps", type=float, default=None, help="frame rate, frames per second (with --px-size: SI output)")
    t.add_argument("--px-size", type=float, default=None, help="pixel size, metres per pixel (with --fps: SI output)")
    t.add_argument("--frames", default=None, help="frame range A:B[:S] (0-based, B exclusive, step S)")
    t.add_argument("--workers", type=int, default=2, help="locating processes (default 2; 0 = in the main process)")
    t.add_argument("--out", required=True, help="output folder")
    _bins_args(t)
    f = sub.add_parser("fields", help="recompute fields, profiles and kinematics.json from a track folder",
                       description="Re-bin the saved tracks of a 'heap-ptv track' folder DIR (no tracking) and "
                                   "rewrite field.csv, profiles.csv, kinematics.json and the figures.")
    f.add_argument("dir", help="output folder of 'heap-ptv track'")
    _bins_args(f)
    return ap


def _main(argv=None):
    args = build_parser().parse_args(argv)
    from .fields import Bins

    bins = Bins(args.bin_x, args.bin_z, args.depth)
    if args.cmd == "track":
        # values checked by the library (one-line InputError naming the option)
        from .pipeline import TrackParams, track

        s = track(args.video, args.diameter_px, args.out, surface=args.surface, fps=args.fps,
                  px_size=args.px_size, frames=args.frames, bins=bins,
                  params=TrackParams(args.diameter_px, depth=args.depth, workers=max(0, args.workers)))
    else:
        from .pipeline import kinematics

        s = kinematics(args.dir, bins)
    u = s["units"]
    print(f"units {u}: alpha {s['alpha_deg']:.2f} deg, u_s(0) {s['us_inlet']:.4g}, L {s['L']:.4g}, "
          f"delta {s['delta']:.4g}, k {s['k']:.3g}, q {s['q']:.4g}, rise {s['rise_velocity']:.4g}, "
          f"D {s['D']:.4g}, {s['n_tracks']} tracks in {s['n_frames']} frames")
    return 0


def main(argv=None) -> int:
    return run_cli(_main, argv)
