"""A DEM bounded heap as heapseg's independent ground truth (``heap-synth dem``).

The heap is simulated in LAMMPS (:mod:`synthetic.dem_lammps`: 2D discs, the
paper's §2a contact model and parameters, a feed at the left and a right wall),
recorded at a camera frame rate over a window of steady flow, and written as an
experiment folder in the layout of ``heap-synth experiment`` so that
``heapseg run DIR/experiment.toml`` runs on it unchanged::

    trajectories.parquet   frame, id, x, y, species, diameter_px, xs, zs, flowing (px, image axes)
                           + x_m, y_m, d_m (SI, lab frame, y up)
    video.avi              the window rendered with heapseg's bead renderer
    deposit.png            the heap at the last frame; heavy_ref.png / light_ref.png: the same beads,
                           all heavy / all light
    truth.json             "video", "deposit" (keys of heap-synth experiment) and "dem"
                           (run parameters, runtime, the §3 truth in SI)
    dem_kinematics.json    the DEM truth as a kinematics JSON (heap-model compare --kinematics)
    dem_field.csv          the binned u, w, c_l of the truth; dem_segregation_points.csv: Figure 7a points
    experiment.toml        read by heapseg run

The truth is computed from the exact trajectories by the paper's definitions
(:mod:`synthetic.dem_truth`).  Python API::

    from heapseg.synthetic.dem import DemSetup, write_dem_experiment, render_dem_folder
    truth = write_dem_experiment("out/", DemSetup(density_ratio=3.04, seconds=2.0))
    render_dem_folder("out/", "out2/")     # re-render a saved run (its trajectories) without LAMMPS
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from heapseg.errors import InputError, check_positive
from heapseg.geometry import Surface, box_below_surface
from heapseg.io import output_dir, write_json

from .dem_lammps import INSTALL_HINT, DemParams, lammps_available, load_lammps, simulate
from .dem_quasi2d import simulate_quasi2d
from .dem_truth import HeapGeometry, heap_truth, surface_coords
from .experiment import dumps_toml
from .render import RenderStyle, light_direction, optics_truth, render_frame
from .writers import write_frames

__all__ = ["DemSetup", "INSTALL_HINT", "lammps_available", "load_lammps", "write_dem_experiment",
           "render_dem_folder", "read_trajectories", "front_layer", "staging_dir", "geometry_options", "trajectories_table", "light_material_for"]

# Paper Table 1 densities: the look of the light species follows its density
_LOOKS = {"glass": 2580.0, "ceramic": 4170.0, "hd_ceramic": 6320.0}
_RHO_STEEL = 7840.0


def light_material_for(density_ratio: float) -> str:
    """The bead look (Table 1) whose density is nearest to steel / R_D."""
    rho = _RHO_STEEL / density_ratio
    return min(_LOOKS, key=lambda m: abs(math.log(_LOOKS[m] / rho)))


@dataclass(frozen=True)
class DemSetup(DemParams):
    """Options of ``heap-synth dem``: the heap's physics (:class:`DemParams`, SI units) and
    how it is filmed.

    Parameters
    ----------
    density_ratio, feed_rate, c0, seconds, spinup, fps, seed, width_d, ...
        The heap (:class:`DemParams`).
    diameter_px : float
        Bead diameter in the video (sets px_size = d / diameter_px).
    light_material : str
        Look of the light beads: ``"ceramic"`` (default: the pair of the paper's PTV
        images, Figure 2b, which heap-ptv labels reliably), ``"glass"``, ``"hd_ceramic"``,
        or ``"auto"`` (the Table 1 material nearest in density, :func:`light_material_for`).
        The look does not change the physics.  Under this lighting heap-ptv's default locator
        finds ~8 % of the rendered glass beads, ``--polarity any`` 98 % but with u_s 9 % high
        (docs/dem.md), so glass is not the default.
    light_elevation_deg : float
        Elevation of the light above the image plane (90 = frontal), from the upper left.
    bins : int
        Streamwise bins of the deposit truth.
    """

    diameter_px: float = 10.0
    light_material: str = "ceramic"
    light_elevation_deg: float = 70.0
    bins: int = 20

    def __post_init__(self):
        super().__post_init__()  # the physics
        check_positive(self.diameter_px, "--diameter")
        if not 0 < self.light_elevation_deg <= 90:
            raise InputError(f"light elevation must be in (0, 90] degrees, got {self.light_elevation_deg!r}")
        if self.light_material not in ("auto", *_LOOKS):
            raise InputError(f"light look must be auto, glass, ceramic or hd_ceramic, got {self.light_material!r}")

    @property
    def params(self) -> DemParams:
        """The physics alone (what LAMMPS is given)."""
        return DemParams(**{f: getattr(self, f) for f in DemParams.__dataclass_fields__})

    @property
    def px_size(self) -> float:
        return self.diameter / self.diameter_px

    @property
    def light_look(self) -> str:
        if self.light_material == "auto":
            return light_material_for(self.density_ratio)
        return self.light_material


# --- trajectories --------------------------------------------------------------------------

def trajectories_table(run) -> pd.DataFrame:
    """The recorded frames of a :class:`DemRun` as one SI table ``frame, id, x_m, y_m, d_m, light``
    (+ ``y_gap``, m from the front plate, for a quasi2d heap)."""
    parts = []
    for f, fr in enumerate(run.frames):
        cols = {"frame": np.full(fr["id"].size, f, np.int32), "id": fr["id"].astype(np.int32),
                "x_m": fr["x"], "y_m": fr["y"], "d_m": fr["d"], "light": fr["light"]}
        if "z" in fr:
            cols["y_gap"] = fr["z"]
        parts.append(pd.DataFrame(cols))
    return pd.concat(parts, ignore_index=True)


def front_layer(df: pd.DataFrame, diameter: float) -> pd.DataFrame:
    """The beads the camera sees: centres within one mean diameter of the front plate (y_gap < d).

    A disc2d table (no ``y_gap``) is all front layer."""
    if "y_gap" not in df:
        return df
    return df[df["y_gap"].to_numpy() < diameter]


def read_trajectories(path) -> tuple[pd.DataFrame, dict]:
    """Read ``trajectories.parquet`` (or a compact test ``.npz``): the SI table and its metadata."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"trajectories file not found: {path}")
    if path.suffix == ".npz":
        z = np.load(path, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        q = meta["quantum_m"]
        df = pd.DataFrame({"frame": z["frame"].astype(np.int32), "id": z["id"].astype(np.int32),
                           "x_m": z["x_q"] * q, "y_m": z["y_q"] * q, "d_m": z["d_q"] * q,
                           "light": z["light"].astype(bool)})
        return df, meta
    tab = pq.read_table(path)
    meta = json.loads(tab.schema.metadata[b"heapseg_dem"].decode())
    cols = ["frame", "id", "x_m", "y_m", "d_m", "light"] + (["y_gap"] if "y_gap" in tab.schema.names else [])
    df = tab.select(cols).to_pandas()
    return df, meta


def write_npz(path, df: pd.DataFrame, meta: dict, quantum: float = 1e-6) -> None:
    """Compact test copy: positions quantised to ``quantum`` m (1 µm = 1/3000 d), zip-compressed."""
    meta = dict(meta, quantum_m=quantum)
    np.savez_compressed(path, frame=df["frame"].to_numpy(np.int16), id=df["id"].to_numpy(np.int32),
                        x_q=np.rint(df["x_m"].to_numpy() / quantum).astype(np.int32),
                        y_q=np.rint(df["y_m"].to_numpy() / quantum).astype(np.int32),
                        d_q=np.rint(df["d_m"].to_numpy() / quantum).astype(np.int16),
                        light=df["light"].to_numpy(bool), meta=np.array(json.dumps(meta)))


# --- camera --------------------------------------------------------------------------------

class Camera:
    """Lab (m, y up) to image (px, y down): x_px = x/px + margin, y_px = (y_top - y)/px."""

    def __init__(self, px_size: float, y_top: float, shape: tuple, margin: float):
        self.px, self.y_top, self.shape, self.margin = float(px_size), float(y_top), tuple(shape), float(margin)

    def to_px(self, x, y):
        return np.asarray(x) / self.px + self.margin, (self.y_top - np.asarray(y)) / self.px

    def as_dict(self):
        return {"px_size": self.px, "y_top_m": self.y_top, "shape": list(self.shape), "margin_px": self.margin,
                "mapping": "x_px = x_m/px_size + margin_px, y_px = (y_top_m - y_m)/px_size"}


def _frame_camera(setup: DemSetup, surf: dict, geo: HeapGeometry, n_frames: int, box_depth_m: float) -> Camera:
    px, d, W = setup.px_size, geo.d, geo.width
    t_end = (n_frames - 1) * geo.dt
    tan_a = math.tan(surf["alpha"])
    h_left_end = surf["h0"] + surf["vertical_rise"] * t_end + geo.x0 * tan_a     # surface at x = 0, last frame
    h_wall_0 = surf["h0"] - (W - geo.x0) * tan_a                               # surface at the wall, frame 0
    y_top = h_left_end + 4 * d
    y_bot = min(h_wall_0 - box_depth_m, h_wall_0 + surf["vertical_rise"] * t_end - box_depth_m) - 1.5 * d
    height = int(math.ceil((y_top - y_bot) / px / 8.0) * 8)
    margin = 10.0
    width = int(math.ceil((W / px + 2 * margin) / 8.0) * 8)
    return Camera(px, y_top, (height, width), margin)


def _style(setup: DemSetup):
    return RenderStyle.experiment(light_dir=light_direction(200.0, setup.light_elevation_deg))


def _image_surface(surf: dict, geo: HeapGeometry, cam: Camera, frame: int) -> list:
    """Surface points (upstream x0, downstream wall) in px at ``frame``."""
    h = surf["h0"] + surf["vertical_rise"] * frame * geo.dt
    x_a, x_b = geo.x0, geo.width
    y_a, y_b = h, h - (geo.width - geo.x0) * math.tan(surf["alpha"])
    pa, pb = cam.to_px(x_a, y_a), cam.to_px(x_b, y_b)
    return [float(pa[0]), float(pa[1]), float(pb[0]), float(pb[1])]


def _frames(df: pd.DataFrame):
    for f, g in df.groupby("frame", sort=True):
        yield int(f), g


# --- the folder ----------------------------------------------------------------------------

def _truth_tables(df: pd.DataFrame, geo: HeapGeometry):
    t = df.rename(columns={"x_m": "x", "y_m": "y", "d_m": "d"})
    return heap_truth(t, geo)


def _video_truth(T: dict, setup: DemSetup, geo: HeapGeometry, cam: Camera, n_frames: int, style) -> dict:
    px = setup.px_size
    ff = setup.params.frame_dt            # the real frame interval (whole DEM steps)
    kin, surf, diff, seg = T["kinematics"], T["surface"], T["diffusion"], T["segregation"]
    s_pt = _image_surface(surf, geo, cam, 0)
    s_last = _image_surface(surf, geo, cam, n_frames - 1)
    to_pf = px / ff                        # m/s -> px/frame
    L_px = kin["L"] / px
    return {
        "units": "px,frame", "source": "DEM (LAMMPS), truth from the exact trajectories",
        "n_frames": int(n_frames), "fps": float(1.0 / ff), "px_size": float(px), "shape": list(cam.shape),
        "diameter_px": float(setup.diameter_px), "size_spread": 0.10,
        "surface": [[s_pt[0], s_pt[1]], [s_pt[2], s_pt[3]]],
        "surface_last_frame": [[s_last[0], s_last[1]], [s_last[2], s_last[3]]],
        "alpha_deg": surf["alpha_deg"], "L_px": L_px,
        "delta_px": kin["delta"] / px, "k": kin["k"],
        "us_inlet_px_per_frame": kin["us_inlet"] / to_pf,
        "us_slope_px_per_frame_per_px": kin["us_slope"] * ff,
        "q_px2_per_frame": kin["q"] / px ** 2 * ff,
        "rise_velocity_px_per_frame": kin["rise_velocity"] / to_pf,
        "vertical_rise_px_per_frame": kin["vertical_rise"] / to_pf,
        "xs_drift_px_per_frame": kin["vertical_rise"] / to_pf * math.sin(surf["alpha"]),
        "D_px2_per_frame": diff["D"] / px ** 2 * ff,
        "S_D_px": seg["S_D"] / px, "S_D_light_px": seg["S_D_light"] / px, "S_D_heavy_px": seg["S_D_heavy"] / px,
        "c_light_inlet": float(setup.c0), "heavy_material": "steel", "light_material": setup.light_look,
        "seed": int(setup.seed), "trajectories": "trajectories.parquet", "path": "video.avi",
        "optics": optics_truth(style, "steel", setup.light_look, setup.diameter_px),
        "si": {"us_inlet": kin["us_inlet"], "us_slope": kin["us_slope"], "delta": kin["delta"], "L": kin["L"],
               "rise_velocity": kin["rise_velocity"], "vertical_rise": kin["vertical_rise"], "D": diff["D"],
               "S_D": seg["S_D"], "S_D_light": seg["S_D_light"], "S_D_heavy": seg["S_D_heavy"], "q": kin["q"],
               "diameter": geo.d, "k": kin["k"], "alpha_deg": surf["alpha_deg"],
               # independent definitions beside the ones above (dem_truth's module docstring)
               "D_long_time": diff["D_long_time"], "memory_time_s": diff["memory_time"]["tau"] * geo.dt,
               "S_D_drift": seg["S_D_drift"], "S_D_drift_light": seg["S_D_drift_light"],
               "S_D_drift_heavy": seg["S_D_drift_heavy"], "delta_bar_inside_L": kin["delta_bar_inside_L"]},
        "definitions": {
            "surface": "top envelope (highest centre + d/2 per 2 d column), median about a line per frame; "
                       "one alpha for the window, height rising linearly (vertical_rise)",
            "x0": "feed-zone edge: 2.5 feed-zone widths from the left wall; L from x0 to the right wall",
            "u_s, delta": "u_s(x): ln u of the upper layer fitted in z, at z = 0; delta: u = 0.1 u_s",
            "D": "slope of the non-affine normal path's <dZ^2> over lags of 10-20 memory times (velocity "
                 "autocorrelation's integral time)",
            "S_D": "slopes of w_i - w against du/dz (1 - c_i) over bins, (|S_D,l| + |S_D,h|)/2; w_i from "
                   "displacements over 6 memory times of the normal velocity (the drift; dem.segregation.by_lag has "
                   "shorter lags)",
            "q": "v_r' L",
            "D_long_time": "slope of a line fitted to the non-affine normal path's <dZ^2> over lags of 10-20 "
                           "memory times (the velocity autocorrelation's integral time, memory_time_s)",
            "S_D_drift": "as S_D, w_i from displacements over 6 memory times of the normal velocity",
            "delta_bar_inside_L": "mean of delta(x) over the columns inside 0 < x < L",
        },
    }


def box_counts(xp, yp, light, area, surface: Surface, box, below: float, height: float, bins: int) -> dict:
    """Beads with centres in the deposit box (image pixels), per bin of its columns.

    ``box`` is :func:`heapseg.geometry.box_below_surface`'s corners, ``below`` and ``height``
    its depth under ``surface`` and its height (pixels), ``area`` each bead's weight for the
    area fraction (d²).  Returns ``n``, ``n_light`` (per bin), ``light_fraction``,
    ``light_fraction_area`` and ``inside`` (the beads counted)."""
    xp, yp = np.asarray(xp, float), np.asarray(yp, float)
    light, area = np.asarray(light, bool), np.asarray(area, float)
    box = np.asarray(box, float)
    xa, xb = box[0, 0], box[1, 0]
    top = surface.y_at(xp) + below
    inside = (xp >= xa) & (xp < xb) & (yp >= top) & (yp < top + height)
    edges = np.linspace(0.0, 1.0, bins + 1)
    b = np.clip(np.digitize((xp - xa) / (xb - xa), edges) - 1, 0, bins - 1)
    n = np.bincount(b[inside], minlength=bins)
    nl = np.bincount(b[inside], weights=light[inside], minlength=bins)
    a = np.bincount(b[inside], weights=area[inside], minlength=bins)
    al = np.bincount(b[inside], weights=(area * light)[inside], minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        return {"n": n, "n_light": nl, "light_fraction": nl / n, "light_fraction_area": al / a, "inside": inside}


def _deposit_truth(df_last: pd.DataFrame, setup: DemSetup, surf: dict, geo: HeapGeometry, cam: Camera,
                   kin: dict, frame: int) -> dict:
    """Box in the bed under the last frame's surface and its realised per-bin light fraction."""
    px, d = setup.px_size, setup.diameter_px
    sp = _image_surface(surf, geo, cam, frame)
    s = Surface.from_points(sp)
    below = kin["delta"] / px / math.cos(surf["alpha"]) + 1.0 * d
    height = 7.0 * d
    box = box_below_surface(s, below, height, columns=(sp[0], sp[2] - 1.0 * d))
    xp, yp = cam.to_px(df_last["x_m"].to_numpy(), df_last["y_m"].to_numpy())
    dpx = df_last["d_m"].to_numpy() / px
    bc = box_counts(xp, yp, df_last["light"].to_numpy(bool), dpx ** 2, s, box, below, height, setup.bins)
    edges = np.linspace(0.0, 1.0, setup.bins + 1)
    return {"units": "px", "box": box.tolist(), "surface": [[sp[0], sp[1]], [sp[2], sp[3]]],
            "alpha_deg": surf["alpha_deg"], "L_px": kin["L"] / px, "below": float(below), "height": float(height),
            "bin_edges": edges.tolist(), "bin_centres": (0.5 * (edges[:-1] + edges[1:])).tolist(),
            "light_fraction": bc["light_fraction"].tolist(), "light_fraction_area": bc["light_fraction_area"].tolist(),
            "n_particles": bc["n"].astype(int).tolist(), "n_light": bc["n_light"].astype(int).tolist(),
            "n_particles_box": int(bc["inside"].sum()), "frame": int(frame),
            "image": "deposit.png", "heavy_ref": "heavy_ref.png", "light_ref": "light_ref.png",
            "definition": "light beads / beads with centres in the box, per bin of the box's columns "
                          "(the heap at the last frame of the window)"}


def _toml(setup: DemSetup, vtruth: dict, dtruth: dict, kin: dict, n_frames: int) -> dict:
    p = setup.params
    return {
        "name": f"DEM heap R_D = {setup.density_ratio:g}, q = {kin['q']:.4g} m^2/s, c0 = {setup.c0:g}",
        "camera": {"px_size": setup.px_size, "fps": vtruth["fps"]},
        "particles": {"diameter": p.diameter, "light": setup.light_look, "heavy": "steel",
                      "density_light": p.rho_light, "density_heavy": p.rho_heavy, "c0": setup.c0,
                      "size_spread": 0.10},
        "flow": {"feed_rate": kin["q"]},
        "deposit": {"image": "deposit.png", "heavy_ref": "heavy_ref.png", "light_ref": "light_ref.png",
                    "box": dtruth["box"], "bins": int(setup.bins)},
        "video": {"path": "video.avi", "diameter_px": float(setup.diameter_px),
                  "surface": [c for pt in vtruth["surface"] for c in pt], "frames": f"0:{int(n_frames)}",
                  "polarity": "any" if setup.light_look == "glass" else "auto"},
        "truth": {"file": "truth.json", "seed": int(setup.seed), "case": "dem"},
    }


def _px_table(df: pd.DataFrame, setup: DemSetup, surf: dict, geo: HeapGeometry, cam: Camera, kin: dict):
    xp, yp = cam.to_px(df["x_m"].to_numpy(), df["y_m"].to_numpy())
    xs, zs = surface_coords(df["x_m"].to_numpy(), df["y_m"].to_numpy(), df["frame"].to_numpy(), surf, geo)
    px = setup.px_size
    gap = {"y_gap": df["y_gap"].to_numpy()} if "y_gap" in df else {}
    return pd.DataFrame({
        "frame": df["frame"].to_numpy(np.int32), "id": df["id"].to_numpy(np.int32),
        "x": xp.astype(np.float32), "y": yp.astype(np.float32),
        "species": pd.Categorical(np.where(df["light"].to_numpy(bool), "light", "heavy")),
        "diameter_px": (df["d_m"].to_numpy() / px).astype(np.float32),
        "xs": (xs / px).astype(np.float32), "zs": (zs / px).astype(np.float32),
        "flowing": (zs > -kin["delta"]).astype(np.int8),
        "x_m": df["x_m"].to_numpy(), "y_m": df["y_m"].to_numpy(), "d_m": df["d_m"].to_numpy(np.float32),
        "light": df["light"].to_numpy(bool), **gap})


def _gap_averaged(df: pd.DataFrame, geo: HeapGeometry) -> dict:
    """The §3 truth of all beads across the gap (a quasi2d heap; the camera's is the front layer's)."""
    T = _truth_tables(df, geo)
    kin, diff, seg = T["kinematics"], T["diffusion"], T["segregation"]
    return {"definition": "the truth of every bead across the gap (the video's is the front layer's, y_gap < d)",
            "kinematics": kin, "D": diff["D"], "S_D": seg["S_D"], "S_D_light": seg["S_D_light"],
            "S_D_heavy": seg["S_D_heavy"], "alpha_deg": T["surface"]["alpha_deg"]}


def _write_folder(tmp: Path, df: pd.DataFrame, setup: DemSetup, meta: dict, progress: bool = True,
                  write_parquet: bool = True) -> dict:
    """Truth, video, stills, trajectories, truth.json and experiment.toml into ``tmp``."""
    t0 = time.perf_counter()
    geo = HeapGeometry(meta["width"], meta["diameter"], meta["x0"], meta["frame_dt"])
    full, df = df, front_layer(df, geo.d)           # the camera sees the front layer only
    T = _truth_tables(df, geo)
    t_truth = time.perf_counter() - t0
    surf, kin = T["surface"], T["kinematics"]
    frames = np.unique(df["frame"].to_numpy())
    n_frames = int(frames.size)
    box_depth = kin["delta"] / math.cos(surf["alpha"]) + 9.0 * geo.d
    cam = _frame_camera(setup, surf, geo, n_frames, box_depth)
    style = _style(setup)
    look = setup.light_look
    px = setup.px_size

    def video_frames():
        for f, g in _frames(df):
            xp, yp = cam.to_px(g["x_m"].to_numpy(), g["y_m"].to_numpy())
            yield render_frame(cam.shape, xp, yp, g["d_m"].to_numpy() / px, g["light"].to_numpy(bool),
                               heavy_material="steel", light_material=look, style=style,
                               rng=np.random.default_rng([setup.seed, 2, f]), ids=g["id"].to_numpy())

    t1 = time.perf_counter()
    write_frames(video_frames(), tmp / "video.avi", "avi", fps=1.0 / geo.dt, total=n_frames, progress=progress)
    t_video = time.perf_counter() - t1
    last = df[df["frame"] == frames[-1]]
    xp, yp = cam.to_px(last["x_m"].to_numpy(), last["y_m"].to_numpy())
    dd = last["d_m"].to_numpy() / px
    lt = last["light"].to_numpy(bool)
    for name, lab, k in (("deposit.png", lt, 3), ("heavy_ref.png", np.zeros_like(lt), 4),
                         ("light_ref.png", np.ones_like(lt), 5)):
        img = render_frame(cam.shape, xp, yp, dd, lab, heavy_material="steel", light_material=look, style=style,
                           rng=np.random.default_rng([setup.seed, k]), ids=last["id"].to_numpy())
        if not cv2.imwrite(str(tmp / name), img):
            raise InputError(f"cannot write {name}")
    vtruth = _video_truth(T, setup, geo, cam, n_frames, style)
    dtruth = _deposit_truth(last, setup, surf, geo, cam, kin, n_frames - 1)
    dep_layer = T["deposit"]
    diff, seg = T["diffusion"], T["segregation"]
    dem = {
        "units": "m,s", "engine": "LAMMPS (pair granular hooke + linear_history, 2D discs)",
        "params": meta.get("params", {}), "setup": asdict(setup), "camera": cam.as_dict(),
        "geometry": geo.as_dict(), "runtime": dict(meta.get("runtime", {}), truth_s=t_truth, render_s=t_video),
        "surface": {k: v for k, v in surf.items() if not isinstance(v, list)},
        "kinematics": kin,
        "profiles": T["profiles"].to_dict(orient="list"),
        "diffusion": {k: v for k, v in diff.items()},
        "segregation": {"S_D_light": seg["S_D_light"], "S_D_heavy": seg["S_D_heavy"], "S_D": seg["S_D"],
                        "lag_s": seg["lag_s"], "by_lag": seg["by_lag"],
                        **{k: v for k, v in seg.items() if k.startswith("S_D_drift")},
                        "S_D_over_d": seg["S_D"] / geo.d,
                        "C": seg["S_D"] / (geo.d * math.log(setup.density_ratio)) if setup.density_ratio != 1 else None,
                        "n_points": int(len(seg["points"]))},
        "deposit_layer": dep_layer,
        "pe": 2 * kin["q"] * kin["delta"] / (diff["D"] * kin["L"]),
        "lam": seg["S_D"] * kin["L"] / kin["delta"] ** 2,
    }
    if "y_gap" in full:
        dem["engine"] = "LAMMPS (pair granular hooke + linear_history, spheres between frictional plates)"
        dem["front_layer"] = {"definition": "beads with centres within d of the front plate (y_gap < d): "
                                            "what the video shows and the 'video' truth describes",
                              "n_per_frame": float(df.groupby("frame").size().mean()),
                              "n_all_per_frame": float(full.groupby("frame").size().mean())}
        dem["gap_averaged"] = _gap_averaged(full, geo)
    truth = {"video": vtruth, "deposit": dtruth, "dem": dem}
    write_json(tmp / "truth.json", truth)
    write_json(tmp / "dem_kinematics.json", dem_kinematics(truth))
    seg["points"].to_csv(tmp / "dem_segregation_points.csv", index=False)
    T["field"].to_csv(tmp / "dem_field.csv", index=False)
    if write_parquet:
        tab = pa.Table.from_pandas(_px_table(full, setup, surf, geo, cam, kin), preserve_index=False)
        tab = tab.replace_schema_metadata({**(tab.schema.metadata or {}),
                                           b"heapseg_dem": json.dumps(meta).encode()})
        pq.write_table(tab, tmp / "trajectories.parquet", compression="zstd")
    (tmp / "experiment.toml").write_text(dumps_toml(_toml(setup, vtruth, dtruth, kin, n_frames)))
    return truth


def dem_kinematics(truth: dict) -> dict:
    """The DEM truth as a kinematics JSON (the keys of heap-ptv's kinematics.json, SI) for heap-model compare."""
    v = truth["video"]["si"]
    return {"units": "m,s", "source": "DEM truth (exact trajectories)", "alpha_deg": v["alpha_deg"],
            "delta": v["delta"], "k": v["k"], "us_inlet": v["us_inlet"], "us_slope": v["us_slope"], "L": v["L"],
            "q": v["q"], "rise_velocity": v["rise_velocity"], "D": v["D"], "S_D": v["S_D"],
            "S_D_light": v["S_D_light"], "S_D_heavy": v["S_D_heavy"], "diameter": v["diameter"],
            "n_frames": truth["video"]["n_frames"]}


def run_meta(setup: DemSetup, run) -> dict:
    p = run.params
    return {"width": p.width, "diameter": p.diameter, "x0": p.x0, "frame_dt": p.frame_dt,
            "params": p.as_dict(), "setup": asdict(setup),
            "runtime": {"dem_s": run.runtime_s, "n_steps": run.n_steps, "particle_steps": run.particle_steps,
                        "particle_steps_per_s": run.particle_steps / max(run.runtime_s, 1e-9),
                        "n_inserted": run.n_inserted, "n_final": int(run.frames[-1]["id"].size),
                        "lammps_version": run.lammps_version, "ranks": run.nprocs}}


def geometry_options(geometry: str, diameter: float, width: float | None, gap: float) -> dict:
    """DemSetup fields of a geometry from SI options (the CLI's --geometry, --diameter, --width, --gap).

    quasi2d: the paper's set-up (§2a): W = 0.5 m, the feed over W'_F = 0.06 m, the bottom at
    16 deg, the bed pre-packed below a 20 deg surface (repose 18-21 deg).
    """
    if geometry == "disc2d":
        width_d = 60.0 if width is None else width / diameter
        return {"geometry": "disc2d", "diameter": diameter, "width_d": width_d,
                "feed_d": min(6.0, 0.3 * width_d)}
    width = 0.5 if width is None else width
    width_d = width / diameter
    feed_d = min(0.06 / diameter, 0.2 * width_d)
    height_d = 12.0 + width_d * (math.tan(math.radians(16.0)) + math.tan(math.radians(22.0))) + 30.0
    return {"geometry": "quasi2d", "diameter": diameter, "gap": gap, "width_d": width_d, "feed_d": feed_d,
            "base_angle_deg": 16.0, "init_angle_deg": 20.0, "bed_d": 4.0, "height_d": height_d}


def staging_dir(out) -> Path:
    """Where a quasi2d run keeps its restart files until the folder is written (``OUT/.dem-staging``)."""
    return Path(out) / ".dem-staging"


def write_dem_experiment(out, setup: DemSetup | None = None, progress: bool = True,
                         npz: str | Path | None = None, resume: bool = False,
                         restart_every: int = 20000) -> dict | None:
    """Run the DEM and write the experiment folder ``out`` (atomically); returns the truth.

    ``npz``: also write the compact test copy of the trajectories there.  A quasi2d heap
    writes restart files into :func:`staging_dir` (removed once the folder is written) and,
    with ``resume``, continues from them.  Under MPI only rank 0 writes; the others return None.
    """
    setup = setup or DemSetup()
    load_lammps()              # fail early, with the install hint
    if setup.geometry == "quasi2d":
        staging = staging_dir(out)
        run = simulate_quasi2d(setup.params, progress=progress, staging=staging, resume=resume,
                               restart_every=restart_every)
        if run.rank != 0:
            run.finish()
            return None
        try:
            return _write_run(out, setup, run, npz, staging, progress)
        finally:
            run.finish()
    elif resume:
        raise InputError("--resume needs --geometry quasi2d (the disc heap writes no restart files)")
    return _write_run(out, setup, simulate(setup.params, progress=progress), npz, None, progress)


def _write_run(out, setup: DemSetup, run, npz, staging, progress: bool) -> dict:
    df = trajectories_table(run)
    meta = run_meta(setup, run)
    if npz is not None:
        write_npz(npz, df, meta)
    with output_dir(out) as tmp:
        truth = _write_folder(tmp, df, setup, meta, progress=progress)
    if staging is not None:
        shutil.rmtree(staging, ignore_errors=True)
    return truth


def render_dem_folder(trajectories, out, setup: DemSetup | None = None, progress: bool = True,
                      frames: slice | None = None) -> dict:
    """Write an experiment folder from saved trajectories (a ``trajectories.parquet`` or test ``.npz``)."""
    df, meta = read_trajectories(trajectories)
    if setup is None:
        s = dict(meta.get("setup", {}))
        setup = DemSetup(**{k: v for k, v in s.items() if k in DemSetup.__dataclass_fields__ and v is not None})
    if frames is not None:
        keep = np.unique(df["frame"])[frames]
        df = df[df["frame"].isin(keep)].copy()
        df["frame"] = df["frame"] - int(keep[0])
    with output_dir(out) as tmp:
        truth = _write_folder(tmp, df, setup, meta, progress=progress)
    return truth
