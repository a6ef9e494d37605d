"""Command line for ``model``: ``heap-model predict`` (and compare / fit)."""

from __future__ import annotations

import argparse

from heapseg.errors import run_cli

PREDICT_HELP = """\
Solve the steady segregation model (Xiao et al. 2016, eq. 4.2) and write
DIR/deposit.csv (x_norm,c_light), DIR/field.npz (x, z, c), DIR/parameters.json
and DIR/prediction.png.  Give either the dimensionless --pe and --lambda, or the
physical inputs in SI units (S_D from eq. 3.4, S_D = 0.081 d ln R_D, unless --sd)."""


def _num(text):
    """float converter; validation (with the argument's name) happens in the library."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="heap-model", description="Continuum model of density segregation on a bounded heap.")
    sub = p.add_subparsers(dest="cmd", required=True)
    pr = sub.add_parser("predict", help="solve one case and write deposit, field, parameters and figure",
                        description=PREDICT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = pr.add_argument_group("dimensionless")
    g.add_argument("--pe", type=_num, help="Peclet number 2 q delta / (D L) (> 0)")
    g.add_argument("--lambda", dest="lam", type=_num, help="segregation number S_D L / delta^2 (>= 0)")
    g = pr.add_argument_group("physical (SI units)")
    g.add_argument("--density-ratio", type=_num, help="R_D = rho_heavy / rho_light (> 0)")
    g.add_argument("--diameter", type=_num, help="particle diameter d (m)")
    g.add_argument("--feed-rate", type=_num, help="2D feed rate q (m^2/s)")
    g.add_argument("--diffusivity", type=_num, help="diffusion coefficient D (m^2/s)")
    g.add_argument("--length", type=_num, help="flowing-layer length L (m)")
    g.add_argument("--depth", type=_num, help="flowing-layer thickness delta (m)")
    g.add_argument("--sd", type=_num, help="segregation length S_D (m), overrides eq. 3.4")
    pr.add_argument("--c0", type=_num, default=0.5, help="inlet light concentration (default 0.5)")
    pr.add_argument("--k", type=_num, default=2.3, help="velocity-profile exponent k of eq. 3.1 (default 2.3)")
    pr.add_argument("--nx", type=int, default=None, help="march steps to x/L = 0.99 (default 40; steps adapt to the local error)")
    pr.add_argument("--nz", type=int, default=None, help="finite-volume cells across the layer (default: chosen from Pe and Lambda for a deposit error < 2e-3, 160 at the paper's cases)")
    pr.add_argument("--out", required=True, help="output folder DIR")
    _add_task2(sub)
    return p


def _add_task2(sub):
    try:
        from . import compare as _c  # noqa: F401
    except ImportError:
        return
    from .compare import add_compare_parser, add_fit_parser
    add_compare_parser(sub)
    add_fit_parser(sub)


def _main(argv=None):
    args = build_parser().parse_args(argv)
    if args.cmd == "predict":
        from .predict import predict
        params = predict(args.out, pe=args.pe, lam=args.lam, density_ratio=args.density_ratio,
                         diameter=args.diameter, feed_rate=args.feed_rate,
                         diffusivity=args.diffusivity, length=args.length, depth=args.depth,
                         sd=args.sd, c0=args.c0, k=args.k, nx=args.nx, nz=args.nz)
        line = f"Pe = {params['pe']:.4g}, Lambda = {params['lambda']:.4g}"
        if params.get("sd_m") is not None:
            line += f" (S_D = {params['sd_m'] * 1e3:.4g} mm, {params['sd_source']})"
        print(line)
        print(f"wrote {args.out}/deposit.csv, field.npz, parameters.json, prediction.png")
        return 0
    return args.func(args)


def main(argv=None) -> int:
    return run_cli(_main, argv)
