"""The experiment description file (TOML) that ``heapseg run`` reads.

One file says where the images are and how the experiment was set up; paths
are relative to the file.  A minimal example::

    name = "glass-steel, q = 3.5 cm^2/s"

    [camera]
    px_size = 3.0e-4        # m per pixel
    fps = 400.0             # frames per second

    [particles]
    diameter = 0.003        # m
    light = "glass"         # names are informative only
    heavy = "steel"
    density_light = 2580.0  # kg/m^3
    density_heavy = 7840.0  # kg/m^3
    c0 = 0.5                # inlet light fraction

    [flow]                  # optional
    feed_rate = 0.0035      # 2D feed rate q, m^2/s (else measured by PTV)

    [deposit]
    image = "deposit.png"
    heavy_ref = "heavy_ref.png"
    light_ref = "light_ref.png"
    surface = [100.0, 80.0, 900.0, 371.0]   # x0, y0, x1, y1 px, upstream first; or "auto"
    below = 40.0            # px, vertical, surface to the box's top edge
    height = 120.0          # px, vertical
    bins = 20

    [video]
    path = "video.avi"
    diameter_px = 10.0
    surface = [100.0, 80.0, 900.0, 371.0]   # at the first frame; or "auto"
    frames = "0:400"        # optional A:B[:S]

``[deposit]`` may give ``box = [[x, y] x 4]`` (upstream-top, downstream-top,
downstream-bottom, upstream-bottom) instead of ``surface``/``below``/``height``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError, require_file

__all__ = ["Experiment", "DepositSetup", "VideoSetup", "load_experiment"]


@dataclass(frozen=True)
class DepositSetup:
    image: Path
    heavy_ref: Path
    light_ref: Path
    surface: tuple | str | None = None
    below: float | None = None
    height: float | None = None
    box: tuple | None = None
    columns: tuple | None = None
    bins: int = 20


@dataclass(frozen=True)
class VideoSetup:
    path: Path
    diameter_px: float
    surface: tuple | str = "auto"
    frames: str | None = None


@dataclass(frozen=True)
class Experiment:
    """A parsed, validated experiment description (SI units)."""

    source: Path
    name: str
    px_size: float | None
    fps: float | None
    diameter: float | None
    density_light: float | None
    density_heavy: float | None
    c0: float = 0.5
    feed_rate: float | None = None
    light: str = "light"
    heavy: str = "heavy"
    deposit: DepositSetup | None = None
    video: VideoSetup | None = None
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def density_ratio(self) -> float | None:
        if self.density_light and self.density_heavy:
            return self.density_heavy / self.density_light
        return None


def _num(table, key, where, positive=True, required=False):
    if key not in table:
        if required:
            raise InputError(f"{where}: missing key '{key}'")
        return None
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{where}: '{key}' must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise InputError(f"{where}: '{key}' must be > 0, got {v!r}")
    return float(v)


def _surface(v, where):
    if v is None or v == "auto":
        return v
    try:
        flat = [float(t) for t in (v if not isinstance(v[0], (list, tuple)) else [a for p in v for a in p])]
    except (TypeError, ValueError, IndexError):
        flat = []
    if len(flat) != 4 or not all(math.isfinite(t) for t in flat):
        raise InputError(f"{where}: 'surface' must be \"auto\" or [x0, y0, x1, y1], got {v!r}")
    return tuple(flat)


def load_experiment(path) -> Experiment:
    """Read and validate an experiment TOML file; paths resolved relative to it."""
    path = require_file(path, "experiment file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a valid TOML file ({exc})") from None
    base = path.parent
    cam = data.get("camera", {})
    par = data.get("particles", {})
    flow = data.get("flow", {})
    where = str(path)

    deposit = None
    if "deposit" in data:
        d = data["deposit"]
        w = f"{where} [deposit]"
        for key in ("image", "heavy_ref", "light_ref"):
            if key not in d:
                raise InputError(f"{w}: missing key '{key}'")
        box = d.get("box")
        surface = _surface(d.get("surface"), w)
        if box is None and surface is None:
            raise InputError(f"{w}: give either 'box' or 'surface' with 'below' and 'height'")
        if box is None and ("below" not in d or "height" not in d):
            raise InputError(f"{w}: 'surface' needs 'below' and 'height' (pixels)")
        bins = d.get("bins", 20)
        if not isinstance(bins, int) or bins < 1:
            raise InputError(f"{w}: 'bins' must be a positive integer, got {bins!r}")
        deposit = DepositSetup(
            image=base / d["image"], heavy_ref=base / d["heavy_ref"], light_ref=base / d["light_ref"],
            surface=surface, below=_num(d, "below", w, positive=False), height=_num(d, "height", w),
            box=tuple(tuple(map(float, p)) for p in box) if box is not None else None,
            columns=tuple(map(float, d["columns"])) if "columns" in d else None, bins=bins)

    video = None
    if "video" in data:
        v = data["video"]
        w = f"{where} [video]"
        if "path" not in v:
            raise InputError(f"{w}: missing key 'path'")
        video = VideoSetup(path=base / v["path"], diameter_px=_num(v, "diameter_px", w, required=True),
                           surface=_surface(v.get("surface", "auto"), w), frames=v.get("frames"))

    if deposit is None and video is None:
        raise InputError(f"{where}: needs a [deposit] or a [video] section (nothing to analyse)")

    c0 = _num(par, "c0", f"{where} [particles]", positive=False)
    if c0 is not None and not 0 <= c0 <= 1:
        raise InputError(f"{where} [particles]: 'c0' must be in [0, 1], got {c0}")
    return Experiment(
        source=path, name=str(data.get("name", path.stem)),
        px_size=_num(cam, "px_size", f"{where} [camera]"), fps=_num(cam, "fps", f"{where} [camera]"),
        diameter=_num(par, "diameter", f"{where} [particles]"),
        density_light=_num(par, "density_light", f"{where} [particles]"),
        density_heavy=_num(par, "density_heavy", f"{where} [particles]"),
        c0=0.5 if c0 is None else c0, feed_rate=_num(flow, "feed_rate", f"{where} [flow]"),
        light=str(par.get("light", "light")), heavy=str(par.get("heavy", "heavy")),
        deposit=deposit, video=video,
        extra={k: v for k, v in data.items() if k not in ("camera", "particles", "flow", "deposit", "video", "name")})
