"""Ground truth of a DEM heap by the paper's definitions, from the exact trajectories.

Input: the recorded frames of a DEM run as one table ``frame, id, x, y, d, light``
(SI, lab frame, y up, x from the left wall; ``synthetic.dem`` writes it) and the
heap's geometry.  Everything is plain numpy/pandas:

* the free surface: per frame, the top of the material (second-highest bead top
  of each 2 d wide column) fitted by a line over the analysed length; one repose
  angle alpha for the window, the surface's height rising linearly at v_r (§2a:
  the surface rises vertically at v_r, normal to itself at v_r' = v_r cos alpha);
* streamwise x along the surface from the feed-zone edge x0 (the paper's W'_F, here
  2.5 feed-zone widths from the left wall), z normal to it, z = 0 on the surface;
  the layer length L runs from x0 to the right wall (L = (W - x0)/cos alpha);
* u(x, z), w(x, z): bin averages of the frame-to-frame displacements (lab
  displacement along the tangent; normal displacement minus v_r', the rising
  frame), per bin of the start position;
* u_s(x): ln u of the upper layer (u > u_max/4) fitted linearly in z and read
  at z = 0; delta(x): the depth where u falls to 0.1 u_s (the paper's 10 % rule);
  k: the collapse ln(u/u_s) = k z / delta_mean (eq. 3.1); q = v_r' L;
* the memory time tau of the normal velocity: the integral of the autocorrelation of the
  one-frame non-affine normal steps up to its first zero crossing (``memory_time``);
* D: the mean-square non-affine normal path, <dZ^2> = 2 D dt + const (§3d): each
  frame-to-frame normal step minus the mean step of its species in its (x, z) bin
  (the mean motion, eq. 3.2 and the species' drift of eq. 3.3, removed where the bead
  is), summed along the bead's path while it stays in the flowing layer, for beads
  starting in its interior (one d from its top and bottom); D is the slope of a line
  fitted over lags of 10 to 20 memory times, where the path is diffusive whatever the
  memory (its own window: no rule of heapseg.kinematics); the same per 1 d depth slab
  against gamma_dot d^2 (Figure 9).  Also recorded: the former rule, the largest slope
  between consecutive lags (``D_largest_slope``), and the plateau of <dZ^2>/(2 dt)
  (``D_ratio_plateau``);
* w_s,i = w_i - w per bin (w: the area-weighted mean of both species) against
  gamma_dot (1 - c_i), gamma_dot = du/dz of the binned profile; S_D,l, S_D,h are
  the slopes through the origin (Figure 7a, eq. 3.3), S_D = (|S_D,l| + |S_D,h|)/2.
  The normal velocities are displacements over a lag binned at their start; over
  one frame they are the bin-averaged velocities, which still hold the diffusive
  flux -D d(ln c_i)/dz; over m memory times only ~tau/m of it survives.  The truth
  is the value at 6 memory times; ``by_lag`` has the shorter lags;
* delta-bar: the mean of delta(x) over the columns inside 0 < x < L, z = 0 on the top
  of the beads (the conventions of docs/conventions.md);
* the deposit c_l(x): the light area fraction of the beads that left the flowing
  layer through z = -delta, by the streamwise position where they left.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from heapseg.errors import InputError

__all__ = ["HeapGeometry", "fit_surface", "surface_coords", "kinematics_truth", "diffusion_truth", "path_diffusion",
           "segregation_truth", "deposit_truth", "heap_truth"]


class HeapGeometry:
    """Width W, mean diameter d, analysis start x0 (m) and the frame interval dt (s)."""

    def __init__(self, width: float, diameter: float, x0: float, dt: float):
        self.width, self.d, self.x0, self.dt = float(width), float(diameter), float(x0), float(dt)

    def as_dict(self):
        return {"width": self.width, "diameter": self.d, "x0": self.x0, "dt": self.dt}


def _column_tops(x, y, d_bead, lo, hi, width, d_mean):
    """Per column of ``width``: the highest bead centre plus half a mean diameter (the visible top)."""
    edges = np.arange(lo, hi + 1e-12, width)
    idx = np.digitize(x, edges) - 1
    xc, yc = [], []
    for b in range(len(edges) - 1):
        yy = y[idx == b]
        if yy.size >= 3:
            xc.append(0.5 * (edges[b] + edges[b + 1]))
            yc.append(yy.max() + 0.5 * d_mean)
    return np.array(xc), np.array(yc)


def fit_surface(traj: pd.DataFrame, geo: HeapGeometry) -> dict:
    """Free surface of the window: alpha, the height at x0 per frame and its linear rise.

    The top of the material in a frame is the top envelope: the highest bead
    centre plus d/2 in each 2 d wide column (the convention of
    ``docs/conventions.md``: z = 0 on the visible top of the topmost beads).
    alpha is the median over frames of a line fitted to the envelope (columns
    more than 1.5 d off the line dropped); the height of a frame is the median of
    its envelope about the line of slope alpha (robust to single saltating beads),
    and the heights are fitted linearly in time (v_r).
    """
    d = geo.d
    lo, hi = geo.x0, geo.width - d
    tops = []
    for f, g in traj.groupby("frame", sort=True):
        xc, yc = _column_tops(g["x"].to_numpy(), g["y"].to_numpy(), g["d"].to_numpy(), lo, hi, 2 * d, d)
        if xc.size >= 4:
            tops.append((f, xc, yc))
    if len(tops) < 2:
        raise InputError("too few frames to fit the free surface")
    slopes = []
    for f, xc, yc in tops:
        keep = np.ones(xc.size, bool)
        for _ in range(3):
            b, a = np.polyfit(xc[keep], yc[keep], 1)
            keep = np.abs(yc - (a + b * xc)) < 1.5 * d
        slopes.append(np.polyfit(xc[keep], yc[keep], 1)[0])
    slopes = np.array(slopes)
    slope = float(np.median(slopes))
    alpha = math.atan(-slope)
    frames = np.array([f for f, _, _ in tops])
    heights = np.array([np.median(yc - slope * (xc - geo.x0)) for _, xc, yc in tops])
    t = frames * geo.dt
    vr, h0 = np.polyfit(t, heights, 1)
    resid = heights - (h0 + vr * t)
    return {"alpha": alpha, "alpha_deg": math.degrees(alpha), "slope": slope, "h0": float(h0),
            "vertical_rise": float(vr), "rise_velocity": float(vr * math.cos(alpha)),
            "height_rms": float(np.std(resid)), "frames": frames.tolist(), "heights": heights.tolist(),
            "alpha_deg_per_frame_sd": float(np.degrees(np.std(np.arctan(-slopes)))),
            "L": float((geo.width - geo.x0) / math.cos(alpha)),
            "definition": "top envelope (highest centre + d/2 per 2 d column); alpha: median of per-frame "
                          "fits; height: median of the envelope about the line, fitted linearly in time"}


def surface_coords(x, y, frame, surf: dict, geo: HeapGeometry):
    """(xs, zs) of lab points in the frame of the surface at ``frame`` (xs from x0 along it, zs up)."""
    a = surf["alpha"]
    h = surf["h0"] + surf["vertical_rise"] * np.asarray(frame) * geo.dt
    dx, dy = np.asarray(x) - geo.x0, np.asarray(y) - h
    return dx * math.cos(a) - dy * math.sin(a), dx * math.sin(a) + dy * math.cos(a)


def _displacements(traj: pd.DataFrame, surf: dict, geo: HeapGeometry, lag: int = 1) -> pd.DataFrame:
    """Per bead and frame f: its position in the surface frame of f and its displacement to f + lag."""
    a = surf["alpha"]
    t_vec = np.array([math.cos(a), -math.sin(a)])
    n_vec = np.array([math.sin(a), math.cos(a)])
    cur = traj[["frame", "id", "x", "y", "d", "light"]]
    nxt = traj[["frame", "id", "x", "y"]].assign(frame=traj["frame"] - lag)
    m = cur.merge(nxt, on=["frame", "id"], suffixes=("", "_1"))
    dx, dy = m["x_1"].to_numpy() - m["x"].to_numpy(), m["y_1"].to_numpy() - m["y"].to_numpy()
    xs, zs = surface_coords(m["x"].to_numpy(), m["y"].to_numpy(), m["frame"].to_numpy(), surf, geo)
    return pd.DataFrame({"frame": m["frame"].to_numpy(), "id": m["id"].to_numpy(), "xs": xs, "zs": zs,
                         "d": m["d"].to_numpy(), "light": m["light"].to_numpy(bool),
                         "dt_": dx * t_vec[0] + dy * t_vec[1], "dn_": dx * n_vec[0] + dy * n_vec[1]})


def _bin(v, edges):
    i = np.digitize(v, edges) - 1
    return np.where((i >= 0) & (i < len(edges) - 1), i, -1)


def kinematics_truth(traj: pd.DataFrame, surf: dict, geo: HeapGeometry, bin_x_d: float = 4.0,
                     bin_z_d: float = 0.5, z_min_d: float = 14.0, x_max: float = 0.8):
    """u, w, c_l by bins and the §3 kinematics (u_s(x), delta(x), k, q, v_r').

    Returns ``(summary, field, profiles)`` in SI units.
    """
    d, dt, L = geo.d, geo.dt, surf["L"]
    disp = _displacements(traj, surf, geo, 1)
    vr_n = surf["rise_velocity"]
    u = disp["dt_"].to_numpy() / dt
    w = disp["dn_"].to_numpy() / dt - vr_n           # rising frame
    xe = np.arange(0.0, L + 1e-9, bin_x_d * d)
    ze = np.arange(-z_min_d * d, 0.0 + 1e-9, bin_z_d * d)
    ix, iz = _bin(disp["xs"].to_numpy(), xe), _bin(disp["zs"].to_numpy(), ze)
    ok = (ix >= 0) & (iz >= 0)
    nz = len(ze) - 1
    key = ix[ok] * nz + iz[ok]
    nb = (len(xe) - 1) * nz
    area = disp["d"].to_numpy()[ok] ** 2
    light = disp["light"].to_numpy()[ok]
    cnt = np.bincount(key, minlength=nb)
    su = np.bincount(key, weights=u[ok], minlength=nb)
    sw = np.bincount(key, weights=w[ok], minlength=nb)
    sa = np.bincount(key, weights=area, minlength=nb)
    sal = np.bincount(key, weights=area * light, minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        field = pd.DataFrame({
            "ix": np.repeat(np.arange(len(xe) - 1), nz), "iz": np.tile(np.arange(nz), len(xe) - 1),
            "x": np.repeat(0.5 * (xe[:-1] + xe[1:]), nz), "z": np.tile(0.5 * (ze[:-1] + ze[1:]), len(xe) - 1),
            "n": cnt, "u": su / cnt, "w": sw / cnt, "c_light": sal / sa})
    rows = []
    for xv, col in field.groupby("x", sort=True):
        col = col[col["n"] >= 20].sort_values("z", ascending=False)
        if len(col) < 4:
            continue
        uu, zz, nn = col["u"].to_numpy(), col["z"].to_numpy(), col["n"].to_numpy(float)
        umax = uu.max()
        top = (uu > 0.25 * umax) & (zz > zz[np.argmax(uu)] - 6 * d)
        if top.sum() < 2 or not umax > 0:
            continue
        c = np.polyfit(zz[top], np.log(uu[top]), 1, w=np.sqrt(nn[top]))
        us = float(math.exp(c[1]))
        thr, delta = 0.1 * us, float("nan")
        for i in range(int(np.argmax(uu)), len(uu) - 1):
            if uu[i] >= thr > uu[i + 1]:
                delta = -(zz[i] + (uu[i] - thr) / (uu[i] - uu[i + 1]) * (zz[i + 1] - zz[i]))
                break
        # q(x) = integral of u dz over the layer
        q_x = float(np.sum(np.clip(uu, 0, None)) * bin_z_d * d)
        rows.append({"x": float(xv), "u_s": us, "delta": delta, "q_x": q_x, "n": int(nn.sum())})
    prof = pd.DataFrame(rows)
    if len(prof) < 3:
        raise InputError("too few streamwise bins with flow to measure the kinematics")
    sel = prof[(prof["x"] <= x_max * L)].dropna()
    b, a = np.polyfit(sel["x"], sel["u_s"], 1, w=np.sqrt(sel["n"]))
    # delta-bar over the layer 0 < x < L: the mean of delta(x) over the columns lying wholly short of
    # L (the column at the wall, where u_s -> 0, left out), z = 0 on the top of the beads (fit_surface)
    dx_col = bin_x_d * d
    whole = prof[(prof["x"] > 0) & (prof["x"] + 0.5 * dx_col <= L)].dropna(subset=["delta"])
    delta_mean = float(whole["delta"].mean()) if len(whole) else float(np.average(sel["delta"], weights=sel["n"]))
    delta_08 = float(np.average(sel["delta"], weights=sel["n"]))
    # k from the collapse ln(u/u_s) = k z/delta over -delta < z < 0 (eq. 3.1)
    m = field.merge(prof[["x", "u_s"]], on="x")
    m = m[(m["n"] >= 20) & (m["x"] <= x_max * L) & (m["z"] > -delta_mean) & (m["u"] > 0)]
    zeta, y = m["z"].to_numpy() / delta_mean, np.log(m["u"].to_numpy() / m["u_s"].to_numpy())
    k = float(np.sum(m["n"] * zeta * y) / np.sum(m["n"] * zeta * zeta))
    summary = {
        "us_inlet": float(a), "us_slope": float(b), "L_us_zero": float(-a / b) if b < 0 else None,
        "delta": delta_mean, "delta_x_lt_0.8L": delta_08,
        "delta_definition": "mean of delta(x) (u = 0.1 u_s) over the columns inside 0 < x < L, z = 0 on the "
                            "top of the beads",
        "k": k, "L": L, "rise_velocity": vr_n,
        "vertical_rise": surf["vertical_rise"], "q": vr_n * L,
        "q_inlet_integral": float(np.interp(0.0, prof["x"], prof["q_x"])),
        "alpha_deg": surf["alpha_deg"],
        "us_rms_rel_to_linear": float(np.sqrt(np.mean((sel["u_s"] - (a + b * sel["x"])) ** 2)) / a),
    }
    return summary, field, prof


def diffusion_truth(traj: pd.DataFrame, surf: dict, geo: HeapGeometry, kin: dict, field: pd.DataFrame,
                    lags=None, x_max: float = 0.8, slab_d: float = 1.0,
                    max_lag_s: float = 0.3) -> dict:
    """D from the long-lag non-affine <dZ^2> = 2 D dt (§3d), and D against gamma_dot d^2 (Figure 9)."""
    d, dt, L = geo.d, geo.dt, surf["L"]
    delta = kin["delta"]
    nfr = int(traj["frame"].max() - traj["frame"].min())
    if lags is None:
        # lags up to max_lag_s (0.3 s: the strain-correlation time 1/gamma_dot of the layer's interior is
        # ~0.1-0.3 s here) and at most a third of the window
        top = min(int(round(max_lag_s / dt)), nfr // 3)
        lags = sorted({max(1, int(round(top * f))) for f in
                       (0.01, 0.02, 0.04, 0.07, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)})
    xe = np.arange(0.0, L + 1e-9, 4 * d)
    ze = np.arange(-delta, 1e-9, 0.5 * d)
    slabs = np.arange(-delta, 1e-9, slab_d * d)
    out = {"lag": [], "msd": [], "n": []}
    by_slab = {s: [] for s in range(len(slabs) - 1)}
    for lag in lags:
        disp = _displacements(traj, surf, geo, lag)
        xs, zs, dn = disp["xs"].to_numpy(), disp["zs"].to_numpy(), disp["dn_"].to_numpy()
        ix, iz = _bin(xs, xe), _bin(zs, ze)
        ok = (ix >= 0) & (iz >= 0) & (xs < x_max * L)
        key = ix[ok] * (len(ze) - 1) + iz[ok]
        nb = (len(xe) - 1) * (len(ze) - 1)
        c = np.bincount(key, minlength=nb)
        s = np.bincount(key, weights=dn[ok], minlength=nb)
        mean = np.where(c > 0, s / np.maximum(c, 1), 0.0)
        dz = dn[ok] - mean[key]
        good = c[key] >= 5
        zz = zs[ok]
        inner = good & (zz > -delta + d) & (zz < -d)
        out["lag"].append(lag * dt)
        out["msd"].append(float(np.mean(dz[inner] ** 2)) if inner.any() else float("nan"))
        out["n"].append(int(inner.sum()))
        sb = _bin(zz, slabs)
        for b in by_slab:
            mm = good & (sb == b)
            by_slab[b].append(float(np.mean(dz[mm] ** 2)) if mm.sum() > 20 else float("nan"))
    lag_s, msd = np.array(out["lag"]), np.array(out["msd"])

    def long_lag(y):
        # <dZ^2>/(2 dt) rises from the ballistic regime and levels off once dt exceeds the strain
        # correlation time; at still longer lags the reflecting top and the absorbing bed bend it down.
        # D is its plateau: the mean of the ratio over the lags where it is within 5 % of its maximum.
        r = np.asarray(y) / (2 * lag_s)
        ok = np.isfinite(r)
        if ok.sum() < 2:
            return float("nan"), float("nan")
        rmax = np.max(r[ok])
        sel = ok & (r >= 0.95 * rmax)
        return float(np.mean(r[sel])), float(lag_s[ok][np.argmax(r[ok])])

    D_ratio, lag_peak = long_lag(msd)
    # D: the slope of the non-affine path's <dZ^2> over lags of 10 to 20 memory times (the
    # velocity autocorrelation's, memory_time), where the path is diffusive whatever the
    # memory; its own window, not the toolkit's converged-window rule
    R = _residual_steps(traj, surf, geo, delta)
    mem = memory_time(traj, surf, geo, delta, x_max * L, R=R)
    m1 = max(2, int(math.ceil(10.0 * mem["tau"])))
    m2 = min(2 * m1, nfr - 1)
    path_lags = sorted({max(1, int(round(v))) for v in np.geomspace(1, max(2, m1), 8)}
                       | {int(round(v)) for v in np.linspace(m1, max(m2, m1 + 1), 8)})
    path = path_diffusion(traj, surf, geo, delta, path_lags, x_max * L,
                          slabs=list(zip(slabs[:-1], slabs[1:])), window=(m1, m2), R=R)
    D = path["D"]
    rows_p = path["msd"]
    sl = [(q[1] - p_[1]) / (2.0 * (q[0] - p_[0])) for p_, q in zip(rows_p[:-1], rows_p[1:])]
    D_largest = float(max(sl)) if sl else float("nan")
    reached = [r_[0] for r_ in rows_p if r_[0] >= m1 * dt - 1e-12]
    # gamma_dot per slab: du/dz of the x-averaged binned profile
    fl = field[(field["n"] >= 20) & (field["x"] <= x_max * L)]
    prof = fl.groupby("z").apply(lambda g: np.average(g["u"], weights=g["n"]), include_groups=False).sort_index()
    zp, up = prof.index.to_numpy(), prof.to_numpy()
    dudz = np.gradient(up, zp)
    rows = []
    for b, vals in by_slab.items():
        Db, _ = long_lag(np.array(vals))
        zm = 0.5 * (slabs[b] + slabs[b + 1])
        g = float(np.interp(zm, zp, dudz))
        rows.append({"z": zm, "gamma_dot": g, "gd2": g * d * d, "D": path["by_slab"][b], "D_ratio_plateau": Db})
    ratio = msd / (2 * lag_s)
    return {"D": D, "msd_path": path["msd"], "memory": {k: v for k, v in mem.items() if k != "vacf"},
            "vacf": mem["vacf"], "window_frames": [m1, m2],
            "window_reached_s": [min(reached), max(reached)] if reached else None,
            "D_largest_slope": D_largest,
            "definition": ("slope of the mean-square non-affine normal path (steps minus the species' mean step "
                           "of their bin, summed while in the layer), a line fitted over lags of 10 to 20 memory "
                           "times (memory time from the velocity autocorrelation, memory_time)"),
            "D_ratio_plateau": D_ratio, "lag_of_max_s": lag_peak,
            "msd": [[float(a), float(b)] for a, b in zip(lag_s, msd)],
            "msd_over_2t": ratio.tolist(), "definition_ratio": "plateau of <dZ^2>/(2 dt) of the displacement "
            "about its start bin's mean: mean over the lags within 5 % of its maximum, lags up to 0.3 s",
            "by_depth": rows}


def _residual_steps(traj: pd.DataFrame, surf: dict, geo: HeapGeometry, delta: float,
                    bin_x_d: float = 4.0, bin_z_d: float = 0.5) -> dict:
    """Per bead and frame: the non-affine normal step (the step minus its species' mean step in
    its (x, z) bin), the running path of those steps, and which frames belong to one stay in
    the flowing layer (``ends``: a path ends when the bead leaves the layer)."""
    d = geo.d
    t = traj[["frame", "id", "x", "y", "light"]].sort_values(["id", "frame"])
    fr, ids = t["frame"].to_numpy(np.int64), t["id"].to_numpy(np.int64)
    xs, zs = surface_coords(t["x"].to_numpy(), t["y"].to_numpy(), fr, surf, geo)
    a = surf["alpha"]
    n_vec = np.array([math.sin(a), math.cos(a)])
    step = np.r_[(ids[1:] == ids[:-1]) & (fr[1:] == fr[:-1] + 1), False]
    dn = np.r_[np.diff(t["x"].to_numpy()) * n_vec[0] + np.diff(t["y"].to_numpy()) * n_vec[1], 0.0]
    in_layer = (zs > -delta) & (zs < 0.5 * d) & (xs >= 0)
    ok = step & in_layer
    key = ((np.floor(xs / (bin_x_d * d)).astype(np.int64) * 10_000 + np.floor(zs / (bin_z_d * d)).astype(np.int64)) * 2
           + t["light"].to_numpy(bool).astype(np.int64))
    mean = pd.Series(dn[ok]).groupby(key[ok]).mean()
    r = np.where(ok, dn - mean.reindex(key).fillna(0.0).to_numpy(), 0.0)
    return {"xs": xs, "zs": zs, "ok": ok, "in_layer": in_layer, "r": r,
            "cum": np.r_[0.0, np.cumsum(r)[:-1]], "ends": np.r_[0, np.cumsum(~ok)[:-1]],
            "kf": ids * (int(fr.max()) + 10) + fr}


def _pairs(R: dict, mask, lag: int):
    """Indices ``(i, j)`` of the frames ``lag`` apart on one bead's stay in the layer, i in ``mask``."""
    kf = R["kf"]
    j = np.minimum(np.searchsorted(kf, kf + lag), len(kf) - 1)
    good = mask & (kf[j] == kf + lag) & (R["ends"][j] == R["ends"])
    return np.nonzero(good)[0], j[good]


def memory_time(traj: pd.DataFrame, surf: dict, geo: HeapGeometry, delta: float, x_max_m: float,
                max_lag: int = 80, min_pairs: int = 500, R: dict | None = None) -> dict:
    """Correlation time of the non-affine normal velocity (frames), from its autocorrelation.

    ``C(m) = <r_t r_t+m>`` of the one-frame non-affine normal steps ``r`` along the beads'
    stays in the layer, starts in its interior (one d from its top and bottom) and x < x_max.
    Returns the first zero crossing ``m0`` of C, the integral time
    ``tau_int = 1/2 + sum_{1 <= m < m0} C(m)/C(0)`` (discrete Green-Kubo) and
    ``tau = tau_int``, the memory time the long-lag rules below are set by (the zero crossing
    is later -- C creeps to 0 through a long small tail -- and is recorded).
    """
    d = geo.d
    R = R if R is not None else _residual_steps(traj, surf, geo, delta)
    zs, xs = R["zs"], R["xs"]
    mask = R["ok"] & (xs < x_max_m) & (zs > -delta + d) & (zs < -d)
    C = []
    for m in range(0, max_lag + 1):
        i, j = _pairs(R, mask, m)
        i, j = i[R["ok"][j]], j[R["ok"][j]]
        if i.size < min_pairs:
            break
        C.append(float(np.mean(R["r"][i] * R["r"][j])))
    C = np.asarray(C)
    rho = C / C[0]
    neg = np.nonzero(rho <= 0)[0]
    m0 = int(neg[0]) if neg.size else len(rho)
    tau_int = 0.5 + float(np.sum(rho[1:m0]))
    return {"zero_crossing": m0, "tau_int": tau_int, "tau": float(tau_int),
            "vacf": rho.tolist(), "zero_crossing_found": bool(neg.size),
            "definition": "autocorrelation of the one-frame non-affine normal steps in the layer's interior; "
                          "tau = 1/2 + sum of C(m)/C(0) before its first zero crossing, frames"}


def path_diffusion(traj: pd.DataFrame, surf: dict, geo: HeapGeometry, delta: float, lags, x_max_m: float,
                   slabs=None, bin_x_d: float = 4.0, bin_z_d: float = 0.5, min_pairs: int = 500,
                   window=None, R: dict | None = None) -> dict:
    """D from the non-affine normal path (see the module docstring): ``{"D", "msd", "by_slab"}``.

    ``msd``: ``[lag_s, <dZ^2>, pairs]`` rows of the interior starts; ``by_slab``: per depth
    slab ``[lo, hi)`` of ``slabs`` (start heights), its D (NaN without two lags of pairs).
    ``window`` (frames ``(m1, m2)``): D is the slope of a line ``<dZ^2> = 2 D dt + c`` fitted
    over the lags inside it (weighted by pairs); without it, the largest slope between
    consecutive lags (the former rule, kept for the record).
    """
    d, dt = geo.d, geo.dt
    R = R if R is not None else _residual_steps(traj, surf, geo, delta, bin_x_d, bin_z_d)
    xs, zs, cum = R["xs"], R["zs"], R["cum"]
    start = (xs < x_max_m) & R["in_layer"]
    inner = start & (zs > -delta + d) & (zs < -d)

    def slope(mask):
        rows = []
        for lag in lags:
            i, j = _pairs(R, mask, lag)
            if i.size >= min_pairs:
                # the variance: paths that start near the bed and stay in the layer are the ones
                # that went up (the others deposited), a mean that is not spread
                rows.append([lag * dt, float(np.var(cum[j] - cum[i])), int(i.size)])
        if window is not None:
            w = [r_ for r_ in rows if window[0] * dt - 1e-12 <= r_[0] <= window[1] * dt + 1e-12]
            if len(w) < 2:
                return float("nan"), rows
            t_, y_, n_ = (np.array(c, float) for c in zip(*w))
            return float(np.polyfit(t_, y_, 1, w=np.sqrt(n_))[0] / 2.0), rows
        sl = [(b[1] - a_[1]) / (2.0 * (b[0] - a_[0])) for a_, b in zip(rows[:-1], rows[1:])]
        return (max(sl) if sl else float("nan")), rows

    D, rows = slope(inner)
    by_slab = []
    for lo, hi in (slabs if slabs is not None else []):
        by_slab.append(slope(start & (zs >= max(lo, -delta + 0.5 * d)) & (zs < hi))[0])
    return {"D": D, "msd": rows, "by_slab": by_slab}


def segregation_truth(field: pd.DataFrame, traj: pd.DataFrame, surf: dict, geo: HeapGeometry, kin: dict,
                      x_max: float = 0.8, min_n: int = 30, lag: int = 1) -> dict:
    """w_s,i = w_i - w per bin against gamma_dot (1 - c_i); S_D,l, S_D,h (Figure 7a, eq. 3.3).

    Normal velocities are displacements over ``lag`` frames binned at their start
    (exact positions: no localisation noise to bias the drift).
    """
    d, dt, L = geo.d, geo.dt, surf["L"]
    disp = _displacements(traj, surf, geo, lag)
    w = disp["dn_"].to_numpy() / (lag * dt)
    xe = np.arange(0.0, L + 1e-9, 4 * d)
    delta = kin["delta"]
    ze = np.arange(-14 * d, 1e-9, 0.5 * d)
    ix, iz = _bin(disp["xs"].to_numpy(), xe), _bin(disp["zs"].to_numpy(), ze)
    nz = len(ze) - 1
    ok = (ix >= 0) & (iz >= 0)
    key = ix[ok] * nz + iz[ok]
    nb = (len(xe) - 1) * nz
    lt = disp["light"].to_numpy()[ok]
    a = disp["d"].to_numpy()[ok] ** 2
    res = {}
    sums = {}
    for name, m in (("light", lt), ("heavy", ~lt)):
        sums[name] = (np.bincount(key[m], minlength=nb), np.bincount(key[m], weights=w[ok][m], minlength=nb),
                      np.bincount(key[m], weights=a[m], minlength=nb))
    n_l, s_l, a_l = sums["light"]
    n_h, s_h, a_h = sums["heavy"]
    with np.errstate(invalid="ignore", divide="ignore"):
        w_l, w_h = s_l / n_l, s_h / n_h
        c_l = a_l / (a_l + a_h)
        w_mix = c_l * w_l + (1 - c_l) * w_h
    # shear rate du/dz of the binned u in each column (eq. 3.1's gamma_dot = du/dz)
    u = field.sort_values(["ix", "iz"])["u"].to_numpy().reshape(len(xe) - 1, nz)
    zc = 0.5 * (ze[:-1] + ze[1:])
    gam = np.gradient(np.nan_to_num(u), zc, axis=1).ravel()
    xc = np.repeat(0.5 * (xe[:-1] + xe[1:]), nz)
    zcc = np.tile(zc, len(xe) - 1)
    inside = (xc < x_max * L) & (zcc > -delta + 0.5 * d) & (zcc < -0.5 * d)
    table = []
    for name, n_i, w_i, c_i in (("light", n_l, w_l, c_l), ("heavy", n_h, w_h, 1 - c_l)):
        m = inside & (n_i >= min_n) & ((n_l + n_h) >= 2 * min_n) & np.isfinite(w_i) & (c_i > 0.05) & (c_i < 0.95)
        X = gam[m] * (1 - c_i[m])
        Y = (w_i - w_mix)[m]
        wt = n_i[m].astype(float)
        sd = float(np.sum(wt * X * Y) / np.sum(wt * X * X)) if m.any() else float("nan")
        res[name] = sd
        table.append(pd.DataFrame({"species": name, "x": xc[m], "z": zcc[m], "gamma_1mc": X, "w_s": Y, "n": n_i[m]}))
    return {"S_D_light": res["light"], "S_D_heavy": res["heavy"],
            "S_D": 0.5 * (abs(res["light"]) + abs(res["heavy"])), "points": pd.concat(table, ignore_index=True)}


def deposit_truth(traj: pd.DataFrame, surf: dict, geo: HeapGeometry, kin: dict, n_bins: int = 20) -> dict:
    """c_l(x) of the beads that left the flowing layer through z = -delta during the window."""
    d, L, delta = geo.d, surf["L"], kin["delta"]
    xs, zs = surface_coords(traj["x"].to_numpy(), traj["y"].to_numpy(), traj["frame"].to_numpy(), surf, geo)
    t = pd.DataFrame({"id": traj["id"].to_numpy(), "frame": traj["frame"].to_numpy(), "xs": xs, "zs": zs,
                      "a": traj["d"].to_numpy() ** 2, "light": traj["light"].to_numpy(bool)})
    t = t.sort_values(["id", "frame"])
    above = t["zs"].to_numpy() > -delta
    first = t.groupby("id").head(1)
    last = t.groupby("id").tail(1)
    # beads that were in the layer at some frame and ended below it
    ids_in = set(t.loc[above, "id"])
    ended = last[last["zs"] < -delta - 0.5 * d]
    ids = [i for i in ended["id"] if i in ids_in]
    lastin = t[above & t["id"].isin(ids)].groupby("id").tail(1)
    edges = np.linspace(0, 1, n_bins + 1)
    xn = lastin["xs"].to_numpy() / L
    b = _bin(xn, edges)
    ok = b >= 0
    aw = lastin["a"].to_numpy()[ok]
    lw = lastin["light"].to_numpy()[ok]
    A = np.bincount(b[ok], weights=aw, minlength=n_bins)
    Al = np.bincount(b[ok], weights=aw * lw, minlength=n_bins)
    N = np.bincount(b[ok], minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = Al / A
    _ = first
    return {"bin_edges": edges.tolist(), "bin_centres": (0.5 * (edges[:-1] + edges[1:])).tolist(),
            "c_light": c.tolist(), "n": N.tolist(), "n_deposited": int(ok.sum()),
            "mean_c_light": float(np.nansum(Al) / np.nansum(A)) if A.sum() else float("nan")}


def heap_truth(traj: pd.DataFrame, geo: HeapGeometry, seg_memory_times: float = 6.0) -> dict:
    """All of the above, SI units."""
    surf = fit_surface(traj, geo)
    kin, field, prof = kinematics_truth(traj, surf, geo)
    diff = diffusion_truth(traj, surf, geo, kin, field)
    # S_D by the lag of the displacements: one frame gives the bin-averaged velocity (the flux velocity,
    # which holds the diffusive flux -D dln(c_i)/dz); displacements over m memory times binned at their
    # start are the drift that eq. 4.2 separates from diffusion, up to a remainder ~tau/m of the
    # diffusive term (an AR(1) velocity: tau/m of it survives the sum).  The truth: m = 6 memory times
    # (the velocity autocorrelation's, diffusion["memory"]); by_lag has the other lags.
    nfr = int(traj["frame"].max() - traj["frame"].min())
    long_lag = max(1, min(int(math.ceil(seg_memory_times * diff["memory"]["tau"])), nfr // 3))
    lags = sorted({l for l in (1, 2, 4, 8, 16, 32, 64) if l < long_lag} | {long_lag})
    by_lag = []
    for lag in lags:
        r = segregation_truth(field, traj, surf, geo, kin, lag=lag)
        by_lag.append({"lag_s": lag * geo.dt, "S_D_light": r["S_D_light"], "S_D_heavy": r["S_D_heavy"],
                       "S_D": r["S_D"]})
    seg = r
    seg["by_lag"] = by_lag
    seg["lag_s"] = long_lag * geo.dt
    seg["lag_memory_times"] = long_lag / diff["memory"]["tau"]
    dep = deposit_truth(traj, surf, geo, kin)
    return {"surface": surf, "kinematics": kin, "field": field, "profiles": prof, "diffusion": diff,
            "segregation": seg, "deposit": dep}
