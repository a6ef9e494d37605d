"""Command line ``heap-imaging``: deposit concentration profiles from heap images.

Only parses arguments and calls :mod:`imaging`; see ``heap-imaging profile --help``.
"""

from __future__ import annotations

import argparse
import json
import sys

from heapseg import __version__
from heapseg.errors import CliParser, InputError, float_list, positive_float, positive_int, run_cli
from heapseg.inputs import check_input
from heapseg.io import output_dir, save_figure, write_json
from heapseg.outputs import add_force, check_out, out_arg

from .deposit import measure_deposit
from .surface import detect_free_surface

DESCRIPTION = """\
Light-particle concentration c_l(x) of the deposit in a heap image (Xiao et al. 2016, §2b):
a box in the fixed bed is rotated by the repose angle and sheared into a rectangle (one affine
map), every column of which holds material deposited at one streamwise position; the mean grey
level per column, calibrated between images of pure heavy and pure light beds, gives c_l."""

PROFILE_EPILOG = """\
box: give either
  --box X0,Y0,X1,Y1,X2,Y2,X3,Y3   corners upstream-top, downstream-top, downstream-bottom,
                                  upstream-bottom (px; top/bottom parallel to the surface,
                                  sides vertical), or
  --surface X0,Y0,X1,Y1 --below PX --height PX
                                  the free surface (upstream point first) and the box's
                                  vertical offset below it and vertical height (px), or
  --surface auto --below PX --height PX [--columns XA,XB]
                                  detect the surface and repose angle in the image; the box
                                  spans image columns XA..XB (default: the detected extent).

writes (atomically) DIR/deposit.csv  x_norm,c_light,c_light_raw,stderr,n_px[,x_m]
                    DIR/deposit.json box, affine map, calibration grey levels, alpha_deg, surface
                    DIR/deposit.png  image with the box, rectified strip, profile

IMAGE (and the references) may be stills (PNG/TIFF/JPEG, 8 or 16 bit, grey or colour) or a
video / multi-page TIFF / folder of frames of the static bed, averaged frame by frame.

example:
  heap-imaging profile demo/deposit.png --heavy-ref demo/heavy_ref.png \\
      --light-ref demo/light_ref.png --surface auto --below 30 --height 100 --out out/
"""


def _mixture(text: str):
    path, sep, c = text.rpartition("=")
    if not sep or not path:
        raise argparse.ArgumentTypeError(f"expected FILE=C (light fraction), got {text!r}")
    try:
        cv = float(c)
    except ValueError:
        raise argparse.ArgumentTypeError(f"light fraction must be a number, got {c!r}") from None
    return path, cv


def _surface(text: str):
    if text.strip().lower() == "auto":
        return "auto"
    return float_list(4)(text)


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="heap-imaging", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    q = sub.add_parser("profile", help="deposit light-concentration profile c_l(x) from a heap image",
                       description=DESCRIPTION, epilog=PROFILE_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("image", metavar="IMAGE", help="deposit image, video, TIFF stack or folder of frames")
    q.add_argument("--heavy-ref", required=True, metavar="H", help="image of a pure heavy bed (same framing)")
    q.add_argument("--light-ref", required=True, metavar="L", help="image of a pure light bed (same framing)")
    where = q.add_mutually_exclusive_group(required=True)
    where.add_argument("--box", type=float_list(8), metavar="X0,Y0,...,X3,Y3",
                       help="box corners UT,DT,DB,UB in pixels")
    where.add_argument("--surface", type=_surface, metavar="X0,Y0,X1,Y1|auto",
                       help="free surface, two points upstream first (px), or 'auto' to detect it")
    q.add_argument("--below", type=float, metavar="PX", help="vertical distance surface -> box top (px)")
    q.add_argument("--height", type=positive_float, metavar="PX", help="vertical box height (px)")
    q.add_argument("--columns", type=float_list(2), metavar="XA,XB",
                   help="image columns of the box's upstream and downstream edges (px; default surface extent)")
    bins = q.add_mutually_exclusive_group()
    bins.add_argument("--bins", type=positive_int, default=20, help="number of equal bins in x (default 20)")
    bins.add_argument("--bin-width", type=positive_float, metavar="M",
                      help="bin width along the surface in metres (needs --px-size)")
    q.add_argument("--px-size", type=positive_float, metavar="M", help="pixel size, metres per pixel (adds x_m)")
    q.add_argument("--calibration", choices=["columns", "mean"], default="columns",
                   help="references per rectified column (default; cancels uneven lighting, needs the same "
                        "framing) or their mean grey levels")
    q.add_argument("--ref-smooth", type=float, default=0.0, metavar="F",
                   help="smooth the reference column profiles (local linear fit, sigma as a fraction of the box "
                        "width, e.g. 0.02) when the references are beds other than the deposit's own "
                        "framing of beads; default 0 = exact column-by-column references")
    q.add_argument("--mixture", type=_mixture, action="append", default=[], metavar="FILE=C",
                   help="image of a mixture of known light fraction C (repeat for a multi-point calibration)")
    q.add_argument("--light-darker", action="store_true",
                   help="the light particles are the darker species (default: light is brighter)")
    q.add_argument("--oversample", type=positive_float, default=2.0,
                   help="rectified samples per image pixel (>= 1, default 2)")
    q.add_argument("--title", help="figure title")
    q.add_argument("--out", required=True, metavar="DIR", type=out_arg, help="output folder")
    add_force(q)

    d = sub.add_parser("surface", help="detect the free surface and repose angle in a heap image (prints JSON)")
    d.add_argument("image", metavar="IMAGE")
    _preview_parser(sub)
    return p


# --- heap-imaging preview (heapseg/inspect.py's deposit overlays) -------------------------------
def _preview_parser(sub):
    v = sub.add_parser("preview", help="the box, its bins and their c_l drawn on the still (seconds)",
                       description="Draw the geometry of 'heap-imaging profile' on the still and on each reference "
                                   "(DIR/deposit.png, heavy_ref.png, light_ref.png, preview.html): the surface line, "
                                   "the box and its bins filled with their c_l, the surface detected in the still, "
                                   "and every problem found. Exit status 1 if a problem was found.")
    v.add_argument("image", metavar="STILL", help="deposit image, video, TIFF stack or folder of frames")
    v.add_argument("--heavy-ref", required=True, metavar="H", help="image of a pure heavy bed (same framing)")
    v.add_argument("--light-ref", required=True, metavar="L", help="image of a pure light bed (same framing)")
    where = v.add_mutually_exclusive_group(required=True)
    where.add_argument("--box", type=float_list(8), metavar="X0,Y0,...,X3,Y3", help="box corners UT,DT,DB,UB (px)")
    where.add_argument("--surface", type=_surface, metavar="X0,Y0,X1,Y1|auto",
                       help="free surface, two points upstream first (px), or 'auto' to detect it")
    v.add_argument("--below", type=float, metavar="PX", help="vertical distance surface -> box top (px)")
    v.add_argument("--height", type=positive_float, metavar="PX", help="vertical box height (px)")
    v.add_argument("--columns", type=float_list(2), metavar="XA,XB", help="image columns of the box's edges (px)")
    v.add_argument("--bins", type=positive_int, default=20, help="number of equal bins in x (default 20)")
    v.add_argument("--px-size", type=positive_float, metavar="M", help="pixel size, metres per pixel")
    v.add_argument("--diameter-px", type=positive_float, default=10.0, metavar="D",
                   help="bead diameter (px): the surface line is flagged beyond 2 D from the detected one (default 10)")
    v.add_argument("--out", required=True, metavar="DIR", help="output folder")


def _preview(args) -> int:
    from heapseg.inspect import preview_deposit  # lazy: matplotlib, only for this command

    if args.box is None and (args.below is None or args.height is None):
        raise InputError("--surface needs --below PX and --height PX")
    check_out(args.out, [args.image, args.heavy_ref, args.light_ref], force=True)
    res = preview_deposit(args.image, args.heavy_ref, args.light_ref, args.out, surface=args.surface,
                          below=args.below, height=args.height, box=args.box, columns=args.columns, bins=args.bins,
                          px_size=args.px_size, diameter_px=args.diameter_px)
    for q in res.problems:
        print(f"heap-imaging: {q.severity}: {q.picture}: {' '.join(q.message.split())}", file=sys.stderr)
    print(f"preview: {res.html}  ({len(res.pictures)} pictures, {res.seconds:.1f} s)")
    return 0 if res.ok else 1
# --- end heap-imaging preview ---------------------------------------------------------------------


def _profile(args) -> int:
    from .plot import deposit_figure  # lazy: matplotlib (~1 s) only for the profile's figure, not `surface`/--help

    check_out(args.out, [args.image, args.heavy_ref, args.light_ref,
                         *(m[0] for m in (args.mixture or []) if isinstance(m, (tuple, list)))], force=args.force)
    for what, pth in (("image", args.image), ("--heavy-ref", args.heavy_ref), ("--light-ref", args.light_ref)):
        check_input(pth, what)
    if args.box is not None:
        if args.below is not None or args.height is not None or args.columns is not None:
            raise InputError("--below, --height and --columns go with --surface, not with --box")
    else:
        if args.below is None or args.height is None:
            raise InputError("--surface needs --below PX and --height PX")
    res = measure_deposit(
        args.image, args.heavy_ref, args.light_ref, box=args.box, surface=args.surface, below=args.below,
        height=args.height, columns=args.columns, bins=args.bins, bin_width=args.bin_width,
        px_size=args.px_size, calibration=args.calibration, ref_smooth=args.ref_smooth,
        mixtures=args.mixture or None, light_darker=args.light_darker, oversample=args.oversample)
    fig = deposit_figure(res, title=args.title)
    with output_dir(args.out) as tmp:
        res.profile.to_csv(tmp / "deposit.csv", index=False)
        write_json(tmp / "deposit.json", res.to_json())
        save_figure(fig, tmp / "deposit.png")
    src = res.surface_source
    extra = ""
    if res.surface is not None:
        s = res.surface
        extra = f", surface ({src}) ({s.x0:.1f}, {s.y0:.1f})-({s.x1:.1f}, {s.y1:.1f}) px"
    print(f"deposit profile: {len(res.profile)} bins, mean c_light = {res.to_json()['mean_c_light']:.3f}, "
          f"alpha = {res.alpha_deg:.2f} deg{extra} -> {args.out}/deposit.csv, deposit.json, deposit.png")
    return 0


def _surface_cmd(args) -> int:
    s, alpha = detect_free_surface(args.image)
    print(json.dumps({"surface": s.points, "alpha_deg": alpha, "L_px": s.length, "units": "px"}))
    return 0


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "profile":
        return _profile(args)
    if args.command == "preview":
        return _preview(args)
    return _surface_cmd(args)


def main(argv=None) -> int:
    return run_cli(_main, argv, prog="heap-imaging")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
