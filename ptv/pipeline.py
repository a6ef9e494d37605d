"""``ptv.track`` (video -> tracks + kinematics folder) and ``ptv.kinematics`` (tracks -> kinematics).

Streaming: a thread of the main process decodes the video once, sequentially, into a
small ring of shared frames; two worker processes band-pass and locate them (in strips
of a band around the current surface, :mod:`ptv.stream`); the main process follows
the surface, labels species and links frame by frame (:class:`ptv.link.StreamLinker`),
appending stub-filtered rows to a temporary file as they come.  At most the ring's
frames are in flight, so memory does not grow with the number of frames.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from heapseg.errors import InputError, check_positive
from heapseg.geometry import Surface
from heapseg.io import output_dir, write_json

from .fields import Bins, FieldAccumulator, kinematics_from
from .frames import open_video
from .link import LinkParams, StreamLinker
from .locate import LocateParams, band_strips, label_species, learn_species, locate_array
from .stream import locate_stream
from .tracks_csv import CsvWriter
from .surface import check_surface_in_frame, detect_surface, fit_rise, slide_rate, surface_offset, to_rising_frame

__all__ = ["TrackParams", "track", "kinematics", "track_video", "load_tracks"]


@dataclass(frozen=True)
class TrackParams:
    """Settings of :func:`track` (lengths in pixels unless stated).

    Parameters
    ----------
    diameter_px : float
        Particle diameter, pixels.
    depth : float
        Depth of the analysed band below the surface, diameters.
    above : float
        Height of the band above the surface, diameters.
    workers : int
        Locating processes (0: locate in the main process).
    polarity : str
        ``"bright"``, ``"dark"`` or ``"both"`` (see :class:`ptv.locate.LocateParams`).
    search_range : float, optional
        Linking search radius around the prediction, pixels (default 0.35 d).
    min_length : int
        Stub filter, detections.
    background : path, optional
        Static background image subtracted from every frame before locating.
    """

    diameter_px: float
    depth: float = 14.0
    above: float = 2.0
    workers: int = 2
    polarity: str = "bright"
    search_range: float | None = None
    min_length: int = 3
    predict: bool = True
    background: str | None = None


#: frames between the surface estimate and the frame whose band it places (ptv.stream's lag)
LAG = 16


def _load_background(path, shape):
    """A static background image (e.g. the empty cell), grey, the frames' shape."""
    if path is None:
        return None
    from .frames import to_grey

    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"--background: cannot read image {path}")
    img = to_grey(img).astype(np.float32)
    if img.shape != tuple(shape):
        raise InputError(f"--background: image is {img.shape[1]}x{img.shape[0]}, frames are {shape[1]}x{shape[0]}")
    return img


def _strips_for(surface: Surface, shape, d, depth, above, n: int = 4):
    """Column strips (:func:`ptv.locate.band_strips`) of the band ``-depth d <= zs <= above d``.

    A tilted band's bounding box is most of the frame; ``n`` strips, each cropped to
    its own rows with a margin of 2 d, cover a third less area and half the beads
    (the static bed below the band is left out)."""
    st = band_strips(surface, shape, -depth * d, above * d, -above * d, surface.length + above * d, n, 2 * d)
    if not st:
        raise InputError("the band around the surface lies outside the frame")
    return st


def track_video(video, p: TrackParams, surface: Surface | str = "auto", raw_path=None, progress: bool = True):
    """Locate and link a video, streaming; append the linked rows to ``raw_path``.

    ``raw_path`` receives one float array (``frame, particle, x, y, is_bright_species,
    species_conf``) per released frame, written with :func:`numpy.save` one after
    another (read back by ``_iter_raw``).

    Returns a dict with ``surface`` (reference, frame of the first selected frame),
    ``frames`` and ``offsets`` (surface height above the reference per frame),
    ``species_model``, ``n_frames``, ``n_links``.
    """
    from tqdm import tqdm

    lp = LocateParams(p.diameter_px, polarity=p.polarity)
    d = p.diameter_px
    shape = video.shape
    it = video.frames()
    first = []
    for _ in range(min(5, len(video))):
        first.append(next(it))
    # the reader is closed before the workers are forked (no decoder threads in the parent at
    # fork time); the rest is read by a new one, opened in the decoding thread
    it.close()
    bg = _load_background(p.background, shape)
    feats0 = [locate_array(img, lp, background=bg) for _, img in first]  # (n, 4): x, y, mass, appearance
    if sum(len(f) for f in feats0) == 0:
        raise InputError(f"no particles found with --diameter-px {d:g} (check the diameter and the video)")
    if isinstance(surface, str):
        if surface != "auto":
            raise InputError(f"--surface must be X0,Y0,X1,Y1 or auto, got {surface!r}")
        surface = detect_surface([f[:, :2] for f in feats0], shape, d)
    else:
        check_surface_in_frame(surface, shape)
    # species threshold learned from the first frames, within the band
    app = []
    for f in feats0:
        xs, zs = surface.to_surface(f[:, 0], f[:, 1])
        sel = (zs > -p.depth * d) & (zs < p.above * d)
        app.append(f[sel, 3])
    app = np.concatenate(app)
    if app.size < 10:
        raise InputError("no particles found in the flowing layer below the surface "
                         "(check --surface and --diameter-px)")
    species_model = learn_species(app)

    linker = StreamLinker(LinkParams(d, search_range=p.search_range, min_length=p.min_length, predict=p.predict),
                          surface, -p.depth * d, p.above * d)
    frames_done, offsets = [], []
    n_rows = 0
    cur_offset = 0.0
    rise = 0.0
    bar = tqdm(total=len(video), desc="tracking", unit="frame", file=sys.stderr, disable=None if progress else True)
    raw = open(raw_path, "wb") if raw_path is not None else None
    thr = species_model.threshold

    def handle(i, f):
        """One located frame (an (n, 4) array x, y, mass, appearance): follow the surface,
        keep the band, label species, link; save the rows the linker releases."""
        nonlocal cur_offset, rise
        cur = surface.shifted(-cur_offset / math.cos(surface.alpha))
        xs, zs = cur.to_surface(f[:, 0], f[:, 1])
        keep = (zs > -p.depth * d) & (zs < p.above * d) & (xs > -p.above * d) & (xs < surface.length + p.above * d)
        f = f[keep]
        off = surface_offset(f[:, 0], f[:, 1], surface, d)
        frames_done.append(i)
        offsets.append(off)
        if len(offsets) >= 10 and len(offsets) % 10 == 0:
            v, _, c = fit_rise(frames_done[-200:], offsets[-200:])
            if math.isfinite(v):
                rise = v
                cur_offset = c + v * i
        _, conf = label_species(f[:, 3], species_model)
        linker.grid.surface = cur
        for rows in linker.feed_array(i, f[:, :2], np.c_[(f[:, 3] > thr).astype(float), np.round(conf, 4)]):
            write(rows)
        states[len(frames_done)] = (cur_offset, rise, i)
        bar.update(1)

    def write(rows):
        """Released rows: frame, particle, x, y, is_bright_species, species_conf."""
        nonlocal n_rows
        if raw is not None and len(rows):
            np.save(raw, rows)
        n_rows += len(rows)

    # the surface estimate after the n-th handled frame, kept until the frame LAG later needs it
    states = {}
    calls = itertools.count()
    last_strips = []

    def strips_for(i):
        """The band's strips where the surface will be at frame i: the estimate as it stood
        LAG frames earlier (``ptv.stream``: so the band does not depend on timing), moved on
        at its rise; the previous strips if that band leaves the frame."""
        # the k-th streamed frame waits for streamed frame k - LAG (ptv.stream), so the
        # first len(first) + k - LAG + 1 frames are handled; the setup frames at least
        n = len(first) + max(0, next(calls) - LAG + 1)
        off0, v, last = states.pop(n) if n > len(first) else states[n]
        s = surface.shifted(-(off0 + v * max(0, i - last)) / math.cos(surface.alpha))
        try:
            st = _strips_for(s, shape, d, p.depth, p.above + 1)
        except InputError:
            if not last_strips:
                raise
            return last_strips[0]
        last_strips[:] = [st]
        return st

    try:
        for (i, _), f in zip(first, feats0):
            handle(i, f)
        # one sequential decoder, frames shared with the locating workers (ptv.stream)
        n_w = p.workers if len(video) - len(first) > 2 * max(1, p.workers) else 0
        it = video.frames(list(video.indices)[len(first):])
        with closing(locate_stream(it, shape, first[0][1].dtype, lp, bg, n_w, strips_for, LAG)) as stream:
            for i, f in stream:
                handle(i, f)
        for rows in linker.close_array():
            write(rows)
    finally:
        it.close()
        bar.close()
        if raw is not None:
            raw.close()
    if n_rows == 0:
        raise InputError(f"no particles could be tracked with --diameter-px {d:g}")
    return {"surface": surface, "frames": frames_done, "offsets": offsets,
            "species_model": species_model, "n_frames": len(frames_done), "n_links": linker.n_links,
            "n_rows": n_rows}


def _units(fps, px_size):
    if fps is not None:
        check_positive(fps, "--fps")
    if px_size is not None:
        check_positive(px_size, "--px-size")
    if (fps is None) != (px_size is None):
        raise InputError("give both --fps and --px-size (SI units) or neither (pixels and frames)")
    si = fps is not None
    return si, (float(px_size) if si else 1.0), (1.0 / float(fps) if si else 1.0)


def track(video_path, diameter_px: float, out, surface="auto", fps: float | None = None,
          px_size: float | None = None, frames: str | None = None, bins: Bins = Bins(),
          params: TrackParams | None = None, progress: bool = True, max_lag: float | None = None) -> dict:
    """Track a heap video and write the kinematics folder atomically.

    Parameters
    ----------
    video_path : path-like
        Video file, TIFF stack, ``.cine`` or folder of numbered images.
    diameter_px : float
        Particle diameter in pixels.
    out : path-like
        Output folder: ``tracks.csv.gz, field.csv, profiles.csv, kinematics.json,
        kinematics.png, diffusion.png``.
    surface : "auto" or (x0, y0, x1, y1)
        The free surface at the first selected frame, upstream point first.
    fps, px_size : float, optional
        Frame rate (1/s) and pixel size (m/px): both given -> SI units.
    frames : str, optional
        ``"A:B[:S]"``.
    bins : Bins
        Bin sizes for the fields, diameters.

    Returns
    -------
    The kinematics summary (as written to ``kinematics.json``).
    """
    check_positive(diameter_px, "--diameter-px")
    si, Lu, Tu = _units(fps, px_size)
    video = open_video(video_path, frames)
    p0 = params or TrackParams(float(diameter_px))
    if len(video) < max(3, p0.min_length):
        raise InputError(f"--frames: need at least {max(3, p0.min_length)} frames to link and measure "
                         f"velocities, got {len(video)}")
    if not isinstance(surface, str):
        surface = Surface.from_points(surface)
    p = params or TrackParams(float(diameter_px))
    step = video.range.step
    with output_dir(out) as tmp:
        raw_path = tmp / ".raw_tracks.npy"
        res = track_video(video, p, surface, raw_path=raw_path, progress=progress)
        s = res["surface"]
        # rise normal to the surface per frame of the file, fitted on all frames
        v_px, v_err, _ = fit_rise(res["frames"], res["offsets"])
        meta = {"units": "m,s" if si else "px,frame", "alpha_deg": s.alpha_deg, "surface": s.points,
                "surface_L": s.length * Lu, "diameter": diameter_px * Lu, "diameter_px": float(diameter_px),
                "fps": fps, "px_size": px_size, "frame_step": step,
                "rise_velocity": v_px * Lu / Tu if math.isfinite(v_px) else float("nan"),
                "rise_velocity_err": v_err * Lu / Tu if math.isfinite(v_err) else float("nan"),
                "vertical_rise_velocity": v_px / math.cos(s.alpha) * Lu / Tu if math.isfinite(v_px) else float("nan"),
                "n_frames": res["n_frames"], "species_model": res["species_model"].to_dict(),
                "video": str(video_path),
                # the feed-zone edge's slide along the surface (ptv.surface.to_rising_frame); --max-lag, s
                "xs_drift": slide_rate(v_px if math.isfinite(v_px) else 0.0, s) * Lu / Tu,
                "max_lag_s": max_lag}
        # z = 0 on the (given or detected) surface at the first frame, rising at v_r'
        f0 = float(res["frames"][0])
        vv = v_px if math.isfinite(v_px) else 0.0

        # a thousandth of a pixel in the output length unit
        dec = 3 + max(0, int(math.ceil(-math.log10(Lu)))) if Lu < 1 else 3

        def tracks_chunks():
            """The saved rows in the rising frame and output units, a few frames at a time."""
            sm = res["species_model"]
            for a in _iter_raw(raw_path):
                xs, zs = to_rising_frame(a[:, 2], a[:, 3], a[:, 0], s, vv, -vv * f0)
                yield pd.DataFrame({"frame": a[:, 0].astype(np.int64), "particle": a[:, 1].astype(np.int64),
                                    "x": np.round(a[:, 2], 3), "y": np.round(a[:, 3], 3),
                                    "xs": np.round(xs * Lu, dec), "zs": np.round(zs * Lu, dec),
                                    "species": np.where(a[:, 4] > 0.5, sm.bright, sm.dark),
                                    "species_conf": np.round(a[:, 5], 4)})

        writer = CsvWriter(tmp / "tracks.csv.gz", background=p.workers > 0,
                            decimals={"x": 3, "y": 3, "xs": dec, "zs": dec, "species_conf": 4})
        try:
            summary = _kinematics_to(tmp, tracks_chunks(), meta, bins, on_chunk=writer.write)
        finally:
            writer.close()
        raw_path.unlink()
    return summary


def _iter_raw(path, rows_per_chunk: int = 50_000):
    """Rows :func:`track_video` saved (a sequence of per-frame float arrays ``frame,
    particle, x, y, is_bright_species, species_conf``), concatenated into chunks."""
    buf, n = [], 0

    with open(path, "rb") as fh:
        while True:
            try:
                a = np.load(fh)
            except (EOFError, ValueError):
                break
            buf.append(a)
            n += len(a)
            if n >= rows_per_chunk:
                yield np.concatenate(buf)
                buf, n = [], 0
    if buf:
        yield np.concatenate(buf)


def _accumulate(chunks, acc: FieldAccumulator, step: int = 1, block: int = 64, on_chunk=None) -> int:
    """Feed frame-ordered track chunks to ``acc`` in blocks of frames; memory flat.

    Pairs up to ``acc.max_lag`` frames apart straddle blocks, so the last
    ``max_lag`` frames of a block are kept for the next.  Returns the number of tracks.
    """
    cols = ("frame", "particle", "xs", "zs", "species")  # species: per-species MSD (ptv.fields)
    pending = None  # the columns as arrays, frame-ordered
    ids = np.zeros(0, np.int64)
    lag = acc.max_lag
    for ch in chunks:
        if on_chunk is not None:
            on_chunk(ch)
        a = [ch[c].to_numpy() if c in ch.columns else np.zeros(len(ch), np.int8) for c in cols]
        if step != 1:
            a[0] = a[0] // step
        ids = np.union1d(ids, np.unique(a[1]))  # (unique first: hashing, then a small sort)
        pending = a if pending is None else [np.concatenate([p_, a_]) for p_, a_ in zip(pending, a)]
        while True:
            f = pending[0]
            lo, hi = int(f[0]), int(f[-1])
            if hi - lo < block + lag:
                break
            cut, keep = np.searchsorted(f, [lo + block + lag, lo + block])
            acc.add(pd.DataFrame(dict(zip(cols, (v[:cut] for v in pending)))), first=lo, stop=lo + block)
            pending = [v[keep:] for v in pending]
    if pending is not None and len(pending[0]):
        acc.add(pd.DataFrame(dict(zip(cols, pending))), first=int(pending[0][0]))
    return len(ids)


def _kinematics_to(folder: Path, chunks, meta: dict, bins: Bins, on_chunk=None) -> dict:
    from .plot import plot_diffusion, plot_kinematics

    d = meta["diameter"]
    step = int(meta.get("frame_step", 1) or 1)
    # tracks are indexed by file frame; with a step S consecutive detections are S frames apart
    acc = FieldAccumulator.from_meta(meta, bins)
    n_tracks = _accumulate(chunks, acc, step, on_chunk=on_chunk)
    if n_tracks == 0:
        raise InputError("no tracks: nothing was linked")
    kin = kinematics_from(acc, bins)
    summary = dict(meta)
    summary.update(kin.summary)
    summary["n_tracks"] = int(n_tracks)
    summary["bins"] = {"dx_d": bins.dx, "dz_d": bins.dz, "depth_d": bins.z_min}
    summary["length_unit"] = "m" if meta["units"] == "m,s" else "px"
    summary["time_unit"] = "s" if meta["units"] == "m,s" else "frame"
    kin.field.drop(columns=["ix", "iz"]).to_csv(folder / "field.csv", index=False)
    kin.profiles.to_csv(folder / "profiles.csv", index=False)
    kin.diffusion.to_csv(folder / "diffusion.csv", index=False)
    write_json(folder / "kinematics.json", summary)
    _plot_both(kin, summary, folder, plot_kinematics, plot_diffusion)
    return summary


def _plot_both(kin, summary, folder: Path, plot_kinematics, plot_diffusion) -> None:
    """The two figures, the second drawn in a forked process meanwhile (both cores)."""
    import multiprocessing as mp

    try:
        ctx = mp.get_context("fork")
    except ValueError:
        ctx = None
    if ctx is None:
        plot_kinematics(kin, summary, folder / "kinematics.png")
        plot_diffusion(kin, summary, folder / "diffusion.png")
        return
    pr = ctx.Process(target=plot_diffusion, args=(kin, summary, folder / "diffusion.png"))
    pr.start()
    try:
        plot_kinematics(kin, summary, folder / "kinematics.png")
    finally:
        pr.join()
    if pr.exitcode != 0:
        raise InputError(f"could not write {folder / 'diffusion.png'}")


def _folder_files(folder) -> tuple[Path, dict]:
    folder = Path(folder)
    tp, kp = folder / "tracks.csv.gz", folder / "kinematics.json"
    for f in (tp, kp):
        if not f.is_file():
            raise InputError(f"not a heap-ptv track folder (missing {f.name}): {folder}")
    try:
        meta = json.loads(kp.read_text())
    except (ValueError, OSError) as exc:
        raise InputError(f"cannot read {kp}: {exc}") from None
    return tp, meta


def load_tracks(folder) -> tuple[pd.DataFrame, dict]:
    """Read ``tracks.csv.gz`` and ``kinematics.json`` of a ``heap-ptv track`` folder (in memory)."""
    tp, meta = _folder_files(folder)
    try:
        tracks = pd.read_csv(tp)
    except (ValueError, OSError) as exc:
        raise InputError(f"cannot read {tp}: {exc}") from None
    return tracks, meta


def kinematics(folder, bins: Bins = Bins()) -> dict:
    """Recompute fields, profiles and ``kinematics.json`` of a track folder with other bins.

    The tracks are streamed from ``tracks.csv.gz`` (frame-ordered) in chunks.
    """
    tp, meta = _folder_files(folder)
    base = dict(meta)  # keeps what others added (e.g. the segregation results); kinematics are replaced
    for k in ("units", "surface_L", "diameter"):
        if k not in base:
            raise InputError(f"{Path(folder) / 'kinematics.json'} lacks '{k}': not written by heap-ptv track")

    def chunks():
        try:
            yield from pd.read_csv(tp, usecols=lambda c: c in ("frame", "particle", "xs", "zs", "species"),
                                   chunksize=200_000)
        except (ValueError, OSError) as exc:
            raise InputError(f"cannot read {tp}: {exc}") from None

    with output_dir(folder) as tmp:
        return _kinematics_to(tmp, chunks(), base, bins)
