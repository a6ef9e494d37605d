"""Command line for ``model``: ``heap-model predict | compare | fit`` (parsing only; the work is in
:mod:`model.predict`, :mod:`model.compare` and :mod:`model.fit`)."""

from __future__ import annotations

import argparse

from heapseg import __version__
from heapseg.errors import CliParser, cli_terms, run_cli
from heapseg.outputs import add_force, check_out, out_arg

from .compare import compare, write_comparison
from .fit import fit, write_fit

#: library parameters (named in its errors) -> this CLI's flags
FLAGS = {"density_ratio": "--density-ratio", "diameter": "--diameter", "sd": "--sd", "diffusivity": "--diffusivity",
         "depth": "--depth", "length": "--length", "feed_rate": "--feed-rate", "c0": "--c0", "k": "--k",
         "pe": "--pe", "lam": "--lambda", "deposit": "--deposit", "kinematics": "--kinematics"}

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
    p = CliParser(prog="heap-model", description="Continuum model of density segregation on a bounded heap.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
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
    pr.add_argument("--out", required=True, type=out_arg, help="output folder DIR")
    add_force(pr)
    _add_compare(sub)
    _add_fit(sub)
    return p


def _add_compare(sub):
    p = sub.add_parser(
        "compare", help="compare a measured deposit profile with the model built from measured kinematics",
        description="Predict the deposit from the kinematics JSON (delta, D, L, q from PTV unless overridden; "
                    "S_D from --sd, eq. 3.4 with --density-ratio, or the JSON's species measurement) and "
                    "compare it with DEP.csv. Writes DIR/comparison.csv, comparison.json, comparison.png. "
                    "Overrides are in SI units; Pe and Lambda are dimensionless, so a px,frame JSON is used in "
                    "its own units unless an SI override forces conversion (needs px_size and fps in it).")
    p.add_argument("--deposit", required=True, help="deposit CSV with x_norm,c_light[,stderr]")
    p.add_argument("--kinematics", required=True, help="kinematics JSON (units, delta, D, L, q[, k, S_D, diameter])")
    p.add_argument("--density-ratio", type=_num, help="R_D = rho_heavy/rho_light: S_D from eq. 3.4")
    p.add_argument("--diameter", type=_num, help="particle diameter d (m) for eq. 3.4")
    p.add_argument("--sd", type=_num, help="segregation length S_D (m)")
    p.add_argument("--diffusivity", type=_num, help="D (m^2/s)")
    p.add_argument("--depth", type=_num, help="flowing-layer depth delta (m)")
    p.add_argument("--length", type=_num, help="flowing-layer length L (m)")
    p.add_argument("--feed-rate", type=_num, help="2D feed rate q (m^2/s)")
    p.add_argument("--c0", type=_num, help="inlet light concentration (default 0.5)")
    p.add_argument("--k", type=_num, help="velocity-profile exponent (default: JSON's k, else 2.3)")
    p.add_argument("--out", required=True, type=out_arg, help="output folder DIR")
    add_force(p)


def _add_fit(sub):
    p = sub.add_parser(
        "fit", help="least-squares fit of Lambda (and Pe) to a measured deposit profile",
        description="Fit Lambda (and Pe unless --pe) of the model to DEP.csv by weighted least squares "
                    "(weights 1/stderr^2 when the CSV has a stderr column), with 95 % confidence intervals. "
                    "With delta and L (from --kinematics or --depth/--length) also reports S_D = Lambda "
                    "delta^2/L. Writes DIR/fit.json and DIR/fit.png.")
    p.add_argument("--deposit", required=True, help="deposit CSV with x_norm,c_light[,stderr]")
    p.add_argument("--pe", type=_num, help="fix Pe (fit Lambda only)")
    p.add_argument("--kinematics", help="kinematics JSON: delta and L for S_D (its units), k")
    p.add_argument("--depth", type=_num, help="delta (m) for S_D")
    p.add_argument("--length", type=_num, help="L (m) for S_D")
    p.add_argument("--c0", type=_num, default=0.5, help="inlet light concentration (default 0.5)")
    p.add_argument("--k", type=_num, help="velocity-profile exponent (default: JSON's k, else 2.3)")
    p.add_argument("--out", required=True, type=out_arg, help="output folder DIR")
    add_force(p)


def _compare(args) -> int:
    cmp = compare(args.deposit, args.kinematics, density_ratio=args.density_ratio,
                  diameter=args.diameter, sd=args.sd, diffusivity=args.diffusivity, depth=args.depth,
                  length=args.length, feed_rate=args.feed_rate, c0=args.c0, k=args.k)
    write_comparison(args.out, cmp)
    r = cmp.to_dict()
    print(f"Pe = {r['pe']:.4g}, Lambda = {r['lambda']:.4g} (S_D {r['inputs']['S_D']['source']}); "
          f"RMS = {r['rms']:.4f}, max |diff| = {r['max_abs']:.4f}; minimum theory x/L = "
          f"{r['theory_min']['x_norm']:.3f}, data x/L = {r['data_min']['x_norm']:.3f}")
    return 0


def _fit(args) -> int:
    f = fit(args.deposit, pe=args.pe, kinematics=args.kinematics, depth=args.depth,
            length=args.length, c0=args.c0, k=args.k)
    write_fit(args.out, f)
    r = f.to_dict()
    pe_txt = (f"Pe = {r['pe']:.4g} [{r['pe_ci'][0]:.4g}, {r['pe_ci'][1]:.4g}]" if r["pe_ci"]
              else f"Pe = {r['pe']:.4g} (given)")
    print(f"Lambda = {r['lambda']:.4g} [{r['lambda_ci'][0]:.4g}, {r['lambda_ci'][1]:.4g}], {pe_txt} (95 %)"
          + (f", S_D = {r['sd']:.4g} {r['sd_unit']}" if r.get("sd") is not None else ""))
    if r["poorly_constrained"]:  # one line on stderr ("heap-model: warning: ...")
        import warnings

        from heapseg.errors import HeapsegWarning

        warnings.warn("poorly constrained fit: " + "; ".join(r["reasons"]), HeapsegWarning, stacklevel=2)
    return 0


@cli_terms(FLAGS)
def _main(argv=None):
    args = build_parser().parse_args(argv)
    check_out(args.out, [getattr(args, "deposit", None), getattr(args, "kinematics", None)], force=args.force)
    if args.cmd == "predict":
        from .predict import predict  # lazy: matplotlib (model.plot) only for predict's figure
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
    return _compare(args) if args.cmd == "compare" else _fit(args)


def main(argv=None) -> int:
    return run_cli(_main, argv)
