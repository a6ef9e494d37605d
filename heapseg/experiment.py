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
    surface = [100.0, 80.0, 900.0, 371.0]   # at the first frame; or "auto", or "none" (no heap)
    polarity = "auto"       # locator: auto (default), bright, dark, both or any (clear glass)
    # roi = [0.0, 0.0, 990.0, 0.0, 990.0, 700.0, 0.0, 700.0]  # optional: polygon x0,y0,x1,y1,... px
    # link_memory = 2       # optional: frames a bead may go undetected and keep its track
    # close_gaps = 2        # optional: join tracks across up to 2 missed frames after linking
    # segregation_drift = "lag"  # optional: S_D from displacements over 3 memory times (auto: Fick)
    frames = "0:400"        # optional A:B[:S]
    # heavy_ref = "heavy_video_ref.png"   # optional pair: species references for the video
    # light_ref = "light_video_ref.png"   # (default: the deposit's heavy_ref/light_ref)

``[deposit]`` may give ``box = [[x, y] x 4]`` (upstream-top, downstream-top,
downstream-bottom, upstream-bottom) instead of ``surface``/``below``/``height``.
``[model]`` and ``[truth]`` (written by ``heap-synth experiment``) are
informational and kept in :attr:`Experiment.extra`.

Validation (:func:`load_experiment`, before any step runs; every message is in
the file's own terms, e.g. ``[camera] px_size``):

* keys and sections: an unknown one is an error that suggests the nearest
  valid name; required sections and keys present; numbers are numbers, paths
  are strings, ``surface`` is ``"auto"`` or 4 numbers, ``box`` 4 points,
  ``bins`` a positive integer, ``frames`` ``"A:B[:S]"``;
* files: the images, references and video exist;
* physics: ``density_light < density_heavy``; magnitudes in SI (densities in
  kg/m^3, lengths in m, ``feed_rate`` in m^2/s, > 0); ``[particles] diameter
  / [camera] px_size`` within a factor 1.5 of ``[video] diameter_px``; a
  surface line at least 20 px (and 3 diameters) long, rising less than 60°,
  inside the image it is drawn on; ``[video] frames`` within the video.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError, require_file
from .io import quiet_native_stderr, quiet_tifffile

__all__ = ["Experiment", "DepositSetup", "VideoSetup", "load_experiment", "SCHEMA"]

#: the keys each section may hold (``""``: top level).  Sections in INFO_SECTIONS are free-form.
SCHEMA = {
    "": ("name", "camera", "particles", "flow", "deposit", "video", "model", "truth"),
    "camera": ("px_size", "fps"),
    "particles": ("diameter", "light", "heavy", "density_light", "density_heavy", "c0", "size_spread"),
    "flow": ("feed_rate",),
    "deposit": ("image", "heavy_ref", "light_ref", "surface", "below", "height", "box", "columns", "bins"),
    "video": ("path", "diameter_px", "surface", "frames", "polarity", "background", "heavy_ref", "light_ref",
              "roi", "link_memory", "close_gaps", "segregation_drift"),
}
INFO_SECTIONS = ("model", "truth")

#: plausible SI magnitudes (outside them the value is almost surely in another unit)
DENSITY_RANGE = (100.0, 25000.0)        # kg/m^3
DIAMETER_RANGE = (1e-5, 0.05)           # m
PX_SIZE_RANGE = (1e-7, 1e-2)            # m per pixel
FEED_RATE_MAX = 0.1                     # m^2/s (the paper: 1.1e-4 .. 3.5e-3)
DIAMETER_PX_FACTOR = 1.5                # diameter/px_size vs diameter_px
MIN_SURFACE_PX = 20.0                   # shortest surface line, pixels
MIN_SURFACE_DIAMETERS = 3.0             # ... and bead diameters
MAX_SURFACE_DEG = 60.0                  # steepest surface line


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

    def box_options(self) -> dict:
        """The box keywords of :func:`heapseg.imaging.deposit_profile` / ``measure_deposit``:
        ``box`` when the file gives its corners, else ``surface, below, height, columns``."""
        if self.box is not None:
            return {"box": [list(p) for p in self.box]}
        return {"surface": self.surface, "below": self.below, "height": self.height,
                "columns": list(self.columns) if self.columns is not None else None}


@dataclass(frozen=True)
class VideoSetup:
    """The ``[video]`` section.

    ``surface`` is ``"auto"``, ``(x0, y0, x1, y1)`` or None (``"none"``: no heap, the image
    frame); ``polarity`` the locator (``"auto"`` unless given); ``roi`` the vertices
    ``((x, y), ...)`` of the polygon outside which detections are dropped (image pixels);
    ``link_memory`` the frames a bead may go undetected and keep its track, ``close_gaps``
    the most frames between two tracks that are joined after linking (None: the tracker's
    defaults); ``segregation_drift`` the segregation step's ``drift``
    (:func:`heapseg.segregation.measure_segregation`).
    """

    path: Path
    diameter_px: float
    surface: tuple | str | None = "auto"
    frames: str | None = None
    polarity: str = "auto"
    roi: tuple | None = None
    link_memory: int | None = None
    close_gaps: int | None = None
    segregation_drift: str = "auto"


@dataclass(frozen=True)
class Experiment:
    """A parsed, validated experiment description (SI units).

    Attributes
    ----------
    source : Path
        The TOML file; relative paths in it are resolved against its folder.
    name : str
        The experiment's name (``name``, default the file's stem).
    px_size, fps : float or None
        ``[camera]``: metres per pixel and frames per second.
    diameter, density_light, density_heavy : float or None
        ``[particles]``: bead diameter (m) and the two densities (kg/m^3).
    c0 : float
        Light volume fraction of the feed (``[particles] c0``).
    feed_rate : float or None
        The 2D feed rate q (m^2/s, ``[flow] feed_rate``).
    light, heavy : str
        The materials' names.
    deposit : DepositSetup or None
        ``[deposit]``: the still, the references, the surface line and the box.
    video : VideoSetup or None
        ``[video]``: the video, bead size in pixels, surface line, frames, locator.
    extra : dict
        Tables the schema does not use (kept, e.g. ``[model]`` of a synthetic experiment).
    """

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

    def model_options(self) -> dict:
        """The keywords of :func:`heapseg.model.compare` this experiment fixes: ``c0``, the
        ``[flow] feed_rate`` (q) when given, and ``density_ratio`` with ``diameter`` (S_D of
        eq. 3.4 where the measured S_D is not significant) when the densities, the diameter and
        the pixel size (SI kinematics) are known.  ``heapseg run``, ``heapseg batch`` and the
        notebook recipe all pass exactly these; the by-hand ``heap-model compare`` flags are
        ``--c0``, ``--feed-rate``, ``--density-ratio`` and ``--diameter``."""
        out = {"c0": self.c0}
        if self.density_ratio and self.diameter and self.px_size:
            out.update(density_ratio=self.density_ratio, diameter=self.diameter)
        if self.feed_rate:
            out["feed_rate"] = self.feed_rate
        return out

    def fit_options(self) -> dict:
        """The keywords of :func:`heapseg.model.fit` this experiment fixes (``c0``); the
        kinematics (measured k, delta, L) are passed beside them."""
        return {"c0": self.c0}


class _Checker:
    """Reads values out of the parsed TOML with messages naming ``[section] key``."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, text: str):
        raise InputError(f"{self.path}: {text}")

    @staticmethod
    def name(sec: str, key: str | None = None) -> str:
        if not sec:
            return key or "(top level)"
        return f"[{sec}]" if key is None else f"[{sec}] {key}"

    def keys(self, table: dict, sec: str) -> None:
        allowed = SCHEMA[sec]
        for key in table:
            if key in allowed:
                continue
            near = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
            if not sec and isinstance(table[key], dict):
                what = f"unknown section [{key}]" + (f" (did you mean [{near[0]}]?)" if near else "")
                valid = ", ".join(f"[{k}]" for k in allowed if k != "name")
            else:
                what = f"unknown key {self.name(sec, key)}" + (f" (did you mean {near[0]}?)" if near else "")
                valid = ", ".join(allowed)
            self.fail(f"{what}; valid {'sections' if what.startswith('unknown section') else 'keys'}: {valid}")

    def table(self, data: dict, sec: str, required: bool = False, why: str = "") -> dict | None:
        if sec not in data:
            if required:
                self.fail(f"missing section [{sec}]{why}")
            return None
        t = data[sec]
        if not isinstance(t, dict):
            self.fail(f"{sec} must be a section [{sec}], got {t!r}")
        self.keys(t, sec)
        return t

    def num(self, t: dict | None, sec: str, key: str, *, required=False, why="", positive=True,
            lo=None, hi=None, unit="", hint="") -> float | None:
        if t is None or key not in t:
            if required:
                self.fail(f"missing {self.name(sec, key)}{why}")
            return None
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(f"{self.name(sec, key)} must be a finite number{f' ({unit})' if unit else ''}, got {v!r}")
        v = float(v)
        if positive and v <= 0:
            self.fail(f"{self.name(sec, key)} must be > 0{f' ({unit})' if unit else ''}, got {v:g}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = (f"between {lo:g} and {hi:g}" if lo is not None and hi is not None
                   else (f"at least {lo:g}" if lo is not None else f"at most {hi:g}"))
            self.fail(f"{self.name(sec, key)} = {v:g} is not plausible: expected {rng}{f' {unit}' if unit else ''}"
                      f"{f' ({hint})' if hint else ''}")
        return v

    def string(self, t: dict, sec: str, key: str, required=False) -> str | None:
        if key not in t:
            if required:
                self.fail(f"missing {self.name(sec, key)}")
            return None
        v = t[key]
        if not isinstance(v, str) or not v.strip():
            self.fail(f"{self.name(sec, key)} must be a non-empty string, got {v!r}")
        return v

    def file(self, base: Path, t: dict, sec: str, key: str, check: bool, folder_ok: bool = False) -> Path:
        p = base / self.string(t, sec, key, required=True)
        if check:
            if not p.exists():
                self.fail(f"{self.name(sec, key)}: file not found: {p}")
            if not folder_ok and not p.is_file():
                self.fail(f"{self.name(sec, key)}: not a file: {p}")
        return p

    def surface(self, t: dict, sec: str, default=None):
        v = t.get("surface", default)
        if v is None or v == "auto":
            return v
        if v == "none" and sec == "video":  # no heap: track in the image frame
            return None
        flat = []
        if isinstance(v, list):
            try:
                flat = [a for q in v for a in (q if isinstance(q, list) else [q])]
            except TypeError:
                flat = []
        ok = len(flat) == 4 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                    and math.isfinite(a) for a in flat)
        if not ok:
            alt = ", \"none\"" if sec == "video" else ""
            self.fail(f"{self.name(sec, 'surface')} must be \"auto\"{alt} or [x0, y0, x1, y1] (pixels), got {v!r}")
        return tuple(float(a) for a in flat)

    def check_line(self, sec: str, key: str, pts, diameter_px=None, size=None) -> None:
        """A surface line (or a box's top edge): long enough, not too steep, inside the image."""
        x0, y0, x1, y1 = pts
        length = math.hypot(x1 - x0, y1 - y0)
        need = max(MIN_SURFACE_PX, MIN_SURFACE_DIAMETERS * (diameter_px or 0.0))
        if length < need:
            self.fail(f"{self.name(sec, key)} is a line {length:.3g} px long; a free surface needs at least "
                      f"{need:g} px" + (f" ({MIN_SURFACE_DIAMETERS:g} bead diameters)" if diameter_px else "")
                      + ": check the two points (x0, y0, x1, y1 in pixels)")
        if x1 <= x0:
            self.fail(f"{self.name(sec, key)}: the downstream point must lie right of the upstream one "
                      f"(x0 = {x0:g}, x1 = {x1:g}); give the upstream (feed) end first")
        ang = math.degrees(math.atan2(abs(y1 - y0), x1 - x0))
        if ang > MAX_SURFACE_DEG:
            self.fail(f"{self.name(sec, key)} rises {ang:.0f} degrees; a heap's free surface lies at its repose "
                      f"angle (below {MAX_SURFACE_DEG:g} degrees): check the points (x0, y0, x1, y1 in pixels)")
        if size is not None:
            w, h = size
            bad = [(x, y) for x, y in ((x0, y0), (x1, y1)) if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5)]
            if bad:
                self.fail(f"{self.name(sec, key)}: point ({bad[0][0]:g}, {bad[0][1]:g}) lies outside the "
                          f"{w}x{h} px image")


def _image_size(path: Path):
    """(width, height) of an image, video or folder of frames, or None if it cannot be told cheaply."""
    try:
        import cv2  # lazy: OpenCV (~0.3 s) only when the files are checked (check_files)

        if path.is_dir():
            files = sorted(f for f in path.iterdir() if f.is_file() and f.suffix.lower() in
                           (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp"))
            return _image_size(files[0]) if files else None
        suffix = path.suffix.lower()
        if suffix == ".png":
            with open(path, "rb") as f:
                head = f.read(24)
            if head.startswith(b"\x89PNG") and head[12:16] == b"IHDR":
                return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
            return None
        if suffix in (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".wmv", ".mpg", ".mpeg"):
            cap = cv2.VideoCapture(str(path))
            try:
                if not cap.isOpened():
                    return None
                w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            finally:
                cap.release()
            return (w, h) if w > 0 and h > 0 else None
        if suffix in (".tif", ".tiff", ".jpg", ".jpeg", ".bmp"):
            with quiet_native_stderr():
                a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            return None if a is None else (a.shape[1], a.shape[0])
    except (OSError, ValueError, ImportError):
        return None
    return None


def _frame_count(path: Path):
    """Frames a video, TIFF stack or folder announces, or None if it cannot be told cheaply."""
    try:
        if path.is_dir():
            return sum(1 for f in path.iterdir() if f.is_file() and f.suffix.lower() in
                       (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp"))
        suffix = path.suffix.lower()
        if suffix in (".tif", ".tiff"):
            import tifffile  # lazy: as cv2 above

            with quiet_tifffile(), tifffile.TiffFile(str(path)) as tf:
                return len(tf.pages)
        if suffix in (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".wmv", ".mpg", ".mpeg"):
            import cv2  # lazy: as in _image_size

            cap = cv2.VideoCapture(str(path))
            try:
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if cap.isOpened() else 0
            finally:
                cap.release()
            return n if n > 0 else None
    except Exception:  # noqa: BLE001 -- unreadable here: the tracking step reports it
        return None
    return None


_FRAMES = re.compile(r"^\s*(\d*)\s*:\s*(\d*)\s*(?::\s*(\d+)\s*)?$")


def load_experiment(path, check_files: bool = True) -> Experiment:
    """Read and validate an experiment TOML file; paths resolved relative to it.

    Everything is checked before any step of the chain runs (see the module
    docstring): unknown keys (with the nearest valid one), required sections
    and types, the files (``check_files``), and the physical plausibility of
    the description.

    Parameters
    ----------
    path : path-like
        The experiment TOML.
    check_files : bool
        Check that the files it names exist and are readable.

    Returns
    -------
    Experiment

    Raises
    ------
    InputError
        With a message in the file's terms (``[camera] px_size``).
    """
    path = require_file(path, "experiment file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a valid TOML file ({exc})") from None
    base = path.parent
    ck = _Checker(path)
    ck.keys(data, "")
    if "deposit" not in data and "video" not in data:
        ck.fail("needs a [deposit] or a [video] section (nothing to analyse)")
    has_video = "video" in data
    cam = ck.table(data, "camera", required=True, why=" (px_size, metres per pixel"
                   + (", and fps, frames per second)" if has_video else ")"))
    par = ck.table(data, "particles") or {}
    flow = ck.table(data, "flow") or {}
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        ck.fail(f"name must be a string, got {name!r}")

    px_size = ck.num(cam, "camera", "px_size", required=True, why=" (metres per pixel)", lo=PX_SIZE_RANGE[0],
                     hi=PX_SIZE_RANGE[1], unit="m per pixel", hint="metres, not mm or um")
    fps = ck.num(cam, "camera", "fps", required=has_video, why=" (frames per second, needed with [video])",
                 hi=1e7, unit="frames per second")
    diameter = ck.num(par, "particles", "diameter", lo=DIAMETER_RANGE[0], hi=DIAMETER_RANGE[1], unit="m",
                      hint="metres, not mm")
    rho_l = ck.num(par, "particles", "density_light", lo=DENSITY_RANGE[0], hi=DENSITY_RANGE[1], unit="kg/m^3",
                   hint="kg/m^3, not g/cm^3")
    rho_h = ck.num(par, "particles", "density_heavy", lo=DENSITY_RANGE[0], hi=DENSITY_RANGE[1], unit="kg/m^3",
                   hint="kg/m^3, not g/cm^3")
    if (rho_l is None) != (rho_h is None):
        ck.fail("give both [particles] density_light and density_heavy, or neither")
    if rho_l is not None and rho_l >= rho_h:
        ck.fail(f"[particles] density_light = {rho_l:g} must be smaller than density_heavy = {rho_h:g} kg/m^3"
                + (": light and heavy given in the wrong order?" if rho_l > rho_h else
                   " (equal densities do not segregate by density)"))
    c0 = ck.num(par, "particles", "c0", positive=False, lo=0.0, hi=1.0, unit="(light volume fraction)")
    if c0 is not None and c0 in (0.0, 1.0):
        ck.fail(f"[particles] c0 = {c0:g}: a feed of one species does not segregate (the model and its fit need "
                f"both); give the inlet light fraction strictly between 0 and 1")
    ck.num(par, "particles", "size_spread", positive=False, lo=0.0, hi=1.0)
    light = ck.string(par, "particles", "light") or "light"
    heavy = ck.string(par, "particles", "heavy") or "heavy"
    feed_rate = None
    if "feed_rate" in flow:
        v = flow["feed_rate"]
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v <= 0:
            ck.fail(f"[flow] feed_rate must be > 0 (the 2D feed rate q into the heap, m^2/s), got {v:g}")
        feed_rate = ck.num(flow, "flow", "feed_rate", hi=FEED_RATE_MAX, unit="m^2/s",
                           hint="the 2D feed rate in m^2/s, not cm^2/s")

    video = None
    if has_video:
        video = _video_section(ck, ck.table(data, "video"), base, check_files, diameter, px_size)
    deposit = None
    if "deposit" in data:
        dpx = video.diameter_px if video is not None else (diameter / px_size if diameter else None)
        deposit = _deposit_section(ck, ck.table(data, "deposit"), base, check_files, dpx)

    return Experiment(
        source=path, name=name, px_size=px_size, fps=fps, diameter=diameter, density_light=rho_l,
        density_heavy=rho_h, c0=0.5 if c0 is None else c0, feed_rate=feed_rate, light=light, heavy=heavy,
        deposit=deposit, video=video, extra={k: data[k] for k in INFO_SECTIONS if k in data})


def _video_section(ck: _Checker, v: dict, base: Path, check_files: bool, diameter, px_size) -> VideoSetup:
    """The ``[video]`` section: the file, the bead diameter in pixels, surface, frames, references."""
    vpath = ck.file(base, v, "video", "path", check_files, folder_ok=True)
    dpx = ck.num(v, "video", "diameter_px", required=True, why=" (bead diameter in pixels)", lo=2.0, hi=500.0,
                 unit="px")
    if diameter is not None:
        expect = diameter / px_size
        if not 1 / DIAMETER_PX_FACTOR <= dpx / expect <= DIAMETER_PX_FACTOR:
            ck.fail(f"[video] diameter_px = {dpx:g} but [particles] diameter / [camera] px_size = "
                    f"{diameter:g} / {px_size:g} = {expect:.3g} px: check [camera] px_size (metres per "
                    f"pixel) and [particles] diameter (metres)")
    vsurf = ck.surface(v, "video", "auto")
    if vsurf not in ("auto", None):
        ck.check_line("video", "surface", vsurf, dpx, _image_size(vpath) if check_files else None)
    frames = v.get("frames")
    if frames is not None:
        _check_frames(ck, frames, vpath, check_files)
    polarity = v.get("polarity", "auto")
    if polarity not in ("auto", "bright", "dark", "both", "any"):
        ck.fail(f"[video] polarity must be \"auto\", \"bright\", \"dark\", \"both\" or \"any\", got {polarity!r}")
    roi = _roi(ck, v.get("roi"))
    memory, gaps = _frames(ck, v, "link_memory"), _frames(ck, v, "close_gaps")
    from heapseg.segregation.estimate import DRIFTS  # (lazy: loading an experiment stays light)

    drift = v.get("segregation_drift", "auto")
    if drift not in DRIFTS:
        ck.fail(f"[video] segregation_drift must be one of {', '.join(repr(x) for x in DRIFTS)}, got {drift!r}")
    if "background" in v:
        ck.file(base, v, "video", "background", check_files)
    # species references for the video (default: the deposit's): both or neither
    if ("heavy_ref" in v) != ("light_ref" in v):
        ck.fail(f"[video] give both heavy_ref and light_ref or neither (got only "
                f"{'heavy_ref' if 'heavy_ref' in v else 'light_ref'})")
    for key in ("heavy_ref", "light_ref"):
        if key in v:
            ck.file(base, v, "video", key, check_files, folder_ok=True)
    return VideoSetup(path=vpath, diameter_px=dpx, surface=vsurf, frames=frames, polarity=polarity, roi=roi,
                      link_memory=memory, close_gaps=gaps, segregation_drift=drift)


def _frames(ck: _Checker, v: dict, key: str):
    """``[video] key``: a whole number of frames >= 0, or None when not given."""
    n = v.get(key)
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
        ck.fail(f"[video] {key} must be a whole number of frames >= 0, got {n!r}")
    return n


def _roi(ck: _Checker, v):
    """``[video] roi``: ``[x0, y0, x1, y1, ...]`` or ``[[x0, y0], ...]``, at least three vertices (px)."""
    if v is None:
        return None
    flat = []
    if isinstance(v, list):
        flat = [a for q in v for a in (q if isinstance(q, list) else [q])]
    ok = (len(flat) >= 6 and len(flat) % 2 == 0
          and all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in flat))
    if not ok:
        ck.fail(f"[video] roi must be the polygon's vertices [x0, y0, x1, y1, x2, y2, ...] (image pixels, at "
                f"least three), got {v!r}")
    return tuple((float(flat[i]), float(flat[i + 1])) for i in range(0, len(flat), 2))


def _check_frames(ck: _Checker, frames, vpath: Path, check_files: bool) -> None:
    """``[video] frames = "A:B[:S]"``: well formed and inside the video."""
    m = _FRAMES.match(frames) if isinstance(frames, str) else None
    if m is None:
        ck.fail(f"[video] frames must be a string \"A:B\" or \"A:B:S\" (frame numbers), got {frames!r}")
    a, b, st = m.group(1), m.group(2), m.group(3)
    if (b and int(b) <= int(a or 0)) or (st is not None and int(st) == 0):
        ck.fail(f"[video] frames = {frames!r}: need A < B and a step S > 0")
    n = _frame_count(vpath) if check_files else None
    if n is not None and (int(a or 0) >= n or (b and int(b) > n)):
        ck.fail(f"[video] frames = {frames!r} reaches past the end of {vpath.name}, which has {n} frames "
                f"(0-{n - 1}): use an end of at most {n}")


def _deposit_section(ck: _Checker, d: dict, base: Path, check_files: bool, dpx) -> DepositSetup:
    """The ``[deposit]`` section: the three images and the box (corners, or surface, below and height)."""
    files = {k: ck.file(base, d, "deposit", k, check_files) for k in ("image", "heavy_ref", "light_ref")}
    size = _image_size(files["image"]) if check_files else None
    box = d.get("box")
    surface = ck.surface(d, "deposit")
    if box is not None:
        box = _check_box(ck, box, dpx, size)
    elif surface is None:
        ck.fail("[deposit] needs either box or surface (with below and height)")
    below = ck.num(d, "deposit", "below", required=box is None, why=" (pixels, vertical, surface to the "
                   "box's top edge)", positive=False, lo=0.0, unit="px")
    height = ck.num(d, "deposit", "height", required=box is None, why=" (pixels, vertical box height)",
                    unit="px")
    if box is None and surface != "auto":
        ck.check_line("deposit", "surface", surface, dpx, size)
        if size is not None and max(surface[1], surface[3]) + below + height > size[1] - 0.5:
            ck.fail(f"[deposit] surface, below = {below:g} and height = {height:g} put the box's bottom at "
                    f"y = {max(surface[1], surface[3]) + below + height:g} px, below the {size[1]} px high image")
    columns = d.get("columns")
    if columns is not None:
        if not (isinstance(columns, list) and len(columns) == 2 and all(
                isinstance(a, (int, float)) and not isinstance(a, bool) for a in columns)
                and columns[1] > columns[0]):
            ck.fail(f"[deposit] columns must be [xa, xb] with xa < xb (pixels), got {columns!r}")
        columns = tuple(float(a) for a in columns)
    bins = d.get("bins", 20)
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        ck.fail(f"[deposit] bins must be a positive integer, got {bins!r}")
    return DepositSetup(image=files["image"], heavy_ref=files["heavy_ref"], light_ref=files["light_ref"],
                        surface=surface, below=below, height=height, box=box, columns=columns, bins=bins)


def _check_box(ck: _Checker, box, dpx, size) -> tuple:
    """``[deposit] box``: four finite points, top edge inside the image, bottom below the top."""
    okb = (isinstance(box, list) and len(box) == 4 and all(
        isinstance(q, list) and len(q) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                    and math.isfinite(a) for a in q) for q in box))
    if not okb:
        ck.fail(f"[deposit] box must be 4 points [[x, y], ...] (upstream-top, downstream-top, "
                f"downstream-bottom, upstream-bottom; pixels), got {box!r}")
    box = tuple(tuple(float(a) for a in q) for q in box)
    ck.check_line("deposit", "box (its top edge)", (*box[0], *box[1]), dpx, size)
    if box[3][1] <= box[0][1] or box[2][1] <= box[1][1]:
        ck.fail("[deposit] box: the bottom corners (3rd and 4th points) must lie below the top ones")
    return box
