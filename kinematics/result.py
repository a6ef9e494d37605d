"""The kinematics of §3 as one typed result: fields, profiles, δ̄, k, q, rise, D (and the door to them)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from heapseg.errors import HeapsegWarning, InputError
from heapseg.kinematics.accumulate import FieldAccumulator, _accumulate
from heapseg.kinematics.diffusion import layer_diffusion
from heapseg.kinematics.fields import (
    Bins,
    fit_k,
    fit_surface_velocity,
    flow_rate,
    surface_profiles,
)

__all__ = ["GeometryWarning", "surface_level", "Kinematics", "kinematics_from", "compute_kinematics",
           "kinematics"]


class GeometryWarning(HeapsegWarning):
    """The measured flow runs against the surface line (a misplaced or reversed line)."""



def _top_edge(hs: np.ndarray, zc: np.ndarray, d: float, top: int | None = None):
    """The top layer's upper half-height in the smoothed detection-height histogram ``hs``
    (bin centres ``zc``), or None.

    The main body is walked up from the maximum while above a tenth of it (features above
    the surface, e.g. dark gaps between the top beads, are separated from it by such a gap);
    ``top`` caps the walk.  The top layer's peak is the largest value within 1.5 d below the
    body's top, and the edge is where the density falls to half that peak above it."""
    step = zc[1] - zc[0]
    last = hs.size - 1 if top is None else min(int(top), hs.size - 1)
    m = int(np.argmax(hs[:last + 1]))
    e = m
    while e + 1 <= last and hs[e + 1] >= 0.1 * hs[m]:
        e += 1
    lo = max(0, e - int(round(1.5 * d / step)))
    i = lo + int(np.argmax(hs[lo:e + 1]))
    half = 0.5 * hs[i]
    j = i
    while j + 1 < hs.size and hs[j + 1] >= half:
        j += 1
    if j + 1 >= hs.size or hs[i] <= 0:
        return None
    return float(zc[j] + (hs[j] - half) / max(hs[j] - hs[j + 1], 1e-30) * step)


def surface_level(acc: "FieldAccumulator", max_gap: float = 0.5) -> dict:
    """Where z = 0 is, from the tracked grains themselves.

    The paper's z = 0 is the free surface, the top of the top layer of grains.  The
    centres of the top layer sit half a diameter below it; the detected ones are moved by
    the species' centroid offset under oblique light (a steel highlight pulls the
    intensity centroid towards the light, matte beads shift less).  The histogram of
    detected heights ``zs`` (first three quarters of the streamwise range, 0.05 d bins,
    lightly smoothed by [1, 2, 1]) of both species together gives the top layer
    (:func:`_top_edge`: the top-layer centres' upper half-height; location noise sigma puts
    it ~1.2 sigma high).  Each species' own histogram, cut half a diameter above that edge
    (what lies above is not a bead), gives its edge the same way and its offset
    ``edge + d/2`` (zero when its detected top layer sits where it should).  The offset is
    the mean of the species' offsets weighted by their detections in the top layer (the
    diameter under the common edge).  A species whose offset lies ``max_gap`` diameters or
    more from that of the species most common in the top layer does not reach the surface
    (a segregated top is nearly all light; its "top layer" is the next one down, a diameter
    lower, where lighting moves centroids by a fraction of one), so it is left out.

    Parameters
    ----------
    acc : FieldAccumulator
        With its histogram of detected heights filled.
    max_gap : float
        Largest distance, in diameters, of a species' offset from the top layer's main
        species' for it to count.

    Returns
    -------
    dict
        ``{"offset": weighted mean offset, "by_species": {code: offset}, "counts": {code:
        n in the top layer}}`` in the length unit of the tracks (offsets NaN without data).
    """
    d = acc.d
    zc = 0.5 * (acc.he[:-1] + acc.he[1:])
    nan = {"offset": float("nan"), "by_species": {}, "counts": {}}
    smooth = [np.convolve(acc.h[c], [0.25, 0.5, 0.25], mode="same") for c in (0, 1)]
    both = [c for c in (0, 1) if float(acc.h[c].sum()) >= 200]
    if not both:
        return nan
    common = _top_edge(sum(smooth[c] for c in both), zc, d)
    if common is None:
        return nan
    top = int(np.searchsorted(zc, common + 0.5 * d))
    band = (zc > common - d) & (zc <= common)
    out, cnt = {}, {}
    for c in both:
        edge = _top_edge(smooth[c], zc, d, top=top)
        if edge is not None:
            out[c], cnt[c] = edge + 0.5 * d, float(acc.h[c][band].sum())
    if not out or sum(cnt.values()) <= 0:
        return nan
    top_species = max(out, key=lambda c: cnt[c])
    keep = {c for c in out if abs(out[c] - out[top_species]) < max_gap * d}
    w = sum(cnt[c] for c in keep)
    mean = sum(out[c] * cnt[c] for c in keep) / w
    names = {v: k for k, v in acc._species.items()}
    return {"offset": float(mean), "by_species": {str(names.get(c, c)): v for c, v in out.items()},
            "counts": {str(names.get(c, c)): int(v) for c, v in cnt.items()},
            "used": sorted(str(names.get(c, c)) for c in keep)}


@dataclass(frozen=True)
class Kinematics:
    """Everything :func:`compute_kinematics` measures (lengths and times in ``units``).

    Attributes
    ----------
    summary : dict
        What ``kinematics.json`` holds: the tracking summary and the measured kinematics.
    field : DataFrame
        Binned ``u, w`` with standard errors and counts (eqs. 3.1-3.2).
    profiles : DataFrame
        Per column: ``u_s``, ``delta`` (Figures 4a-b).
    collapse : DataFrame
        ``u/u_s`` against ``z/delta`` (Figure 4c).
    diffusion : DataFrame
        D per 1 d slab against the local shear rate (Figure 9).
    flow : DataFrame
        The 2D flux ``q(x)``.

    The headline numbers are attributes too: ``delta``, ``k``, ``us_inlet``, ``us_slope``,
    ``L``, ``q``, ``D``, ``D_err``, ``rise_velocity``, ``alpha_deg``, ``units``.
    """

    summary: dict
    field: pd.DataFrame
    profiles: pd.DataFrame
    collapse: pd.DataFrame
    diffusion: pd.DataFrame
    flow: pd.DataFrame

    def __getattr__(self, name):
        # the summary's headline numbers as attributes (kin.delta, kin.D, ...)
        if name in _HEADLINE:
            return self.summary.get(name, float("nan"))
        raise AttributeError(f"'Kinematics' object has no attribute {name!r}")

    def to_dict(self) -> dict:
        """The summary (``kinematics.json``), a copy."""
        return dict(self.summary)


_HEADLINE = ("delta", "k", "us_inlet", "us_slope", "L", "q", "D", "D_err", "rise_velocity", "alpha_deg",
             "units", "diameter", "fps", "px_size", "n_tracks")


def _layer_delta(profiles: pd.DataFrame, L: float, dx: float) -> float:
    """δ̄: the mean of δ(x) over the flowing layer's columns inside ``0 < x < L`` (a column
    counts when it lies wholly short of L: the column at the wall, where u_s -> 0 and δ
    shrinks, and any column centred beyond L are left out); all columns when L is unknown."""
    p = profiles.dropna(subset=["delta"])
    if math.isfinite(L) and L > 0:
        inside = p[(p["x"] > 0) & (p["x"] + 0.5 * dx <= L)]
        if len(inside):
            p = inside
    return float(p["delta"].mean()) if len(p) else float("nan")


def kinematics_from(acc: FieldAccumulator, bins: Bins | None = None) -> Kinematics:
    """All of §3 from filled accumulators: the fields, profiles, δ, k, q, rise check and D.

    Parameters
    ----------
    acc : FieldAccumulator
        Filled with :meth:`~FieldAccumulator.add` and :meth:`~FieldAccumulator.add_residual`.
    bins : Bins, optional
        Bin sizes (default the accumulator's).

    Returns
    -------
    Kinematics
    """
    d = acc.d
    bins = bins or acc.bins
    if acc.n_disp == 0:
        raise InputError("no linked displacements in the flowing layer (nothing was tracked?)")
    field = acc.field()
    # z = 0 on the top of the top layer of grains, located from the grains tracked: the
    # bins' heights are moved by the detected top layer's offset (species centroid offsets)
    level = surface_level(acc) if acc.z0_from_grains else {"offset": float("nan"), "by_species": {}, "counts": {}}
    z0 = level["offset"] if math.isfinite(level["offset"]) else 0.0
    if z0:
        field = field.assign(z=field["z"] - z0)
    profiles = surface_profiles(field, d)
    if len(profiles) == 0:
        ok = field["n"] >= 10 if "n" in field.columns else slice(None)
        u_ok = field.loc[ok, "u"].dropna() if len(field) else []  # (no All-NaN chatter before the error)
        if len(u_ok) and float(np.median(u_ok)) < 0:
            raise InputError("no flowing layer found: the tracked grains move towards x = 0, against the "
                             "surface line; give the surface upstream (feed-zone) point first")
        raise InputError("no flowing layer found in the tracks (no column with a velocity profile)")
    fit = fit_surface_velocity(profiles)
    delta = _layer_delta(profiles, fit["L"], bins.dx * d)
    k, collapse = fit_k(field, profiles, delta)
    flow = flow_rate(field, d, bins, delta=delta)
    qfit = float("nan")
    if len(flow) >= 2:
        (b, a) = np.polyfit(flow["x"], flow["q"], 1)
        qfit = float(a)  # q at x = 0 (the inlet): q(x) = q (1 - x/L) under uniform deposition
    dsum, ddepth = layer_diffusion(acc, delta if math.isfinite(delta) else 8 * d, k, field)
    geometry_warning = None
    if (math.isfinite(qfit) and qfit <= 0) or (math.isfinite(fit["us_inlet"]) and fit["us_inlet"] <= 0):
        # eq. 3.1: u > 0 down the slope from the feed-zone edge; q <= 0 means the surface line
        # is reversed or not on the free surface, and every number below is in the wrong frame
        geometry_warning = (f"the measured flow runs against the surface line (q = {qfit:.3g}, u_s(0) = "
                            f"{fit['us_inlet']:.3g}): check that the surface is given upstream (feed-zone) "
                            "point first and lies on the free surface")
        warnings.warn(geometry_warning, GeometryWarning, stacklevel=2)
    summary = {"delta": delta, "delta_x_std": float(profiles["delta"].std(ddof=0)), "k": k,
               "us_inlet": fit["us_inlet"], "us_slope": fit["us_slope"], "L": fit["L"], "q": qfit,
               "q_from_us": (fit["us_inlet"] * delta * (1 - math.exp(-k)) / k
                             if math.isfinite(k) and k > 0 else float("nan")),
               # continuity (eq. 3.2): w(-delta) = -q/L = -v_r', a check on the measured rise
               "rise_velocity_from_q": (qfit / fit["L"] if math.isfinite(fit["L"]) and fit["L"] > 0
                                        else float("nan")),
               "D": dsum["D"], "D_err": dsum["D_err"], "D_ci": dsum["D_ci"], "D_noise_var": dsum["noise_var"], "msd": dsum["msd"],
               "D_local": dsum["D_local"], "D_window": dsum["D_window"], "D_window_strain": dsum["D_window_strain"],
               "D_plateau": dsum["D_plateau"], "D_warning": dsum["D_warning"], "D_max_lag": acc.max_lag * acc.dt,
               "D_method": dsum["D_method"], "D_pooled": dsum["D_pooled"], "D_slabs": dsum["D_slabs"],
               "n_displacements": int(acc.n_disp), "geometry_warning": geometry_warning,
               "z0_offset": z0, "z0_offset_species": level["by_species"],
               "z0_method": ("top layer of the tracked grains (centre peak + d/2), per species"
                             if acc.z0_from_grains else "the given or detected surface line")}
    return Kinematics(summary, field, profiles, collapse, ddepth, flow)



def compute_kinematics(tracks: pd.DataFrame, d: float | None = None, dt: float = 1.0, bins: Bins = Bins(), *,
                       meta: dict | None = None, L_surface: float | None = None, max_lag: float | None = None,
                       x_drift: float = 0.0, z0_from_grains: bool = False) -> Kinematics:
    """Fields, profiles, delta, k, q, rise and D (paper §3) of an in-memory tracks table.

    The one door into the kinematics (a stream of track chunks goes through a
    :class:`FieldAccumulator` and :func:`kinematics_from`).  The geometry comes either
    from the tracking summary that :func:`heapseg.ptv.track_frames` and
    :func:`heapseg.ptv.load_tracks` attach (``meta``, default ``tracks.attrs["heapseg"]``),
    or, for tracks of any origin, from ``d``, ``dt``, ``L_surface`` and ``x_drift``.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, particle, xs, zs`` (+ ``species``) in the rising surface frame.
    d : float, optional
        Particle diameter, length unit of the tracks.  Given: the tracks are taken as they
        are (no tracking summary needed); None: the tracking summary is used.
    dt : float
        Time of one frame (with ``d``).
    bins : Bins
        Bin sizes, diameters.
    meta : dict, optional
        The tracking summary (``units``, ``diameter``, ``surface_L``, ``fps``,
        ``frame_step``); default ``tracks.attrs["heapseg"]``.
    L_surface : float, optional
        With ``d``: length of the analysed surface; bins cover ``0 <= x <= L_surface``
        (default: the streamwise extent of the tracks).
    max_lag : float, optional
        Longest lag of the mean-square displacement used for D: frames with ``d``
        (default :data:`MAX_LAG_FRAMES`), seconds with a tracking summary (``--max-lag``;
        needs ``fps``).
    x_drift : float
        With ``d``: slide of the feed-zone edge along the surface per time unit
        (``v_r sin α``), subtracted from ``Δxs/Δt`` (see :class:`FieldAccumulator`).
    z0_from_grains : bool
        With ``d``: locate z = 0 on the top layer of the tracked grains
        (:func:`surface_level`; what ``heap-ptv track`` does); off for point particles
        without a packed top layer.

    Returns
    -------
    Kinematics
        ``summary`` (what ``kinematics.json`` holds) and the tables ``field``,
        ``profiles``, ``collapse``, ``diffusion``, ``flow``.

    Examples
    --------
    >>> kin = compute_kinematics(tracks)                       # doctest: +SKIP
    >>> kin.summary["delta"], kin.summary["D"]                 # doctest: +SKIP
    """
    if d is None:
        return _from_summary(tracks, bins, meta, max_lag)
    if len(tracks) == 0:
        raise InputError("no tracks: nothing was linked")
    if L_surface is not None and math.isfinite(L_surface):
        x_range = (0.0, float(L_surface))
    else:
        xs = tracks["xs"].to_numpy(float)
        x_range = (float(np.floor(xs.min() / (bins.dx * d)) * bins.dx * d), float(xs.max()))
    acc = FieldAccumulator(d, bins, x_range, dt, max_lag, x_drift=x_drift)
    acc.z0_from_grains = bool(z0_from_grains)
    acc.add(tracks)
    acc.add_residual(tracks)
    return kinematics_from(acc, bins)


def _from_summary(tracks: pd.DataFrame, bins: Bins, meta: dict | None, max_lag: float | None) -> Kinematics:
    """:func:`compute_kinematics` of a tracks table with its tracking summary (``max_lag`` in seconds)."""
    meta = meta if meta is not None else tracks.attrs.get("heapseg")
    if meta is None:
        raise InputError("tracks carry no tracking summary (attrs['heapseg']): pass meta=, or use "
                         "compute_kinematics(tracks, d, dt, bins)")
    if max_lag is not None:  # seconds: the longest MSD lag for D (kinematics)
        meta = {**meta, "max_lag_s": float(max_lag)}
    for k in ("units", "surface_L", "diameter"):
        if k not in meta:
            raise InputError(f"meta lacks {k!r}: not a heapseg tracking summary")
    missing = [c for c in ("frame", "particle", "xs", "zs") if c not in tracks.columns]
    if missing:
        raise InputError(f"tracks: missing column(s) {', '.join(missing)}")
    t = tracks[[c for c in ("frame", "particle", "xs", "zs", "species") if c in tracks.columns]]
    if not t["frame"].is_monotonic_increasing:
        t = t.sort_values("frame", kind="stable")

    def chunks(n=200_000):
        for a in range(0, len(t), n):
            yield t.iloc[a:a + n]

    return _kinematics_of(chunks(), meta, bins, again=chunks)



def _kinematics_of(chunks, meta: dict, bins: Bins, on_chunk=None, again=None) -> Kinematics:
    """:class:`Kinematics` of frame-ordered track chunks (memory flat), summary complete.

    ``again()`` yields the same chunks a second time: the pass that sums the non-affine
    path for D about the species' mean velocity field of the first (§3d,
    :meth:`FieldAccumulator.add_residual`).
    """
    step = int(meta.get("frame_step", 1) or 1)
    # tracks are indexed by file frame; with a step S consecutive detections are S frames apart
    acc = FieldAccumulator.from_meta(meta, bins)
    n_tracks = _accumulate(chunks, acc, step, on_chunk=on_chunk)
    if n_tracks == 0:
        raise InputError("no tracks: nothing was linked")
    if again is not None:
        _accumulate(again(), acc, step, add=acc.add_residual)
    kin = kinematics_from(acc, bins)
    summary = dict(meta)
    summary.update(kin.summary)
    summary["n_tracks"] = int(n_tracks)
    summary["bins"] = {"dx_d": bins.dx, "dz_d": bins.dz, "depth_d": bins.z_min}
    summary["length_unit"] = "m" if meta["units"] == "m,s" else "px"
    summary["time_unit"] = "s" if meta["units"] == "m,s" else "frame"
    return replace(kin, summary=summary)
