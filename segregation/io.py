"""Segregation on a ``heap-ptv track`` folder: reading it and writing the results into it.

:func:`read_track_folder` reads the tracks, the kinematics summary and the time per
frame; :func:`run_segregation` (``heap-ptv segregation DIR``) measures S_D
(:func:`heapseg.segregation.measure_segregation`) and writes its tables, figure and
summary into the folder.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq

from heapseg.errors import InputError, check_positive, require_file
from heapseg.io import output_dir, save_figure, to_jsonable
from heapseg.segregation.estimate import (
    SegregationResult,
    SegregationWarning,
    asymmetry_curve,
    density_constant,
    measure_segregation,
)
from heapseg.segregation.plot import plot_segregation

__all__ = ["read_track_folder", "run_segregation"]


def read_track_folder(folder):
    """Read the tracks and ``kinematics.json`` of a ``heap-ptv track`` folder.

    Parameters
    ----------
    folder : str or Path
        A folder holding ``tracks.parquet`` (or ``tracks.csv.gz``) and
        ``kinematics.json``.

    Returns
    -------
    tracks : pandas.DataFrame
        The tracks; with a frame step S (``--frames A:B:S``) the ``frame`` column is
        divided by S, so consecutive detections are one frame apart.
    kin : dict
        ``kinematics.json``.
    dt : float
        Time between consecutive frames of ``tracks``, in the time unit of the
        kinematics (1 for frames, ``S / fps`` for seconds).

    Raises
    ------
    heapseg.errors.InputError
        If a file is missing or unreadable, or ``fps`` is missing for units in seconds.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"not a folder: {folder}")
    legacy = folder / "tracks.csv.gz"
    tpath = folder / "tracks.parquet"
    if not tpath.is_file() and legacy.is_file():
        tpath = legacy
    tpath = require_file(tpath, "tracks file")
    kpath = require_file(folder / "kinematics.json", "kinematics file")
    try:
        kin = json.loads(kpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{kpath}: not valid JSON ({exc})") from None
    try:
        if tpath.suffix == ".parquet":
            tracks = pq.read_table(tpath).to_pandas()
        else:
            tracks = pd.read_csv(tpath)
    except Exception as exc:  # noqa: BLE001 -- corrupt file
        raise InputError(f"{tpath}: cannot read ({type(exc).__name__}: {exc})") from None
    units = str(kin.get("units", "px,frame"))
    if units.endswith(",s"):
        fps = kin.get("fps")
        if fps is None or not float(fps) > 0:
            raise InputError(f"{kpath}: units are {units!r} but 'fps' is missing")
        dt = 1.0 / float(fps)
    else:
        dt = 1.0
    step = int(kin.get("frame_step") or 1)
    if step > 1:  # tracked with --frames A:B:S: consecutive detections are S file frames apart
        if "frame" in tracks:
            tracks = tracks.assign(frame=tracks["frame"] // step)
        dt *= step
    return tracks, kin, dt



def _diameter_from_kin(kin):
    units = str(kin.get("units", "px,frame"))
    for key in ("diameter", "d", "diameter_m" if units.startswith("m") else "diameter_px"):
        v = kin.get(key)
        if v is not None:
            try:
                if float(v) > 0:
                    return float(v)
            except (TypeError, ValueError):
                pass
    if units.startswith("m") and kin.get("diameter_px") and kin.get("px_size"):
        return float(kin["diameter_px"]) * float(kin["px_size"])
    return None



def run_segregation(folder, density_ratio: float | None = None, diameter: float | None = None,
                    *, n_boot: int = 300, seed: int = 0, **kwargs) -> SegregationResult:
    """``heap-ptv segregation DIR``: measure S_D on a ``heap-ptv track`` folder.

    Writes ``DIR/segregation.csv`` (per bin and species), ``DIR/segregation_asymmetry.csv``
    (Figure 13 classes), ``DIR/segregation.png`` (Figure 7a) and adds ``S_D``,
    ``S_D_light``, ``S_D_heavy``, ``S_D_ci`` (``[low, high]``), ``C`` and the
    details under ``segregation`` to ``DIR/kinematics.json``, all atomically.

    Parameters
    ----------
    folder : path
        Output folder of ``heap-ptv track``.
    density_ratio : float, optional
        ``R_D = rho_h / rho_l``; with the diameter gives ``C = S_D/(d ln R_D)``.
    diameter : float, optional
        Particle diameter in the length unit of the folder's kinematics (m with
        ``--px-size``, else px); default from ``kinematics.json`` if recorded there.
    n_boot : int
        Bootstrap replicates of the confidence interval.
    seed : int
        Seed of the bootstrap.
    **kwargs
        Passed to :func:`measure_segregation`.

    Returns
    -------
    SegregationResult
        The measurement written.
    """
    folder = Path(folder)
    tracks, kin, dt = read_track_folder(folder)
    if density_ratio is not None:
        check_positive(density_ratio, "--density-ratio")
    if diameter is not None:
        diameter = check_positive(diameter, "--diameter")
    else:
        diameter = _diameter_from_kin(kin)
    dpath = folder / "diffusion.csv"
    if "diffusion" not in kwargs and dpath.is_file():
        # D per depth slab (heap-ptv track's table, the units of kinematics.json) for the Fick drift
        kwargs["diffusion"] = pd.read_csv(dpath)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SegregationWarning)
        res = measure_segregation(tracks, kin, dt=dt, n_boot=n_boot, seed=seed, **kwargs)
    for wmsg in caught:
        warnings.warn(wmsg.message, wmsg.category, stacklevel=2)
    C = None
    if density_ratio is not None and diameter is not None and density_ratio != 1.0:
        C = density_constant(res.sd, diameter, density_ratio)
    units = str(kin.get("units", "px,frame"))
    kin2 = dict(kin)
    kin2.update({"S_D": res.sd, "S_D_light": res.sd_light, "S_D_heavy": res.sd_heavy,
                 "S_D_ci": list(res.sd_ci), "C": C})
    kin2["segregation"] = dict(res.summary(), density_ratio=density_ratio, diameter=diameter,
                               C_ci=(None if C is None else
                                     sorted(density_constant(v, diameter, density_ratio) for v in res.sd_ci)),
                               units=units)
    with output_dir(folder) as tmp:
        res.bins.to_csv(tmp / "segregation.csv", index=False)
        asymmetry_curve(res).to_csv(tmp / "segregation_asymmetry.csv", index=False)
        (tmp / "kinematics.json").write_text(json.dumps(to_jsonable(kin2), indent=2) + "\n")
        save_figure(plot_segregation(res, units=units, C=C), tmp / "segregation.png", tight=False)
    return res
