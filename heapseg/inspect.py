"""``heapseg inspect``: every input of an experiment drawn with the TOML's geometry, in seconds.

Before a long ``heapseg run``, see whether the numbers typed into the experiment
file are right::

    heapseg inspect experiment.toml --out inspect/

writes into ``inspect/``

* ``deposit.png``: the still with the free-surface line (upstream end U), the box,
  its bins, each bin filled with its calibrated c_l, and the surface the imaging
  step detects (dashed) with its repose angle;
* ``heavy_ref.png``, ``light_ref.png``: the same box on each reference;
* ``video_first.png``, ``video_last.png``: the first and last frames of
  ``[video] frames``: the surface line as the tracker follows it (the TOML's line
  at the first frame, raised by the rise of the beads' top envelope at the
  last), the tracked band, the detections of a few frames coloured by species
  (opacity: the label's confidence), their displacement vectors over those
  frames, and the free surface detected from the beads with its repose angle;
* ``inspect.html``: one self-contained page with all of them (base64), the TOML's
  values beside each picture, and every problem found;
* ``geometry.html``: the click-to-measure page (:mod:`heapseg.geometry_page`).

Validation comes first: the checks of ``heapseg run`` (:func:`heapseg.experiment.load_experiment`);
its message is drawn on the picture it concerns.  Then the checks only pictures
allow: a surface line that lies in the beads or in the air (compared with the
detected surface), a box outside the image, a deposit the calibration refuses.
Only a few frames are tracked (``frames``, default 4, at each end).
"""

from __future__ import annotations

import base64
import html
import math
import re
import time
import tomllib
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from heapseg.errors import InputError

__all__ = ["Problem", "InspectResult", "inspect_experiment", "preview_deposit", "preview_video", "surface_offset_px"]

#: a surface line further than this many bead diameters from the detected one is flagged
SURFACE_TOL_D = 2.0
#: detections of this many frames at each end of the video
N_FRAMES = 4
#: references cropped to this fraction of each side to train the preview's species classifier
REF_CROP = 0.5

PICTURES = {
    "deposit": "Deposit still",
    "heavy_ref": "Heavy reference",
    "light_ref": "Light reference",
    "video_first": "Video, first frames",
    "video_last": "Video, last frames",
}


@dataclass
class Problem:
    """Something wrong with the experiment, and where it shows."""

    picture: str                    # a key of PICTURES, or "experiment"
    message: str
    points: list | None = None      # [[x, y], ...] image pixels, drawn in red
    source: str = "inspect"         # "load_experiment" (the run's own validation) or "inspect"
    severity: str = "error"         # "error" or "warning"


@dataclass
class InspectResult:
    out: Path
    pictures: dict = field(default_factory=dict)     # key -> Path of the PNG
    problems: list = field(default_factory=list)
    values: dict = field(default_factory=dict)       # key -> {TOML key: value} shown beside the picture
    facts: dict = field(default_factory=dict)        # key -> {measured: value}
    html: Path | None = None
    geometry_html: Path | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not any(p.severity == "error" for p in self.problems)


# --- geometry helpers ---------------------------------------------------------------------

def surface_offset_px(given, detected) -> float:
    """Mean distance (pixels, along the detected surface's normal; > 0: ``given`` lies below, in the
    beads) of the ``given`` line from the ``detected`` one over their common columns."""
    from heapseg.geometry import Surface

    g = given if isinstance(given, Surface) else Surface.from_points(given)
    d = detected
    xa, xb = max(g.x0, d.x0), min(g.x1, d.x1)
    if xb <= xa:
        xa, xb = g.x0, g.x1
    x = np.linspace(xa, xb, 50)
    return float(np.mean(g.y_at(x) - d.y_at(x)) * math.cos(d.alpha))


def _line(v):
    if isinstance(v, (list, tuple)):
        try:
            flat = [float(a) for q in v for a in (q if isinstance(q, (list, tuple)) else [q])]
        except (TypeError, ValueError):
            return None
        return tuple(flat) if len(flat) == 4 and all(math.isfinite(a) for a in flat) else None
    return None


def _num(v):
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


@dataclass(frozen=True)
class _Dep:   # a lenient DepositSetup (what the raw TOML says, even when load_experiment refuses it)
    image: Path | None
    heavy_ref: Path | None
    light_ref: Path | None
    surface: tuple | str | None
    below: float | None
    height: float | None
    box: tuple | None
    columns: tuple | None
    bins: int


@dataclass(frozen=True)
class _Vid:
    path: Path | None
    diameter_px: float | None
    surface: tuple | str
    frames: str | None


def _lenient(raw: dict, base: Path):
    def p(t, k):
        v = t.get(k)
        return base / v if isinstance(v, str) and v.strip() else None

    dep = vid = None
    if isinstance(raw.get("deposit"), dict):
        d = raw["deposit"]
        box = d.get("box")
        try:
            box = tuple(tuple(float(a) for a in q) for q in box) if box is not None else None
            box = box if box is not None and len(box) == 4 and all(len(q) == 2 for q in box) else None
        except (TypeError, ValueError):
            box = None
        bins = d.get("bins", 20)
        cols = _line(list(d["columns"]) + [0, 0]) if isinstance(d.get("columns"), list) and len(d["columns"]) == 2 \
            else None
        dep = _Dep(p(d, "image"), p(d, "heavy_ref"), p(d, "light_ref"),
                   "auto" if d.get("surface") == "auto" else _line(d.get("surface")), _num(d.get("below")),
                   _num(d.get("height")), box, None if cols is None else cols[:2],
                   bins if isinstance(bins, int) and not isinstance(bins, bool) and bins > 0 else 20)
    if isinstance(raw.get("video"), dict):
        v = raw["video"]
        s = v.get("surface", "auto")
        vid = _Vid(p(v, "path"), _num(v.get("diameter_px")), "auto" if s == "auto" else (_line(s) or "auto"),
                   v.get("frames") if isinstance(v.get("frames"), str) else None)
    return dep, vid


def _where(message: str, dep, vid) -> tuple[str, list | None]:
    """Which picture a load_experiment message concerns, and the geometry to mark."""
    pts = None
    m = re.search(r"point \((-?[\d.e+-]+), (-?[\d.e+-]+)\)", message)
    if m:
        pts = [[float(m.group(1)), float(m.group(2))]]
    if "[video]" in message:
        if pts is None and vid is not None and isinstance(vid.surface, tuple) and "surface" in message:
            s = vid.surface
            pts = [[s[0], s[1]], [s[2], s[3]]]
        return "video_first", pts
    if "[deposit]" in message:
        if pts is None and dep is not None:
            if "box" in message and dep.box is not None:
                pts = [list(q) for q in dep.box] + [list(dep.box[0])]
            elif isinstance(dep.surface, tuple):
                s = dep.surface
                pts = [[s[0], s[1]], [s[2], s[3]]]
        for k in ("heavy_ref", "light_ref"):
            if f"[deposit] {k}" in message:
                return k, pts
        return "deposit", pts
    return "experiment", pts


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(a) for a in v) + "]"
    return str(v)


# --- the steps -------------------------------------------------------------------------------

def _deposit(res: InspectResult, exp, dep, dpx, out: Path):
    from heapseg import imaging, plot

    grey = imaging.read_grey(dep.image, "[deposit] image", progress=False)
    img = grey.normalised
    h, w = img.shape[:2]
    probs = []
    box = plot.box_of(dep)
    if box is not None:
        out_pts = [list(map(float, q)) for q in box if not (-0.5 <= q[0] <= w - 0.5 and -0.5 <= q[1] <= h - 0.5)]
        if out_pts and not any(p.picture == "deposit" for p in res.problems):
            probs.append(Problem("deposit", f"[deposit] the box's corner ({out_pts[0][0]:g}, {out_pts[0][1]:g}) lies "
                                 f"outside the {w}x{h} px image: check surface, below and height (or box)",
                                 points=out_pts))
    # the surface the imaging step detects, and the given line against it
    detected = alpha = None
    try:
        detected, alpha = imaging.detect_free_surface(grey)
        res.facts["deposit"] = {"detected surface": _fmt([detected.x0, detected.y0, detected.x1, detected.y1]),
                                "detected repose angle": f"{alpha:.1f}°"}
    except InputError as exc:
        probs.append(Problem("deposit", f"free surface not detected in the still ({exc})", severity="warning"))
    if detected is not None and dep.surface == "auto" and dep.box is None:   # the box below the detected surface
        dep = replace(dep, surface=(detected.x0, detected.y0, detected.x1, detected.y1))
        box = plot.box_of(dep)
    elif detected is not None and isinstance(dep.surface, tuple):
        try:
            off = surface_offset_px(dep.surface, detected)
        except InputError:
            off = None
        tol = SURFACE_TOL_D * dpx
        if off is not None and abs(off) > tol:
            s = dep.surface
            where = "below the beads' top (inside the bed)" if off > 0 else "above the beads (in the air)"
            probs.append(Problem("deposit", f"[deposit] surface lies {abs(off):.0f} px ({abs(off) / dpx:.1f} bead "
                                 f"diameters) {where} of the free surface detected in the still "
                                 f"({_fmt([detected.x0, detected.y0, detected.x1, detected.y1])})",
                                 points=[[s[0], s[1]], [s[2], s[3]]]))
        if off is not None:
            res.facts["deposit"]["surface line vs detected"] = f"{off:+.1f} px (+: below)"
    # the measurement itself (as heapseg run makes it)
    profile = None
    if box is not None and dep.heavy_ref is not None and dep.light_ref is not None and not probs:
        kw = {"box": [list(q) for q in dep.box]} if dep.box is not None else {
            "surface": list(dep.surface), "below": dep.below, "height": dep.height,
            "columns": list(dep.columns) if dep.columns is not None else None}
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                r = imaging.measure_deposit(grey, dep.heavy_ref, dep.light_ref, bins=dep.bins,
                                            px_size=getattr(exp, "px_size", None), **kw)
            profile = r.profile
            res.facts.setdefault("deposit", {})["mean c_l"] = f"{float(np.mean(profile['c_light'])):.3f}"
            for wmsg in caught:
                probs.append(Problem("deposit", str(wmsg.message), severity="warning"))
        except InputError as exc:
            probs.append(Problem("deposit", f"the deposit measurement refuses this box: {exc}",
                                 points=[list(q) for q in box] + [list(box[0])]))
    res.problems += probs
    ax = plot.geometry(img, dep, profile=profile)
    if detected is not None:
        plot.surface_line(ax, detected, colour="#00ffff", label="surface detected in the still", ls="--", lw=1.2,
                          ends=False)
        plot._legend(ax)
    _save(res, "deposit", ax, out)
    for key in ("heavy_ref", "light_ref"):
        path = getattr(dep, key)
        if path is None or not Path(path).is_file():
            continue
        rimg = imaging.read_grey(path, f"[deposit] {key}", progress=False).normalised
        if rimg.shape[:2] != (h, w):
            res.problems.append(Problem(key, f"[deposit] {key} is {rimg.shape[1]}x{rimg.shape[0]} px, the still "
                                        f"{w}x{h} px: per-column calibration needs the same framing"))
        _save(res, key, plot.geometry(rimg, dep), out)
    return img


def _track_few(frames, d, surface, params, refs):
    from heapseg import ptv

    try:
        return ptv.track_frames(np.stack(frames), d, surface=surface, params=params, heavy_ref=refs[0],
                                light_ref=refs[1], progress=False), None
    except InputError as exc:
        return None, str(exc)


def _video(res: InspectResult, vid, refs, out: Path, n_frames: int, *, polarity: str = "auto",
           background=None, roi=None):
    """The first and last frames' overlays of ``vid`` (a VideoSetup-like: path, diameter_px,
    surface, frames) into ``out``; ``polarity``, ``background`` (a path or None) and ``roi`` as
    ``heap-ptv track`` takes them.  Returns the first frame."""
    from heapseg import plot, ptv
    from heapseg.geometry import Surface

    d = float(vid.diameter_px)
    v = ptv.open_video(vid.path, vid.frames)
    idx = list(v.indices)
    if len(idx) < 3:
        raise InputError(f"[video] frames: {len(idx)} frames selected, at least 3 are needed")
    k = max(3, min(int(n_frames), len(idx) // 2 if len(idx) >= 6 else len(idx)))
    first_idx, last_idx = idx[:k], idx[-k:]
    frames = dict(v.frames(sorted(set(first_idx) | set(last_idx))))
    first = [frames[i] for i in first_idx if i in frames]
    last = [frames[i] for i in last_idx if i in frames]
    shape = first[0].shape[:2]
    polarity = str(polarity or "auto")
    bg = None if not background else str(background)
    roi = None if roi is None else tuple(tuple(map(float, q)) for q in roi)
    if polarity == "auto":  # the locator heapseg run will choose (heapseg.ptv.resolve_polarity)
        chosen, _ = ptv.resolve_polarity(ptv.TrackParams(d, polarity="auto", workers=0, roi=roi), v, *refs)
        res.facts.setdefault("video_first", {})["locator (polarity auto)"] = chosen.polarity
        polarity = chosen.polarity
    params = ptv.TrackParams(d, polarity=str(polarity), workers=0, min_length=2, background=bg, roi=roi)
    loc = ptv.LocateParams(d, polarity=str(polarity) if polarity != "any" else "any")
    from_positions = ptv.surface_from_positions

    def detect(fs):
        xy = [ptv.locate_frame(f, loc)[["x", "y"]].to_numpy() for f in fs]
        try:
            return from_positions(xy, shape, d)
        except InputError:
            return None

    det0, det1 = detect(first), detect(last)
    facts = res.facts.setdefault("video_first", {})
    if det0 is not None:
        facts["detected surface"] = _fmt([det0.x0, det0.y0, det0.x1, det0.y1])
        facts["detected repose angle"] = f"{det0.alpha_deg:.1f}°"
    given = vid.surface if isinstance(vid.surface, tuple) else None
    surf0 = Surface.from_points(given) if given else det0
    if given and det0 is not None:
        off = surface_offset_px(given, det0)
        facts["surface line vs detected"] = f"{off:+.1f} px (+: below)"
        if abs(off) > SURFACE_TOL_D * d:
            where = "below the beads' top (inside the heap)" if off > 0 else "above the beads (in the air)"
            res.problems.append(Problem("video_first", f"[video] surface lies {abs(off):.0f} px ({abs(off) / d:.1f} "
                                        f"bead diameters) {where} of the free surface detected from the beads "
                                        f"({_fmt([det0.x0, det0.y0, det0.x1, det0.y1])})",
                                        points=[[given[0], given[1]], [given[2], given[3]]]))
    # the surface at the last frames as the tracker follows it: the first-frame line raised by the
    # rise of the top envelope (detected at both ends)
    surf1, rise = surf0, 0.0
    if surf0 is not None and det0 is not None and det1 is not None:
        rise = -surface_offset_px(det1, det0)          # > 0: risen
        # moved vertically, as the tracker moves it (its points keep their columns in the frame)
        surf1 = surf0.shifted(-rise / math.cos(surf0.alpha))
    res.facts.setdefault("video_last", {})["surface rise since the first frames"] = f"{rise:.1f} px"
    if det1 is not None:
        res.facts["video_last"]["detected repose angle"] = f"{det1.alpha_deg:.1f}°"
    for key, fs, ids, surf, det in (("video_first", first, first_idx, surf0, det0),
                                    ("video_last", last, last_idx, surf1, det1)):
        tracks, err = (None, None)
        if surf is not None:
            tracks, err = _track_few(fs, d, [surf.x0, surf.y0, surf.x1, surf.y1], params, refs)
        if err:
            res.problems.append(Problem(key, f"tracking {len(fs)} frames failed: {err}"))
        if tracks is not None and len(tracks):
            tracks = tracks.assign(frame=np.asarray(ids)[tracks["frame"].to_numpy(int)])
            fk = res.facts.setdefault(key, {})
            fk["detections (first frame)"] = int((tracks["frame"] == ids[0]).sum())
            if "species" in tracks:
                vc = tracks[tracks["frame"] == ids[0]]["species"].value_counts().to_dict()
                fk["by species"] = ", ".join(f"{s}: {n}" for s, n in vc.items())
            if "species_conf" in tracks:
                fk["mean species confidence"] = f"{float(tracks['species_conf'].mean()):.2f}"
        show = fs[0] if key == "video_first" else fs[-1]
        ax = plot.detections(show, tracks, frame_no=ids[0] if key == "video_first" else ids[-1], magnify=3.0)
        label = "surface (TOML, first frame)" if key == "video_first" else f"surface as tracked (risen {rise:.1f} px)"
        if surf is not None:
            plot.surface_line(ax, surf, label=label)
            plot.band(ax, surf, d, params.depth, params.above)
        if det is not None:
            plot.surface_line(ax, det, colour="#00ffff", label="surface detected from the beads", ls="--", lw=1.2,
                              ends=False)
        plot._legend(ax)
        _save(res, key, ax, out)
    return first[0]


def _save(res: InspectResult, key: str, ax, out: Path):
    from heapseg import plot

    plot.issues(ax, [p for p in res.problems if p.picture == key])
    path = out / f"{key}.png"
    ax.figure.savefig(path, dpi=ax.figure.dpi, pil_kwargs={"compress_level": 1})   # (fast: seconds matter)
    res.pictures[key] = path


def inspect_experiment(path, out, *, n_frames: int = N_FRAMES, geometry_page: bool = True) -> InspectResult:
    """Draw every input of the experiment ``path`` with its geometry into folder ``out``.

    Returns an :class:`InspectResult` (pictures, problems, values); raises
    :class:`InputError` only when nothing can be drawn (no readable TOML).
    """
    from heapseg.experiment import load_experiment

    t0 = time.perf_counter()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"experiment file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a valid TOML file ({exc})") from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = InspectResult(out=out)
    dep, vid = _lenient(raw, path.parent)
    exp = None
    try:
        exp = load_experiment(path)
        dep = exp.deposit or dep
        vid = exp.video or vid
    except InputError as exc:
        msg = str(exc).removeprefix(f"{path}: ")
        pic, pts = _where(msg, dep, vid)
        res.problems.append(Problem(pic, msg, points=pts, source="load_experiment"))
    for key, sec in (("deposit", "deposit"), ("heavy_ref", "deposit"), ("light_ref", "deposit"),
                     ("video_first", "video"), ("video_last", "video")):
        t = raw.get(sec) if isinstance(raw.get(sec), dict) else {}
        keys = {"deposit": ("image", "surface", "below", "height", "box", "columns", "bins"),
                "heavy_ref": ("heavy_ref", "light_ref"), "light_ref": ("heavy_ref", "light_ref"),
                "video_first": ("path", "diameter_px", "surface", "frames", "polarity", "background"),
                "video_last": ("path", "frames")}[key]
        res.values[key] = {f"[{sec}] {k}": _fmt(t[k]) for k in keys if k in t}
    cam, par = raw.get("camera", {}), raw.get("particles", {})
    dpx = (vid.diameter_px if vid is not None and vid.diameter_px else None) or (
        _num(par.get("diameter")) / _num(cam.get("px_size"))
        if _num(par.get("diameter")) and _num(cam.get("px_size")) else 10.0)
    still = frame0 = None
    if dep is not None and dep.image is not None and dep.image.is_file():
        try:
            still = _deposit(res, exp, dep, float(dpx), out)
        except InputError as exc:
            res.problems.append(Problem("deposit", str(exc)))
    if vid is not None and vid.path is not None and vid.path.exists() and vid.diameter_px:
        refs = _crop_refs(raw.get("video", {}), dep, path.parent)
        try:
            rv = raw.get("video", {})
            frame0 = _video(res, vid, refs, out, n_frames, polarity=rv.get("polarity") or "auto",
                            background=path.parent / rv["background"] if rv.get("background") else None,
                            roi=getattr(vid, "roi", None))
        except InputError as exc:
            res.problems.append(Problem("video_first", str(exc)))
    if geometry_page and (still is not None or frame0 is not None):
        from heapseg.geometry_page import write_geometry_page

        images = []
        if still is not None:
            images.append(("deposit", "deposit still", still))
        if frame0 is not None:
            images.append(("video", "video, first frame", frame0))
        res.geometry_html = write_geometry_page(out / "geometry.html", images, initial=_initial(dep, vid))
    res.seconds = time.perf_counter() - t0
    res.html = _write_html(res, raw.get("name", path.stem), path)
    return res


def preview_deposit(image, heavy_ref, light_ref, out, *, surface=None, below=None, height=None, box=None,
                    columns=None, bins: int = 20, px_size=None, diameter_px: float = 10.0) -> InspectResult:
    """``heap-imaging preview``: inspect's deposit overlays from plain arguments, into folder ``out``.

    Parameters are those of ``heap-imaging profile`` (:func:`heapseg.imaging.measure_deposit`):
    ``surface`` (four numbers, upstream point first, or ``"auto"``) with ``below`` and ``height``,
    or ``box`` (four corners UT, DT, DB, UB); ``diameter_px`` only sets the tolerance of the
    surface check (:data:`SURFACE_TOL_D` diameters).  Writes ``deposit.png``, ``heavy_ref.png``,
    ``light_ref.png`` and ``preview.html``; returns their :class:`InspectResult`.
    """
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = InspectResult(out=out)
    corners = None if box is None else tuple(tuple(map(float, q)) for q in np.reshape(np.asarray(box, float), (4, 2)))
    surf = surface if surface is None or surface == "auto" else tuple(map(float, np.ravel(surface)))
    dep = _Dep(Path(image), Path(heavy_ref), Path(light_ref), surf, below, height, corners,
               None if columns is None else tuple(map(float, columns)), int(bins))
    res.values["deposit"] = {k: _fmt(v) for k, v in (("--surface", surf), ("--below", below), ("--height", height),
                                                   ("--box", corners), ("--columns", columns), ("--bins", bins))
                             if v is not None}
    for k in ("image", "heavy_ref", "light_ref"):
        if not getattr(dep, k).is_file() and not getattr(dep, k).is_dir():
            raise InputError(f"{k.replace('_', '-') if k != 'image' else 'STILL'} not found: {getattr(dep, k)}")
    _deposit(res, _PxSize(px_size), dep, float(diameter_px), out)
    res.seconds = time.perf_counter() - t0
    res.html = _write_html(res, Path(image).name, image, "preview.html")
    return res


def preview_video(video, diameter_px: float, out, *, surface="auto", roi=None, polarity: str = "auto",
                  frames: str | None = None, background=None, heavy_ref=None, light_ref=None,
                  n_frames: int = N_FRAMES) -> InspectResult:
    """``heap-ptv preview``: inspect's video overlays from plain arguments, into folder ``out``.

    Parameters are those of ``heap-ptv track`` (:func:`heapseg.ptv.track`): ``surface`` four
    numbers (upstream point first) or ``"auto"``, ``roi`` polygon vertices, ``frames`` ``"A:B"``.
    Only ``n_frames`` frames at each end are tracked.  Writes ``video_first.png``,
    ``video_last.png`` and ``preview.html``; returns their :class:`InspectResult`.
    """
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = InspectResult(out=out)
    if not Path(video).exists():
        raise InputError(f"VIDEO not found: {video}")
    surf = "auto" if surface is None or surface == "auto" else tuple(map(float, np.ravel(surface)))
    vid = _Vid(Path(video), float(diameter_px), surf, frames)
    res.values["video_first"] = {k: _fmt(v) for k, v in (
        ("--diameter-px", float(diameter_px)), ("--surface", surf), ("--frames", frames), ("--polarity", polarity),
        ("--roi", None if roi is None else [c for q in roi for c in q]), ("--background", background)) if v is not None}
    refs = (None, None)
    if heavy_ref is not None and light_ref is not None:
        refs = _crop_refs({"heavy_ref": str(heavy_ref), "light_ref": str(light_ref)}, None, Path("."))
    _video(res, vid, refs, out, n_frames, polarity=polarity, background=background, roi=roi)
    res.seconds = time.perf_counter() - t0
    res.html = _write_html(res, Path(video).name, video, "preview.html")
    return res


@dataclass(frozen=True)
class _PxSize:            # what _deposit reads of an Experiment
    px_size: float | None


def _initial(dep, vid) -> dict:
    """The TOML's geometry, where the geometry page starts."""
    ini = {}
    if dep is not None:
        if isinstance(dep.surface, tuple):
            ini["deposit_surface"] = list(dep.surface)
            for k in ("below", "height"):
                if getattr(dep, k) is not None:
                    ini[k] = getattr(dep, k)
        elif dep.box is not None:           # a box only: its top edge, below 0
            ini["deposit_surface"] = [*dep.box[0], *dep.box[1]]
            ini["below"] = 0.0
            ini["height"] = float(dep.box[3][1] - dep.box[0][1])
    if vid is not None:
        if isinstance(vid.surface, tuple):
            ini["video_surface"] = list(vid.surface)
        if vid.diameter_px:
            ini["diameter_px"] = vid.diameter_px
    return ini


def _crop_refs(raw_video: dict, dep, base: Path):
    """Central crops of the species references (the preview's classifier trains in a second, not three)."""
    hr, lr = raw_video.get("heavy_ref"), raw_video.get("light_ref")
    paths = (base / hr, base / lr) if hr and lr else ((dep.heavy_ref, dep.light_ref) if dep is not None else
                                                     (None, None))
    if paths[0] is None or not Path(paths[0]).is_file() or not Path(paths[1]).is_file():
        return None, None
    import cv2

    crops = []
    for p in paths:
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if Path(p).is_file() else None
        if a is None:                  # a video or stack of the pure bed: given as it is
            crops.append(p)
            continue
        h, w = a.shape[:2]
        dh, dw = int(h * (1 - REF_CROP) / 2), int(w * (1 - REF_CROP) / 2)
        crops.append(np.ascontiguousarray(a[dh:h - dh, dw:w - dw]))
    return crops[0], crops[1]


def _b64(path: Path) -> str:
    return base64.b64encode(Path(path).read_bytes()).decode()


def _write_html(res: InspectResult, name, source, filename: str = "inspect.html") -> Path:
    e = html.escape
    head = ("<!doctype html><html><head><meta charset='utf-8'><title>inspect: " + e(str(name)) + "</title><style>"
            "body{font-family:sans-serif;margin:1em;max-width:1600px}section{margin-bottom:2em}"
            ".row{display:flex;gap:1em;align-items:flex-start}.row img{max-width:70%;border:1px solid #999}"
            "table{border-collapse:collapse;font-size:90%}td{border:1px solid #ccc;padding:2px 6px;"
            "font-family:monospace}li.error{color:#c00}li.warning{color:#a60}.ok{color:#070}</style></head><body>")
    h = [head, f"<h1>inspect: {e(str(name))}</h1><p>{e(str(source))} &mdash; {res.seconds:.1f} s</p>"]
    general = [p for p in res.problems if p.picture not in res.pictures]
    if res.ok and not res.problems:
        h.append("<p class='ok'>Validation: no problem found (the checks of <code>heapseg run</code> and the "
                 "pictures' own).</p>")
    else:
        n_err = sum(p.severity == "error" for p in res.problems)
        h.append(f"<p id='summary'>{n_err} problem(s), {len(res.problems) - n_err} warning(s).</p>")
    if general:
        h.append("<ul>" + "".join(f"<li class='{p.severity}'>{e(p.message)}</li>" for p in general) + "</ul>")
    if res.geometry_html is not None:
        h.append(f"<p>Click the geometry instead of typing it: <a href='{e(res.geometry_html.name)}'>"
                 f"{e(res.geometry_html.name)}</a></p>")
    for key, title in PICTURES.items():
        if key not in res.pictures:
            continue
        rows = "".join(f"<tr><td>{e(k)}</td><td>{e(str(v))}</td></tr>" for k, v in res.values.get(key, {}).items())
        rows += "".join(f"<tr><td><i>{e(k)}</i></td><td>{e(str(v))}</td></tr>"
                        for k, v in res.facts.get(key, {}).items())
        probs = [p for p in res.problems if p.picture == key]
        plist = ("<ul class='problems'>" + "".join(
            f"<li class='{p.severity}' data-source='{e(p.source)}'>{e(p.message)}</li>" for p in probs) + "</ul>"
                 if probs else "")
        h.append(f"<section id='{key}'><h2>{e(title)}</h2>{plist}<div class='row'><img alt='{e(title)}' "
                 f"src='data:image/png;base64,{_b64(res.pictures[key])}'><table>{rows}</table></div></section>")
    h.append("</body></html>")
    p = res.out / filename
    p.write_text("".join(h))
    return p


def measured_on_figure(exp, out) -> Path | None:
    """``OUT/measured_on.png`` for the run's report (:func:`measured_on`); None when the run has
    neither a deposit nor tracks."""
    fig = measured_on(exp, out)
    if fig is None:
        return None
    path = Path(out) / "measured_on.png"
    fig.savefig(path, dpi=fig.dpi)
    return path


def _inlet_geometry(exp, out: Path, tracks_attrs: dict):
    """The first-frame surface and the flowing layer's depth (px) the run used: ``ptv/kinematics.json``
    (its surface, delta in its units), else the TOML's ``[video] surface`` and the tracked band's depth."""
    import json

    from heapseg import ptv

    kin = {}
    kp = out / "ptv" / "kinematics.json"
    if kp.is_file():
        try:
            kin = json.loads(kp.read_text())
        except ValueError:
            kin = {}
    kin = kin or tracks_attrs.get("heapseg", {}) or {}
    d_px = _num(kin.get("diameter_px")) or _num(getattr(exp.video, "diameter_px", None)) or 10.0
    surf = kin.get("surface")
    if surf is None and isinstance(getattr(exp.video, "surface", None), (list, tuple)):
        surf = exp.video.surface
    delta, d_u = _num(kin.get("delta")), _num(kin.get("diameter"))
    depth = delta / d_u * d_px if delta and d_u else ptv.TrackParams(d_px).depth * d_px
    return surf, depth


def measured_on(exp, out, fig=None):
    """The figure of ``OUT/measured_on.png``: the deposit box the run used on the still (from
    ``deposit/deposit.json``) and the tracks of a few frames on the first tracked frame (from
    ``ptv/tracks.parquet``) with the inlet region of the c0 check shaded (:func:`heapseg.plot.inlet_region`);
    None when the run has neither.  Returns the Figure (``fig`` or a new one)."""
    import json

    import pandas as pd
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from heapseg import imaging, plot, ptv

    out = Path(out)
    dep_json, tracks_pq = out / "deposit" / "deposit.json", out / "ptv" / "tracks.parquet"
    panels = []
    if exp.deposit is not None and dep_json.is_file():
        panels.append("deposit")
    if exp.video is not None and tracks_pq.is_file():
        panels.append("video")
    if not panels:
        return None
    if fig is None:
        fig = Figure(figsize=(8.0 * len(panels), 6.0), dpi=90)
        FigureCanvasAgg(fig)
    for k, what in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        if what == "deposit":
            info = json.loads(dep_json.read_text())
            img = imaging.read_grey(exp.deposit.image, "[deposit] image", progress=False).normalised
            setup = _Dep(None, None, None, tuple(np.ravel(info["surface"])) if info.get("surface") else None,
                         None, None, tuple(map(tuple, info["box"])), None, int(info.get("n_bins", exp.deposit.bins)))
            plot.geometry(img, setup, ax=ax)
            ax.set_title("deposit: the box measured (deposit/deposit.json)")
        else:
            frames = pd.read_parquet(tracks_pq, columns=["frame"])["frame"]
            f0 = int(frames.min())
            near = sorted(frames[frames >= f0].unique())[:4]
            tr = pd.read_parquet(tracks_pq, filters=[("frame", "in", [int(f) for f in near])])
            v = ptv.open_video(exp.video.path)
            img = next(iter(v.frames([f0])))[1]
            plot.detections(img, tr, ax=ax, frame_no=f0, magnify=3.0)
            surf, depth = _inlet_geometry(exp, out, tr.attrs)
            if surf is not None:
                plot.inlet_region(ax, surf, depth)
                plot._legend(ax)
            ax.set_title(f"video: tracks of frames {near[0]}-{near[-1]} on frame {f0} (ptv/tracks.parquet)")
    return fig
