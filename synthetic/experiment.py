"""A complete small synthetic experiment: deposit stills, a video, truth.json, experiment.toml.

``experiment.toml`` follows the schema of :mod:`heapseg.experiment` (the
reader ``heapseg run`` uses, ``load_experiment``), with paths relative to the
TOML file::

    name = "synthetic ceramic-steel (Pe = 244, Lambda = 0.089)"

    [camera]
    px_size = 0.0003          # m per pixel
    fps = 400.0               # frames per second

    [particles]
    diameter = 0.003          # m (mean; +-10 % uniform spread)
    light = "ceramic"
    heavy = "steel"
    density_light = 4170.0    # kg/m^3 (paper Table 1)
    density_heavy = 7840.0
    c0 = 0.5                  # inlet light fraction

    [flow]
    feed_rate = 0.0036        # q, m^2/s (exact, from the video kinematics)

    [deposit]
    image = "deposit.png"
    heavy_ref = "heavy_ref.png"
    light_ref = "light_ref.png"
    surface = [x0, y0, x1, y1]  # px, upstream first
    below = 68.9              # px, vertical, surface to the box top
    height = 60.0             # px, vertical
    bins = 20

    [video]
    path = "video.avi"
    diameter_px = 10.0
    surface = [x0, y0, x1, y1]  # at frame 0
    frames = "0:40"
    polarity = "auto"         # "any" when a species is clear glass (video_polarity)

    [model]                   # how the deposit was drawn (kept in Experiment.extra)
    source = "model.solve"    # or "logistic" when the model is unavailable
    pe = 243.9                # of the video's own q, delta, D, L, S_D
    lam = 0.0887
    c0 = 0.5

    [truth]
    file = "truth.json"
    seed = 0

The TOML is written by hand (:func:`dumps_toml`, tables of numbers,
strings, booleans and lists) and read back with :mod:`tomllib`.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from heapseg.errors import InputError, check_positive
from heapseg.experiment import Experiment, load_experiment
from heapseg.io import output_dir, write_json

__all__ = ["CASES", "PaperCase", "ExperimentSetup", "dumps_toml", "write_experiment", "load_experiment",
           "Experiment", "experiment_toml"]

# Paper Table 1: bead density (kg/m^3) and diameter (m)
DENSITY = {"steel": 7840.0, "glass": 2580.0, "ceramic": 4170.0, "hd_ceramic": 6320.0}
DIAMETER = {"steel": 2.98e-3, "glass": 3.00e-3, "ceramic": 3.05e-3, "hd_ceramic": 3.12e-3}


@dataclass(frozen=True)
class PaperCase:
    """One row of the paper's Figure 10 (SI units)."""

    light: str
    heavy: str
    density_ratio: float
    q: float          # m^2/s
    sd: float         # m
    D: float          # m^2/s
    L: float          # m
    delta: float      # m
    pe: float
    lam: float


CASES = {
    "glass-steel": PaperCase("glass", "steel", 3.04, 0.0035, 0.29e-3, 2.24e-6, 0.40, 0.024, 189.0, 0.21),
    "ceramic-steel": PaperCase("ceramic", "steel", 1.88, 0.0036, 0.15e-3, 2.17e-6, 0.40, 0.023, 189.0, 0.12),
    "hd-ceramic-steel": PaperCase("hd_ceramic", "steel", 1.24, 0.0035, 0.05e-3, 2.27e-6, 0.39, 0.024, 192.0, 0.04),
}


# --- a small TOML writer -----------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool) or isinstance(v, np.bool_):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise InputError(f"TOML cannot hold a non-finite number: {f}")
        return repr(f)  # shortest exact round-trip
    if isinstance(v, (str, Path)):
        s = str(v).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        return f'"{s}"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise InputError(f"cannot write {type(v).__name__} to TOML")


#: the bead looks of :data:`synthetic.render.MATERIALS` (``ExperimentSetup.light``)
LOOKS = ("glass", "ceramic", "hd_ceramic", "steel")


def video_polarity(light: str, heavy: str = "steel") -> str:
    """The ``[video] polarity`` of a synthetic experiment: ``"any"`` when a species is clear glass
    (a bright rim, not a blob: the blob locator misses it), else ``"auto"``."""
    return "any" if "glass" in (light, heavy) else "auto"


def dumps_toml(data: dict) -> str:
    """Serialise ``{key: value | {key: value}}`` (one level of tables) as TOML."""
    lines = []
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    for k, v in scalars.items():
        if v is not None:
            lines.append(f"{k} = {_toml_value(v)}")
    for name, tab in tables.items():
        lines.append("")
        lines.append(f"[{name}]")
        for k, v in tab.items():
            if isinstance(v, dict):
                raise InputError(f"nested table [{name}.{k}] not supported")
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


# --- the experiment -----------------------------------------------------------------------

@dataclass(frozen=True)
class ExperimentSetup:
    """Options of ``heap-synth experiment``.

    Parameters
    ----------
    case : str
        Paper case of :data:`CASES` giving the materials, Pe and Λ of the
        deposit and the dimensional kinematics of the video.
    n_frames : int
        Video length.
    video_format : str
        ``avi`` (8-bit FFV1), ``tiff`` or ``png`` (folder).
    px_size : float
        m/px; 3e-4 makes a 3 mm bead 10 px.
    fps : float
        Frames per second.
    diameter_px : float
        Mean bead diameter in pixels (the video's; the SI diameter is
        ``diameter_px * px_size``).
    profile : str or None
        ``None``: draw the deposit from ``model.solve(pe, lam, c0)`` (falls back
        to the logistic profile if the model cannot run); ``"logistic"``: the
        analytic profile; anything else: a CSV ``x_norm,c_light``.
    seed : int
        Seed of everything.
    bit_depth : int
        8 or 16 (AVI holds 8 bits only).
    light : str, optional
        Look of the light beads in the images (``"glass"``, ``"ceramic"``, ``"hd_ceramic"``,
        ``"steel"``; default the case's material).  The physics (densities, Pe, Λ) stays the case's.
    tau, tau_strain, streamwise : float
        Velocity memory of the grains (see :class:`synthetic.video.HeapVideo`):
        correlation time in frames (None: ``tau_strain / gamma_dot``, the physical
        memory; 0, the default here: fresh steps -- the demo's 40 frames are far too
        short for the MSD to become diffusive with memory, and ``heap-ptv`` would
        report D only as a lower bound), correlation strain, streamwise fluctuation factor.
    warmup : int
        Frames the flow runs before filming starts (default 60: the generator's lattice start has
        melted, see :class:`synthetic.video.HeapVideo`).
    """

    case: str = "ceramic-steel"
    n_frames: int = 40
    video_format: str = "avi"
    px_size: float = 3.0e-4
    fps: float = 400.0
    diameter_px: float = 10.0
    profile: str | None = None
    seed: int = 0
    bit_depth: int = 8
    c0: float = 0.5
    tau: float | None = 0.0
    tau_strain: float = 0.5
    streamwise: float = 0.0
    warmup: int = 60
    light: str | None = None

    def __post_init__(self):
        if self.light is not None and self.light not in LOOKS:
            raise InputError(f"--light must be one of {', '.join(LOOKS)}, got {self.light!r}")
        if self.case not in CASES:
            raise InputError(f"--case must be one of {', '.join(CASES)}, got {self.case!r}")
        if self.video_format not in ("avi", "tiff", "png"):
            raise InputError(f"--format must be avi, tiff or png, got {self.video_format!r}")
        if self.bit_depth not in (8, 16):
            raise InputError(f"--bit-depth must be 8 or 16, got {self.bit_depth!r}")
        if self.bit_depth == 16 and self.video_format == "avi":
            raise InputError("--format avi holds 8-bit frames only; use --format tiff or png with --bit-depth 16")
        check_positive(self.px_size, "--px-size")
        check_positive(self.fps, "--fps")
        check_positive(self.diameter_px, "--diameter")
        if int(self.n_frames) != self.n_frames or self.n_frames < 2:
            raise InputError(f"--frames must be an integer >= 2, got {self.n_frames!r}")

    @property
    def paper(self) -> PaperCase:
        return CASES[self.case]

    @property
    def light_look(self) -> str:
        """The light beads' look in the images (``light``, else the case's material)."""
        return self.light or self.paper.light

    def video_kinematics(self) -> dict:
        """The paper case's q, δ, D, S_D in pixels and frames (eq. 3.1: u_s0 = k q / (δ (1 - e^-k)))."""
        pc, px, fps, k = self.paper, self.px_size, self.fps, 2.3
        us0 = k * pc.q / (pc.delta * (1.0 - math.exp(-k)))  # m/s at x = 0
        return {"us_inlet": us0 / px / fps, "delta": pc.delta / px, "k": k,
                "D": pc.D / px ** 2 / fps, "sd": pc.sd / px}


def consistent_numbers(si: dict) -> tuple[float, float]:
    """Pe = 2 q delta / (D L) and Lambda = S_D L / delta^2 of the video's own kinematics (SI)."""
    return (2.0 * si["q"] * si["delta"] / (si["D"] * si["L"]), si["S_D"] * si["L"] / si["delta"] ** 2)


def _profile_for(setup: ExperimentSetup, pe: float, lam: float):
    """The deposit's c_l(x): by default model.solve(pe, lam) with the video's own Pe and Lambda,
    so that the model fed the video's kinematics predicts the deposit (a self-consistent experiment)."""
    from .deposit import as_profile, logistic_profile, model_profile

    if setup.profile is None:
        try:
            return model_profile(pe, lam, setup.c0), {"source": "model.solve", "pe": pe, "lam": lam,
                                                     "c0": setup.c0,
                                                     "note": "Pe and Lambda of the video's q, delta, D, L, S_D"}
        except Exception as exc:  # noqa: BLE001 -- the model may be missing or broken: fall back
            print(f"heap-synth: model.solve unavailable ({type(exc).__name__}: {exc}); "
                  "using the logistic profile", file=sys.stderr)
            return logistic_profile(), {"source": "logistic", "x_mid": 0.5, "width": 0.1, "c0": 0.5}
    if setup.profile == "logistic":
        return logistic_profile(), {"source": "logistic", "x_mid": 0.5, "width": 0.1, "c0": 0.5}
    return as_profile(setup.profile), {"source": f"csv:{Path(setup.profile).name}"}


def experiment_toml(setup: ExperimentSetup, deposit_truth: dict, video_truth: dict, video_path: str,
                    model_info: dict, deposit_scene) -> dict:
    """The ``experiment.toml`` content as a dict (see the module docstring)."""
    pc = setup.paper
    s = deposit_scene
    box = np.asarray(deposit_truth["box"])
    below = float(box[0, 1] - s.surf.y_at(box[0, 0]))
    height = float(box[3, 1] - box[0, 1])
    return {
        "name": (f"synthetic {setup.case} (Pe = {model_info['pe']:.0f}, Lambda = {model_info['lam']:.3f})"
                 if "pe" in model_info else f"synthetic {setup.case}"),
        "camera": {"px_size": setup.px_size, "fps": setup.fps},
        "particles": {"diameter": round(setup.diameter_px * setup.px_size, 12), "light": pc.light, "heavy": pc.heavy,
                      "density_light": DENSITY[pc.light], "density_heavy": DENSITY[pc.heavy],
                      "c0": setup.c0, "size_spread": 0.10},
        "flow": {"feed_rate": video_truth["si"]["q"]},
        "deposit": {"image": "deposit.png", "heavy_ref": "heavy_ref.png", "light_ref": "light_ref.png",
                    "surface": list(s.surface), "below": below, "height": height,
                    "bins": int(s.n_bins), "box": box.tolist()},
        "video": {"path": video_path, "diameter_px": float(video_truth["diameter_px"]),
                  "surface": [c for p in video_truth["surface"] for c in p],
                  "frames": f"0:{int(video_truth['n_frames'])}", "polarity": video_polarity(setup.light_look, pc.heavy)},
        "model": model_info,
        "truth": {"file": "truth.json", "seed": int(setup.seed), "case": setup.case},
    }


def write_experiment(out, setup: ExperimentSetup | None = None, progress: bool = True) -> dict:
    """Write a complete synthetic experiment into folder ``out`` (atomically).

    Files: ``deposit.png``, ``heavy_ref.png``, ``light_ref.png``, the video
    (``video.avi``, ``video.tiff`` or folder ``video/``), ``trajectories.csv.gz``,
    ``truth.json`` (sections ``deposit`` and ``video``), ``experiment.toml``.

    Returns
    -------
    dict
        The truth written to ``truth.json``.
    """
    import cv2

    from .deposit import DepositScene, make_deposit
    from .render import RenderStyle, optics_truth
    from .video import HeapVideo
    from .writers import write_video

    setup = setup or ExperimentSetup()
    pc = setup.paper
    d = setup.diameter_px
    style = RenderStyle.experiment(bit_depth=setup.bit_depth)
    kin = setup.video_kinematics()
    # a deep bed and a tall box (15 d) with stratified species, so that bead-count noise
    # (binomial ~0.09 per bin in a 6 d box) does not mask the comparison with theory
    scene = DepositScene(shape=(720, 1000), box_height=15 * d, sampling="stratified",
                         diameter_px=d, delta_px=kin["delta"],
                         layer_c=setup.c0, px_size=setup.px_size, fps=setup.fps,
                         heavy_material=pc.heavy, light_material=setup.light_look, style=style, seed=setup.seed)
    video = HeapVideo(n_frames=int(setup.n_frames), diameter_px=d, us_inlet=kin["us_inlet"],
                      delta=kin["delta"], k=kin["k"], D=kin["D"], sd=kin["sd"], c_light=setup.c0,
                      fps=setup.fps, px_size=setup.px_size, heavy_material=pc.heavy, light_material=setup.light_look,
                      style=style, tau=setup.tau, tau_strain=setup.tau_strain, streamwise=setup.streamwise,
                      seed=setup.seed, warmup=int(setup.warmup))
    vname = {"avi": "video.avi", "tiff": "video.tiff", "png": "video"}[setup.video_format]
    vtruth = video.truth(trajectories="trajectories.csv.gz")
    # The video's heap is shorter than the paper's (L = L_px * px_size), so its Pe and Lambda
    # differ from the paper case's; draw the deposit with the video's own numbers.
    prof, model_info = _profile_for(setup, *consistent_numbers(vtruth["si"]))
    dep = make_deposit(scene, prof)
    vtruth["path"] = vname
    vtruth["paper_case"] = setup.case
    vtruth["optics"] = optics_truth(style, pc.heavy, setup.light_look, d)
    truth = {"deposit": dict(dep.truth, image="deposit.png", heavy_ref="heavy_ref.png",
                             light_ref="light_ref.png", model=model_info),
             "video": vtruth}
    toml = experiment_toml(setup, dep.truth, vtruth, vname, model_info, scene)
    with output_dir(out) as tmp:
        for name, img in (("deposit.png", dep.image), ("heavy_ref.png", dep.heavy_ref),
                          ("light_ref.png", dep.light_ref)):
            if not cv2.imwrite(str(tmp / name), img):
                raise InputError(f"cannot write {name}")
        write_video(video, tmp / vname, setup.video_format, trajectories=tmp / "trajectories.csv.gz",
                    progress=progress)
        write_json(tmp / "truth.json", truth)
        (tmp / "experiment.toml").write_text(dumps_toml(toml))
    return truth
