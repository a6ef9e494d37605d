"""``heap-model predict``: solve one case and write its files (library side)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from heapseg.errors import InputError, check_fraction, check_nonnegative, check_positive
from heapseg.io import output_dir, save_figure, write_json

from .params import HeapParameters
from .plot import prediction_figure
from .solver import NX_MAX, NZ_AUTO_MAX, NZ_MAX, solve
from .velocity import exponential

__all__ = ["predict"]


def _resolution(value, name: str, lo: int, hi: int, what: str) -> int:
    """An integer resolution within [lo, hi], else a one-line InputError stating the limit."""
    try:
        v = int(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{name} must be an integer, got {value!r}") from None
    if v != value or not lo <= v <= hi:
        raise InputError(f"{name} must be an integer between {lo} and {hi} ({what}), got {value!r}")
    return v


def predict(out, *, pe=None, lam=None, density_ratio=None, diameter=None, feed_rate=None,
            diffusivity=None, length=None, depth=None, sd=None, c0=0.5, k=2.3,
            nx=None, nz=None) -> dict:
    """Solve for either (pe, lam) or the physical inputs and write ``out/``.

    Writes deposit.csv (x_norm,c_light), field.npz (x, z, c), parameters.json
    and prediction.png atomically.  Returns the parameters dict.
    """
    c0 = check_fraction(c0, "--c0")
    k = check_positive(k, "--k")
    physical = [density_ratio, diameter, feed_rate, diffusivity, length, depth]
    names = ["--density-ratio", "--diameter", "--feed-rate", "--diffusivity", "--length", "--depth"]
    if pe is not None or lam is not None:
        if pe is None or lam is None:
            raise InputError("give both --pe and --lambda (or the physical inputs instead)")
        if any(v is not None for v in physical) or sd is not None:
            raise InputError("give either --pe/--lambda or the physical inputs, not both")
        pe = check_positive(pe, "--pe")
        lam = check_nonnegative(lam, "--lambda")
        params = {"units": "dimensionless", "pe": pe, "lambda": lam, "pe_source": "given",
                  "lambda_source": "given", "sd_m": None,
                  "sd_source": "not derived (dimensionless inputs: give the physical inputs for S_D)"}
    else:
        missing = [n for n, v in zip(names, physical) if v is None]
        if missing:
            raise InputError(f"missing {', '.join(missing)} (or give --pe and --lambda)")
        checked = [check_positive(v, n) for v, n in zip(physical, names)]
        if depth >= 0.5 * length:  # the model's delta/L << 1 (no streamwise diffusion), physics.md §4
            raise InputError(f"--depth {depth:g} m is not a thin layer on --length {length:g} m (the model needs "
                             f"delta << L; a flowing layer is a few bead diameters deep): a unit slip?")
        if sd is not None:
            sd = check_nonnegative(sd, "--sd")
        hp = HeapParameters(*checked, k=k, c0=c0, sd=sd)
        pe, lam = hp.pe, hp.lam
        if lam < 0:
            raise InputError("--density-ratio < 1 gives Lambda < 0: label the lighter species as light")
        params = hp.as_dict()
        params["pe_source"] = "2 q delta / (D L)"
        params["lambda_source"] = "S_D L / delta^2"
    kw = {}
    # resolution limits up front: a huge --nz is a user error with the limit, not a MemoryError
    if nx is not None:
        kw["nx"] = _resolution(nx, "--nx", 2, NX_MAX, "march steps")
    if nz is not None:
        kw["nz"] = _resolution(nz, "--nz", 8, NZ_MAX, f"cells across the layer; the automatic choice is at most "
                                                       f"{NZ_AUTO_MAX}")
    try:
        sol = solve(pe, lam, c0=c0, kinematics=exponential(k), **kw)
    except InputError as exc:
        if "did not converge" in str(exc) or "too sharp" in str(exc):
            raise InputError(f"{exc}; try a larger --nz (up to {NZ_MAX}) or --nx (up to {NX_MAX})") from None
        raise
    params.update({"c0": c0, "k": k, "kinematics": "exponential (eq. 3.1)",
                   "nx_stations": int(sol.x.size), "nz": int(sol.z.size),
                   "deposit_mean": sol.deposit_mean()})
    i = int(np.argmin(sol.deposit))
    params["deposit_min"] = {"x_norm": float(sol.x[i]), "c_light": float(sol.deposit[i])}
    with output_dir(out) as tmp:
        pd.DataFrame({"x_norm": sol.x, "c_light": sol.deposit}).to_csv(tmp / "deposit.csv", index=False)
        np.savez_compressed(tmp / "field.npz", x=sol.x, z=sol.z, c=sol.c)
        write_json(tmp / "parameters.json", params)
        save_figure(prediction_figure(sol), tmp / "prediction.png")
    return params
