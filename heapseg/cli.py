"""Command line ``heapseg``: the whole chain on one experiment, and the demo.

    heapseg run EXPERIMENT.toml --out DIR     deposit profile, PTV, segregation,
                                              comparison with theory, report
    heapseg demo --out DIR                    make a synthetic experiment with
                                              heap-synth, then run the chain on it
    heapseg batch CAMPAIGN --out DIR          every experiment of a campaign on Dask
                                              distributed (heapseg/batch.py)
    heapseg inspect EXPERIMENT.toml --out DIR overlays of every input, inspect.html and
                                              geometry.html, in seconds (heapseg/inspect.py)
    heapseg geometry IMAGE_OR_VIDEO --out DIR geometry.html: click the surface, box and a bead
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from heapseg import __version__
from heapseg.errors import CliParser, cli_terms, positive_int, run_cli
from heapseg.outputs import add_force, check_out, experiment_inputs, out_arg


def _parser() -> argparse.ArgumentParser:
    p = CliParser(
        prog="heapseg",
        description="Run the whole heap-segregation analysis on one experiment: deposit "
                    "concentration c_l(x) from the still (heap-imaging), kinematics and "
                    "segregation velocity from the video (heap-ptv), and the continuum "
                    "model's prediction from the measured kinematics (heap-model), "
                    "into one folder with a Markdown/HTML report.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the chain on an experiment description (TOML)",
                       description="Run the chain on EXPERIMENT (a TOML file; see heapseg/experiment.py "
                                   "for its keys). Each step writes into its own sub-folder of --out. The run "
                                   "is written beside --out and replaces it only when every step succeeded: "
                                   "a failure leaves an existing --out as it was.")
    r.add_argument("experiment", type=Path, help="experiment description, TOML")
    r.add_argument("--out", type=out_arg, required=True, help="output folder")
    add_force(r)
    r.add_argument("--no-fit", action="store_true", help="skip the least-squares fit of Pe and Lambda")
    d = sub.add_parser("demo", help="synthetic experiment end to end (about a minute)",
                       description="Write a small synthetic experiment with exact ground truth "
                                   "(heap-synth experiment) into OUT/experiment and run the whole "
                                   "chain on it into OUT/results.")
    d.add_argument("--out", type=out_arg, default="demo", help="output folder (default: demo)")
    d.add_argument("--seed", type=int, default=1, help="random seed of the synthetic experiment")
    b = sub.add_parser("batch", help="run a campaign of experiments on Dask distributed",
                       description="Run every experiment of CAMPAIGN (a folder of experiment TOMLs, or a "
                                   "campaign TOML with experiments = [...]) into OUT/<name> on Dask: a "
                                   "LocalCluster by default, or --scheduler. Failures are reported per "
                                   "experiment; writes OUT/campaign.csv and OUT/campaign.png; a re-run skips "
                                   "experiments whose results are complete. Exit status 1 if any failed.")
    b.add_argument("campaign", type=Path, help="campaign folder or campaign TOML")
    b.add_argument("--out", type=out_arg, required=True, help="output folder")
    b.add_argument("--scheduler", help="address of a running Dask scheduler, tcp://host:port "
                                       "(default: a LocalCluster on this machine)")
    b.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default 2)")
    b.add_argument("--no-fit", action="store_true", help="skip the least-squares fit of Pe and Lambda")
    # --- heapseg inspect / geometry (heapseg/inspect.py, heapseg/geometry_page.py) ---
    i = sub.add_parser("inspect", help="overlays of every input with the TOML's geometry (seconds)",
                       description="Validate EXPERIMENT as heapseg run does, then draw its inputs with the "
                                   "geometry the TOML gives: the still with surface, box, bins and c_l per bin; "
                                   "the references with the box; the video's first and last frames with the "
                                   "surface as tracked, the band, the detections of a few frames by species, "
                                   "their displacements and the detected surface. Writes OUT/*.png, "
                                   "OUT/inspect.html and OUT/geometry.html. Exit status 1 if a problem was found.")
    i.add_argument("experiment", type=Path, help="experiment description, TOML")
    i.add_argument("--out", type=out_arg, required=True, help="output folder")
    i.add_argument("--frames", type=positive_int, default=4, help="frames tracked at each end of the video "
                                                                  "(default 4)")
    g = sub.add_parser("geometry", help="geometry.html: click the surface, box and a bead on an image",
                       description="Write OUT/geometry.html, one self-contained page (works from file://) showing "
                                   "IMAGE (a still: [deposit] surface, below, height) or a frame of a video "
                                   "([video] surface), where clicks give the TOML lines, diameter_px included.")
    g.add_argument("image", type=Path, help="deposit still, or video / TIFF stack / folder of frames")
    g.add_argument("--out", type=out_arg, required=True, help="output folder")
    g.add_argument("--frame", type=int, default=0, help="video frame shown (default 0)")
    return p


def _inspect_commands(args) -> int:
    # never into, around or inside what the page or the overlays are drawn from
    inputs = [args.image] if args.command == "geometry" else experiment_inputs(args.experiment)
    args.out = check_out(args.out, inputs, force=True)
    if args.command == "geometry":
        from heapseg.geometry_page import image_for_page, write_geometry_page

        args.out.mkdir(parents=True, exist_ok=True)
        page = write_geometry_page(args.out / "geometry.html", [image_for_page(args.image, args.frame)])
        print(f"geometry: {page}")
        return 0
    from heapseg.inspect import inspect_experiment

    res = inspect_experiment(args.experiment, args.out, n_frames=args.frames)
    for p in res.problems:
        print(f"heapseg inspect: {p.severity}: {p.picture}: {' '.join(p.message.split())}", file=sys.stderr)
    print(f"inspect: {res.html}  ({len(res.pictures)} pictures, {res.seconds:.1f} s)")
    if res.geometry_html is not None:
        print(f"         {res.geometry_html}")
    return 0 if res.ok else 1


@cli_terms({"out": "--out"})
def _main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command in ("inspect", "geometry"):
        return _inspect_commands(args)
    args.out = Path(args.out)
    if args.command == "batch":
        check_out(args.out, [args.campaign], force=True)
        from heapseg.batch import run_campaign

        rows = run_campaign(args.campaign, args.out, scheduler=args.scheduler, workers=args.workers,
                            fit=not args.no_fit)
        print(f"campaign: {args.out / 'campaign.csv'}")
        print(f"          {args.out / 'campaign.png'}")
        return 0 if all(r["status"] == "ok" for r in rows) else 1
    from heapseg.chain import run_experiment

    if args.command == "run":
        from heapseg.experiment import load_experiment

        exp = load_experiment(args.experiment)
        check_out(args.out, experiment_inputs(exp), force=args.force)
        report = run_experiment(exp, args.out, fit=not args.no_fit).report
    else:
        from heapseg.synthetic.experiment import ExperimentSetup, write_experiment

        exp_dir = args.out / "experiment"
        print(f"[heapseg] synthetic experiment -> {exp_dir}", file=sys.stderr, flush=True)
        write_experiment(exp_dir, ExperimentSetup(seed=args.seed))
        report = run_experiment(exp_dir / "experiment.toml", args.out / "results").report
    print(f"report: {report}")
    print(f"        {report.with_suffix('.html')}")
    return 0


def main(argv=None) -> int:
    return run_cli(_main, argv, prog="heapseg")
