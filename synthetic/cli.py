"""Command line ``heap-synth`` (also ``python -m synthetic``): synthetic heap images with truth.

Only parses arguments and calls :mod:`synthetic`; see ``heap-synth <command> --help``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from heapseg import __version__
from heapseg.errors import (CliParser, InputError, float_list, fraction, nonnegative_float, positive_float,
                            positive_int, run_cli)
from heapseg.outputs import add_force, check_out, out_arg

DESCRIPTION = """\
Synthetic images and high-speed videos of a quasi-2D bounded heap (Xiao et al. 2016) with exact
ground truth: beads rendered as shaded spheres (steel dark with a specular spot, ceramic white,
glass grey with a bright rim), dense packings with a +-10 % size spread, camera noise, blur and
uneven illumination.  Pixels and frames throughout unless stated; image x right, y down.

commands:
  deposit     a still of the segregated fixed bed, pure heavy / light references, truth.json
  video       a video of steady heap flow (eqs. 3.1-3.3), trajectories.csv.gz, truth.json
  experiment  a complete small experiment (deposit stills, video, truth.json, experiment.toml)
  dem         a DEM heap in LAMMPS (optional extra heapseg[dem]) as an experiment folder with truth"""

EPILOG = """\
examples:
  heap-synth experiment --out demo/
  heap-synth deposit --out dep/ --profile model:189,0.21 --light glass --seed 3
  heap-synth deposit --out dep/ --profile prediction.csv --bit-depth 16
  heap-synth video --out vid/ --frames 200 --format tiff --D 0.06 --sd 1.0
  heap-synth dem --out dem/ --density-ratio 3.04 --seconds 2
"""

MATERIALS = ("steel", "glass", "ceramic", "hd_ceramic")


class _Parser(CliParser):
    """argparse with one-line errors (``prog: error: message``)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _nonneg_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def _layer_c(text):
    if str(text).lower() == "none":
        return None
    return fraction(text)


def _add_common(p, *, shape_default):
    g = p.add_argument_group("output")
    g.add_argument("--out", required=True, metavar="DIR", type=out_arg, help="output folder (written atomically)")
    add_force(g)
    g.add_argument("--seed", type=_nonneg_int, default=0, help="seed of everything random (default 0)")
    g = p.add_argument_group("geometry (pixels)")
    g.add_argument("--width", type=positive_int, default=shape_default[1], help=f"image width (default {shape_default[1]})")
    g.add_argument("--height", type=positive_int, default=shape_default[0], help=f"image height (default {shape_default[0]})")
    g.add_argument("--surface", type=float_list(4), metavar="X0,Y0,X1,Y1",
                   help="free surface: upstream point (feed-zone edge, x = 0) first, downstream end (wall) second")
    g.add_argument("--alpha", type=positive_float, metavar="DEG",
                   help="repose angle in degrees when --surface is not given (default 20)")
    _diameter_args(g, "mean bead diameter")
    g.add_argument("--spread", type=fraction, default=0.10,
                   help="relative half-width of the uniform diameter spread (default 0.10 = +-10 %%)")
    g.add_argument("--px-size", type=positive_float, default=3.0e-4, help="pixel size, m/px (default 3e-4)")
    g.add_argument("--fps", type=positive_float, default=400.0, help="frame rate, 1/s (default 400)")
    g = p.add_argument_group("beads and camera")
    g.add_argument("--heavy", choices=MATERIALS, default="steel", help="heavy species look (default steel)")
    g.add_argument("--light", choices=MATERIALS, default="ceramic", help="light species look (default ceramic)")
    g.add_argument("--bit-depth", type=int, choices=(8, 16), default=8, help="8 or 16 bit images (default 8)")
    g.add_argument("--clean", action="store_true",
                   help="ideal camera: no noise, blur, gradient, vignette or bead brightness jitter")
    g.add_argument("--noise", type=nonnegative_float, help="camera noise sigma, fraction of full scale (default 0.012)")
    g.add_argument("--blur", type=nonnegative_float, help="Gaussian blur sigma, px (default 0.6)")
    g.add_argument("--gradient", type=nonnegative_float, help="peak-to-peak illumination gradient, fraction (default 0.12)")
    g.add_argument("--vignette", type=nonnegative_float, help="corner darkening, fraction (default 0.15)")
    g.add_argument("--light-dir", type=float_list(2), metavar="AZ,EL",
                   help="light direction: azimuth (deg from +x towards +y: 180 = from the left) and "
                        "elevation (deg; 90 = frontal, the default)")
    g.add_argument("--supersample", type=positive_int, help="sub-samples per pixel side, 1..8 (default 1; 2 halves the centroid error, ~2x slower)")


def _diameter_args(g, what: str) -> None:
    g.add_argument("--diameter", type=positive_float, default=None, metavar="M",
                   help=f"{what}, metres (divided by --px-size; default 10 px)")
    g.add_argument("--diameter-px", type=positive_float, default=None, metavar="PX",
                   help=f"{what}, pixels (default 10)")


#: the largest bead drawn, pixels (a --diameter given in pixels by mistake is metres: thousands of px)
MAX_DIAMETER_PX = 500.0


def _diameter_px(args) -> float:
    """The bead diameter in pixels: ``--diameter-px``, or ``--diameter`` (m) / ``--px-size``."""
    if args.diameter is not None and args.diameter_px is not None:
        raise InputError("give --diameter (metres) or --diameter-px (pixels), not both")
    if args.diameter is None:
        return 10.0 if args.diameter_px is None else float(args.diameter_px)
    px = args.diameter / args.px_size
    if px > MAX_DIAMETER_PX or px < 2:
        raise InputError(f"--diameter is in metres: {args.diameter:g} m / --px-size {args.px_size:g} m/px = "
                         f"{px:.3g} px; give a bead of 2 to {MAX_DIAMETER_PX:g} px (for pixels: --diameter-px)")
    return float(px)


def _style(args, video: bool = False):
    from .render import RenderStyle, light_direction

    kw = dict(bit_depth=args.bit_depth)
    if args.clean:
        style = RenderStyle(**kw)
    else:
        style = RenderStyle.experiment(**kw)
    over = {}
    for opt, field in (("noise", "noise_sigma"), ("blur", "blur_sigma"), ("gradient", "gradient"),
                       ("vignette", "vignette")):
        v = getattr(args, opt)
        if v is not None:
            over[field] = v
    if args.light_dir is not None:
        az, el = args.light_dir
        if not 0 < el <= 90:
            raise InputError(f"--light-dir: elevation must be in (0, 90] degrees, got {el:g}")
        over["light_dir"] = light_direction(az, el)
    ss = args.supersample if args.supersample is not None else 1
    if ss > 8:
        raise InputError(f"--supersample must be 1..8, got {ss}")
    over["supersample"] = ss
    return style.with_(**over)


def _surface(args, default_fn):
    if args.surface is not None:
        if args.alpha is not None:
            raise InputError("give either --surface or --alpha, not both")
        return tuple(args.surface)
    alpha = 20.0 if args.alpha is None else args.alpha
    if not 0 < alpha < 60:
        raise InputError(f"--alpha must be in (0, 60) degrees, got {alpha:g}")
    return default_fn(alpha)


def _profile(text):
    """--profile SPEC -> (profile, description dict)."""
    from .deposit import as_profile, logistic_profile, model_profile

    if text is None or text == "logistic":
        return logistic_profile(), {"source": "logistic", "x_mid": 0.5, "width": 0.1}
    if text.startswith("logistic:"):
        vals = _floats(text[9:], 2, "--profile logistic:X_MID,WIDTH")
        return logistic_profile(*vals), {"source": "logistic", "x_mid": vals[0], "width": vals[1]}
    if text.startswith("model:"):
        vals = _floats(text[6:], None, "--profile model:PE,LAM[,C0]")
        if len(vals) not in (2, 3):
            raise InputError(f"--profile model:PE,LAM[,C0] needs 2 or 3 numbers, got {text!r}")
        c0 = vals[2] if len(vals) == 3 else 0.5
        return model_profile(vals[0], vals[1], c0), {"source": "model.solve", "pe": vals[0], "lam": vals[1], "c0": c0}
    try:
        c = float(text)
    except ValueError:
        return as_profile(text), {"source": f"csv:{text}"}
    return as_profile(c), {"source": "constant", "c_light": c}


def _floats(text, n, what):
    try:
        vals = [float(t) for t in text.split(",")]
    except ValueError:
        raise InputError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if (n is not None and len(vals) != n) or not all(math.isfinite(v) for v in vals):
        raise InputError(f"{what}: expected {n or 'some'} finite numbers, got {text!r}")
    return vals


def _build_parser():
    p = _Parser(prog="heap-synth", description=DESCRIPTION, epilog=EPILOG,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", metavar="{deposit,video,experiment,dem}", parser_class=_Parser)

    d = sub.add_parser("deposit", help="deposit still + references + truth.json",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="A still of the heap: the fixed bed below the flowing layer holds light beads "
                                   "with probability c_l(x/L) in each column (every column of the bed was deposited "
                                   "at one streamwise x), the flowing layer is mixed at --layer-c.",
                       epilog="""\
--profile SPEC   c_l(x_norm) of the bed:
    logistic[:X_MID,WIDTH]   1/(1+exp(-(x-X_MID)/WIDTH)), default 0.5,0.1 (conserves c0 = 0.5)
    model:PE,LAM[,C0]        the deposit of model.solve (paper section 4), e.g. model:189,0.21
    FILE.csv                 columns x_norm,c_light (e.g. heap-model or heap-imaging output)
    C                        a constant light fraction

writes DIR/deposit.png, heavy_ref.png, light_ref.png   (same beads, pure species, same illumination)
       DIR/beads.csv   x,y,diameter_px,species,flowing   (px; every bead drawn)
       DIR/truth.json  {"deposit": box, surface, alpha_deg, L_px, bin_edges, bin_centres,
                        light_fraction (realised, counted), light_fraction_area, target, n_particles}
""")
    _add_common(d, shape_default=(540, 1000))
    g = d.add_argument_group("deposit")
    g.add_argument("--profile", metavar="SPEC", help="light fraction of the bed (see below; default logistic)")
    g.add_argument("--delta", type=nonnegative_float, default=60.0, help="flowing-layer depth, px normal to the surface (default 60)")
    g.add_argument("--layer-c", type=_layer_c, default=0.5,
                   help="light fraction of the flowing layer, or 'none' to draw the bed profile up to the surface (default 0.5)")
    g.add_argument("--box-below", type=nonnegative_float,
                   help="box top, px vertically below the surface (default delta/cos(alpha) + d/2)")
    g.add_argument("--box-height", type=positive_float, help="box height, px vertical (default 6 d)")
    g.add_argument("--bins", type=positive_int, default=20, help="streamwise bins of the truth (default 20)")
    g.add_argument("--sampling", choices=("random", "stratified"), default="random",
                   help="species of bed beads: independent draws (binomial scatter per bin) or stratified "
                        "(each streamwise interval of the box holds its expected light count; default random)")

    v = sub.add_parser("video", help="heap-flow video + trajectories + truth.json",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Steady heap flow in the lab frame: u = u_s(x) exp(k z/delta) (eq. 3.1) with "
                                   "u_s falling linearly to 0 at the wall, the normal velocity of eq. 3.2, the "
                                   "surface rising at v_r', beads entering upstream and depositing; optional "
                                   "normal diffusion D and segregation +-S_D gamma (1 - c_i) (eq. 3.3).",
                       epilog="""\
writes DIR/video.avi (8-bit FFV1, lossless) | video.tiff (multi-page) | video/frame_000000.png ...
       DIR/trajectories.csv.gz  frame,id,x,y,species,diameter_px,xs,zs,flowing (exact centres, px)
       DIR/truth.json           {"video": kinematics in px/frame and SI (see docs/conventions.md)}
""")
    _add_common(v, shape_default=(540, 1000))
    g = v.add_argument_group("flow (pixels and frames)")
    g.add_argument("--frames", type=positive_int, default=100, help="number of frames (default 100)")
    g.add_argument("--format", choices=("avi", "tiff", "png"), default="avi", help="video container (default avi)")
    g.add_argument("--us-inlet", type=positive_float, default=4.0, help="surface velocity at x = 0, px/frame (default 4)")
    g.add_argument("--delta", type=positive_float, default=80.0, help="flowing-layer depth, px (default 80)")
    g.add_argument("--k", type=positive_float, default=2.3, help="velocity-profile constant k of eq. 3.1 (default 2.3)")
    g.add_argument("--D", type=nonnegative_float, default=0.0, help="normal diffusivity, px^2/frame (default 0)")
    g.add_argument("--sd", type=nonnegative_float, default=0.0, help="segregation length S_D, px (default 0)")
    g.add_argument("--c-light", type=fraction, default=0.5, help="light fraction of the inflow (default 0.5)")
    g.add_argument("--no-relax", action="store_true", help="do not push overlapping beads apart each frame")
    _add_memory(g)

    e = sub.add_parser("experiment", help="complete small synthetic experiment",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Deposit stills drawn from model.solve, a short "
                                   "video with the case's kinematics (q, delta, D, S_D scaled to pixels and frames), "
                                   "truth.json and experiment.toml (read by heapseg run).",
                       epilog="""\
cases (paper Figure 10, materials and q, delta, D, S_D):  glass-steel, ceramic-steel (the looks of
Figures 2 and 3, default), hd-ceramic-steel.  The deposit is drawn from model.solve with the Pe and
Lambda of the video's own kinematics (its heap is shorter than the paper's), so theory fed the
video's kinematics predicts the deposit.

writes DIR/deposit.png heavy_ref.png light_ref.png video.avi|video.tiff|video/ trajectories.csv.gz
       DIR/truth.json {"deposit": ..., "video": ...}   DIR/experiment.toml
""")
    g = e.add_argument_group("experiment")
    g.add_argument("--out", required=True, metavar="DIR", type=out_arg, help="output folder (written atomically)")
    add_force(g)
    g.add_argument("--seed", type=_nonneg_int, default=0, help="seed of everything random (default 0)")
    g.add_argument("--case", default="ceramic-steel", help="paper case (default ceramic-steel)")
    g.add_argument("--frames", type=positive_int, default=40, help="video frames (default 40)")
    g.add_argument("--format", choices=("avi", "tiff", "png"), default="avi", help="video container (default avi)")
    g.add_argument("--profile", metavar="SPEC",
                   help="'logistic' or a CSV x_norm,c_light instead of model.solve for the deposit")
    g.add_argument("--bit-depth", type=int, choices=(8, 16), default=8, help="8 or 16 bit (16 needs tiff or png)")
    g.add_argument("--px-size", type=positive_float, default=3.0e-4, help="pixel size, m/px (default 3e-4)")
    g.add_argument("--fps", type=positive_float, default=400.0, help="frame rate, 1/s (default 400)")
    _diameter_args(g, "bead diameter")
    g.add_argument("--light", choices=MATERIALS, default=None,
                   help="look of the light beads in the images (default: the case's material); the physics "
                        "(densities, Pe, Lambda) stays the case's")
    _add_memory(g)
    _add_dem(sub)
    return p


def _add_dem(sub):
    e = sub.add_parser("dem", help="DEM heap (LAMMPS) rendered as an experiment folder with truth",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="A bounded heap (2D discs, or with --geometry quasi2d the paper's spheres between "
                                   "two plates) simulated in LAMMPS with the paper's contact "
                                   "model (section 2a: linear spring-dashpot, linear tangential spring with Coulomb "
                                   "friction, t_c = 1 ms, e = 0.9, mu = 0.2, dt = t_c/40, +-10 % diameters, d = 3 mm, "
                                   "width 60 d), fed at the left until the flow is steady, then filmed: trajectories, "
                                   "a rendered video, a deposit still with references, and the truth computed from "
                                   "the exact trajectories by the paper's definitions.  Needs the optional extra: "
                                   "pip install 'heapseg[dem]'.",
                       epilog="""\
writes DIR/trajectories.parquet  frame,id,x,y,species,diameter_px,xs,zs,flowing (px) + x_m,y_m,d_m (SI, y up)
       DIR/video.avi deposit.png heavy_ref.png light_ref.png
       DIR/truth.json {"video": ..., "deposit": ..., "dem": ...}   DIR/experiment.toml (heapseg run)
""")
    g = e.add_argument_group("dem")
    g.add_argument("--out", required=True, metavar="DIR", type=out_arg, help="output folder (written atomically)")
    add_force(g)
    g.add_argument("--density-ratio", type=positive_float, default=3.04,
                   help="R_D = rho_heavy/rho_light; heavy is steel (default 3.04, glass-steel)")
    g.add_argument("--geometry", choices=("disc2d", "quasi2d"), default="disc2d",
                   help="disc2d: 2D discs, 60 d wide (default); quasi2d: the paper's spheres between a front "
                        "and a back plate (section 2a, Figure 1; docs/dem.md)")
    g.add_argument("--width", type=positive_float, metavar="M",
                   help="heap width W, m (default 60 d for disc2d, 0.5 for quasi2d)")
    g.add_argument("--gap", type=positive_float, default=0.016, metavar="M",
                   help="quasi2d: gap T between the plates, m (default 0.016)")
    g.add_argument("--plate-friction", type=nonnegative_float, metavar="MU",
                   help="quasi2d: friction of the bead-plate contacts (default the beads' mu = 0.2, the "
                        "paper's identical properties); for sensitivity studies of the repose angle")
    g.add_argument("--diameter", type=positive_float, default=0.003, metavar="M",
                   help="mean bead diameter d, m (default 0.003; the paper: 0.002-0.004), +-10 %%")
    g.add_argument("--np", type=positive_int, default=1, metavar="N",
                   help="MPI processes (quasi2d): reruns itself under the mpich package's mpirun -np N")
    g.add_argument("--resume", action="store_true",
                   help="quasi2d: continue a killed run from its restart files in DIR/.dem-staging")
    g.add_argument("--restart-every", type=positive_int, default=20000, metavar="STEPS",
                   help="quasi2d: write restart files every STEPS DEM steps (default 20000 = 0.5 s)")
    g.add_argument("--feed-rate", type=positive_float, default=0.0035,
                   help="nominal 2D feed rate q = v_r' L, m^2/s (default 0.0035); the realised q is measured")
    g.add_argument("--c0", type=fraction, default=0.5, help="light fraction of the feed (default 0.5)")
    g.add_argument("--seconds", type=positive_float, default=2.0, help="steady window filmed, s (default 2)")
    g.add_argument("--spinup", type=nonnegative_float, default=2.5,
                   help="simulated time before the window, s (default 2.5)")
    g.add_argument("--fps", type=positive_float, default=400.0, help="frame rate, 1/s (default 400)")
    g.add_argument("--seed", type=_nonneg_int, default=0, help="seed (default 0)")
    g.add_argument("--light-look", choices=("ceramic", "glass", "hd_ceramic", "auto"), default="ceramic",
                   help="look of the light beads in the images (default ceramic, the paper's PTV pair; auto: "
                        "the Table 1 material nearest in density); the physics is set by --density-ratio")
    g.add_argument("--npz", metavar="FILE", help="also write a compact copy of the trajectories (test data)")


def _dem(args):
    from .dem import DemSetup, geometry_options, load_lammps, write_dem_experiment
    from .dem_quasi2d import relaunch_under_mpi

    if args.np > 1:
        if args.geometry != "quasi2d":
            raise InputError("--np needs --geometry quasi2d (the disc heap runs serially)")
        return relaunch_under_mpi(args.np)
    setup = DemSetup(density_ratio=args.density_ratio, feed_rate=args.feed_rate, c0=args.c0,
                     seconds=args.seconds, spinup=args.spinup, fps=args.fps, seed=args.seed,
                     light_material=args.light_look, plate_friction=args.plate_friction,
                     **geometry_options(args.geometry, args.diameter, args.width, args.gap))
    load_lammps()
    truth = write_dem_experiment(args.out, setup, npz=args.npz, resume=args.resume,
                                 restart_every=args.restart_every)
    if truth is None:          # an MPI rank other than 0
        return 0
    rt = truth["dem"]["runtime"]
    v = truth["video"]["si"]
    print(f"heap-synth: wrote {args.out}: video.avi ({truth['video']['n_frames']} frames), deposit.png, "
          f"heavy_ref.png, light_ref.png, trajectories.parquet, truth.json, experiment.toml "
          f"(DEM {rt['dem_s']:.0f} s; alpha {v['alpha_deg']:.1f} deg, delta {v['delta'] / v['diameter']:.1f} d, "
          f"S_D {v['S_D'] * 1e3:.3f} mm, D {v['D'] * 1e6:.2f} mm^2/s)", file=sys.stderr)
    return 0


def _add_memory(g):
    """Options of the grains' velocity memory (AR(1) fluctuation velocity, synthetic.flow)."""
    m = g.add_mutually_exclusive_group()
    m.add_argument("--tau", type=nonnegative_float, metavar="FRAMES",
                   help="correlation time of the fluctuation velocity, frames (0: a fresh step every frame)")
    m.add_argument("--tau-s", type=nonnegative_float, metavar="SECONDS",
                   help="the same in seconds (times --fps)")
    m.add_argument("--tau-strain", type=positive_float, metavar="STRAIN",
                   help="correlation strain: tau = STRAIN/gamma_dot at each bead (the video's default, "
                        "0.5; experiment: default --tau 0)")
    g.add_argument("--streamwise", type=nonnegative_float, default=0.0,
                   help="streamwise fluctuation diffusivity, multiple of D (default 0)")
    g.add_argument("--warmup", type=int, metavar="FRAMES", default=None,
                   help="frames the flow runs before the first filmed one: its start on a lattice melts in "
                        "~40 (default 0 for video, 60 for experiment)")


def _memory(args) -> dict:
    """HeapVideo keywords of the velocity-memory options."""
    tau = args.tau if args.tau is not None else (args.tau_s * args.fps if args.tau_s is not None else None)
    kw = {"tau": tau, "tau_strain": args.tau_strain if args.tau_strain is not None else 0.5,
          "streamwise": args.streamwise}
    if getattr(args, "warmup", None) is not None:
        kw["warmup"] = args.warmup
    return kw


def _deposit(args):
    import cv2
    import pandas as pd

    from heapseg.io import output_dir, write_json

    from .deposit import DepositScene, default_surface, make_deposit

    shape = (args.height, args.width)
    surface = _surface(args, lambda a: default_surface(shape, a))
    prof, info = _profile(args.profile)
    scene = DepositScene(shape=shape, surface=surface, diameter_px=_diameter_px(args), size_spread=args.spread,
                         delta_px=args.delta, layer_c=args.layer_c, box_below=args.box_below,
                         box_height=args.box_height, n_bins=args.bins, px_size=args.px_size, fps=args.fps,
                         heavy_material=args.heavy, light_material=args.light, style=_style(args), seed=args.seed,
                         sampling=args.sampling)
    dep = make_deposit(scene, prof)
    truth = dict(dep.truth, image="deposit.png", heavy_ref="heavy_ref.png", light_ref="light_ref.png",
                 beads="beads.csv", model=info)
    with output_dir(args.out) as tmp:
        for name, img in (("deposit.png", dep.image), ("heavy_ref.png", dep.heavy_ref),
                          ("light_ref.png", dep.light_ref)):
            if not cv2.imwrite(str(tmp / name), img):
                raise InputError(f"cannot write {name}")
        pd.DataFrame({"x": dep.x, "y": dep.y, "diameter_px": dep.diameter,
                      "species": ["light" if s else "heavy" for s in dep.light],
                      "flowing": dep.flowing}).to_csv(tmp / "beads.csv", index=False)
        write_json(tmp / "truth.json", {"deposit": truth})
    n = dep.truth["n_particles_box"]
    print(f"heap-synth: wrote {args.out}: deposit.png, heavy_ref.png, light_ref.png, beads.csv, truth.json "
          f"({dep.truth['n_particles_total']} beads, {n} in the box)", file=sys.stderr)
    return 0


def _video(args):
    from heapseg.io import output_dir, write_json

    from .deposit import default_surface
    from .render import optics_truth
    from .video import HeapVideo
    from .writers import write_video

    if args.bit_depth == 16 and args.format == "avi":
        raise InputError("--format avi holds 8-bit frames only; use --format tiff or png with --bit-depth 16")
    shape = (args.height, args.width)
    surface = _surface(args, lambda a: default_surface(shape, a, margin=10.0, top=75.0))
    video = HeapVideo(shape=shape, n_frames=args.frames, surface=surface, diameter_px=_diameter_px(args),
                      size_spread=args.spread, us_inlet=args.us_inlet, delta=args.delta, k=args.k, D=args.D,
                      sd=args.sd, c_light=args.c_light, fps=args.fps, px_size=args.px_size,
                      heavy_material=args.heavy, light_material=args.light, style=_style(args, video=True),
                      relax=not args.no_relax, seed=args.seed, **_memory(args))
    name = {"avi": "video.avi", "tiff": "video.tiff", "png": "video"}[args.format]
    truth = video.truth(trajectories="trajectories.csv.gz")
    truth["path"] = name
    truth["optics"] = optics_truth(video.render_style(), args.heavy, args.light, _diameter_px(args))
    with output_dir(args.out) as tmp:
        write_video(video, tmp / name, args.format, trajectories=tmp / "trajectories.csv.gz")
        write_json(tmp / "truth.json", {"video": truth})
    print(f"heap-synth: wrote {args.out}: {name}, trajectories.csv.gz, truth.json ({args.frames} frames)",
          file=sys.stderr)
    return 0


def _experiment(args):
    from .experiment import ExperimentSetup, write_experiment

    mem = _memory(args)
    if args.tau is None and args.tau_s is None and args.tau_strain is None:
        mem["tau"] = 0.0   # the demo default: fresh steps (see ExperimentSetup)
    setup = ExperimentSetup(case=args.case, n_frames=args.frames, video_format=args.format, px_size=args.px_size,
                            fps=args.fps, diameter_px=_diameter_px(args), profile=args.profile, seed=args.seed,
                            bit_depth=args.bit_depth, light=args.light, **mem)
    write_experiment(args.out, setup)
    print(f"heap-synth: wrote {args.out}: deposit.png, heavy_ref.png, light_ref.png, "
          f"{ {'avi': 'video.avi', 'tiff': 'video.tiff', 'png': 'video/'}[args.format] }, "
          "trajectories.csv.gz, truth.json, experiment.toml", file=sys.stderr)
    return 0


def _own_dirs(args) -> tuple[str, ...]:
    """Folders of ``--out`` this command continues from: ``dem --resume``'s restart files."""
    if args.command != "dem" or not args.resume:
        return ()
    from .dem import staging_dir

    return (staging_dir(args.out).name,)


def _main(argv=None):
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    profile = getattr(args, "profile", None)        # a CSV profile is an input; 'logistic', 'model:...' are not
    check_out(args.out, [profile if profile and Path(profile).exists() else None], force=args.force,
              own_dirs=_own_dirs(args))
    return {"deposit": _deposit, "video": _video, "experiment": _experiment, "dem": _dem}[args.command](args)


def main(argv=None) -> int:
    return run_cli(_main, argv, prog="heap-synth")
