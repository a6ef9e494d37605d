"""Tracking a heap video: the notebook API and ``heap-ptv track``.

- :class:`Tracker` follows the surface, keeps the band below it, labels species and links,
  frame by frame (frames or located features fed in order);
- :func:`track_frames` runs one over a video and returns the tracks table;
- :func:`kinematics` turns a tracks table into a :class:`kinematics.Kinematics`;
- :func:`track` is the writer: the same, streamed, into a folder (``tracks.parquet``,
  ``field.csv``, ``profiles.csv``, ``diffusion.csv``, ``kinematics.json``, figures).

Streaming: a thread of the main process decodes the video once, sequentially, into a
small ring of shared frames; worker processes band-pass and locate them (in strips
of a band around the current surface, :mod:`ptv.parallel.stream`); the main process feeds the
features to the :class:`Tracker`, whose released rows :func:`track` appends to a
temporary file as they come.  At most the ring's frames are in flight, so memory does
not grow with the number of frames.
"""

from __future__ import annotations

import dataclasses
import logging
from contextlib import closing
from pathlib import Path

import numpy as np
import pandas as pd

from heapseg.errors import InputError, check_positive
from heapseg.frames import FrameRange, first_frames, open_video, to_grey  # noqa: F401 (FrameRange: re-exported by heapseg.ptv)
from heapseg.io import output_dir, read_image
from heapseg.progress import progress_bar
from heapseg.kinematics.fields import Bins
from heapseg.kinematics.io import write_kinematics
from heapseg.kinematics.result import Kinematics, _kinematics_of
from heapseg.ptv import parallel
from heapseg.ptv.image_frame import ImageField, image_field, write_image_field
from heapseg.ptv.locate import LocateParams
from heapseg.ptv.parallel.stream import _daemonic, locate_stream
from heapseg.ptv.polarity import PolarityChoice, check_reference_counts, choose_polarity
from heapseg.ptv.references import _ref_frames, train_from_references
from heapseg.ptv.tracker import LAG, Tracker, TrackParams, _units
from heapseg.ptv.tracks_io import TRACKS_FILE, TracksWriter, _folder_files, _iter_raw

__all__ = ["track_frames", "train_species", "resolve_polarity", "track", "rebin"]

log = logging.getLogger("heapseg.ptv")


def _load_background(path, shape):
    """A static background image (e.g. the empty cell), grey, the frames' shape."""
    if path is None:
        return None

    img = to_grey(read_image(path, "background")).astype(np.float32)  # one line for a damaged file
    if img.shape != tuple(shape):
        raise InputError(f"background: image is {img.shape[1]}x{img.shape[0]}, frames are {shape[1]}x{shape[0]}")
    return img


def _run(video, tracker: Tracker, workers: int, progress: bool = True) -> Tracker:
    """Stream ``video`` through ``tracker``: the first frames in this process, the rest
    decoded by one thread and located by ``workers`` processes (:mod:`ptv.parallel.stream`)."""
    bar = progress_bar(len(video), "tracking", progress=progress)  # (no monitor thread: forking stays safe)
    it = video.frames()
    n_first = 0
    try:
        for i, img in it:
            tracker.feed(i, img)
            n_first += 1
            bar.update(1)
            if tracker.ready or n_first >= tracker.n_setup:
                break
        # the reader is closed before the workers start (no decoder threads in the parent when
        # they are forked); the rest is read by a new one, opened in the decoding thread
        it.close()
        rest = list(video.indices)[n_first:]
        if rest:
            n_w = workers if len(rest) > 2 * max(1, workers) else 0
            if n_w and _daemonic():
                n_w = 0  # a daemonic process (a Dask or multiprocessing-pool worker) may not start children
            it = video.frames(rest)
            src = it
            if tracker.classifier is not None:
                def src_gen(it=it):  # (the decoding thread) the images the labels are measured on
                    for i, img in it:
                        if tracker.wants_image(i):
                            tracker.keep_image(i, img)
                        yield i, img
                src = src_gen()
            with closing(locate_stream(src, video.shape, _dtype_of(video), tracker.lp, tracker.background,
                                       n_w, tracker.strips_for, LAG)) as stream:
                for i, f in stream:
                    tracker.add_features(i, f)
                    bar.update(1)
        tracker.close()
    finally:
        it.close()
        bar.close()
    return tracker


def _dtype_of(video):
    info = getattr(video, "info", None)
    return np.dtype(info.dtype) if info is not None else np.dtype(getattr(video, "dtype", np.uint8))


class _ArrayVideo:
    """A sequence of frames in memory (an ``(n, rows, cols)`` array or a list of images) as a video."""

    def __init__(self, frames):
        imgs = [to_grey(np.asarray(f)) for f in frames]
        if not imgs:
            raise InputError("video: no frames")
        self._imgs = imgs
        self.shape = tuple(imgs[0].shape)
        self.dtype = imgs[0].dtype
        self.indices = range(len(imgs))
        self.range = FrameRange()

    def __len__(self):
        return len(self._imgs)

    def frames(self, indices=None):
        def gen():
            for i in (self.indices if indices is None else indices):
                yield i, self._imgs[i]
        return gen()


def _as_video(video, frames=None):
    if isinstance(video, (str, Path)):
        return open_video(video, frames)
    if hasattr(video, "frames") and hasattr(video, "shape") and hasattr(video, "indices"):
        return video
    if frames is not None:
        raise InputError("frames: only for a video file; slice the array instead")
    return _ArrayVideo(video)


def track_frames(video, diameter_px: float, surface="auto", *, fps: float | None = None,
                 px_size: float | None = None, frames: str | None = None, depth: float = 14.0,
                 above: float = 2.0, polarity: str = "auto", background=None, workers: int = 2,
                 search_range: float | None = None, min_length: int = 3, progress: bool = False,
                 params: TrackParams | None = None, heavy_ref=None, light_ref=None, c0: float | None = None,
                 label_every: int = 3, roi=None) -> pd.DataFrame:
    """Locate and link the particles of a heap video: the tracks table, in memory.

    Parameters
    ----------
    video : path-like, Video, or sequence of images
        A video file / TIFF stack / ``.cine`` / folder of images, an opened
        :class:`heapseg.frames.Video`, or frames in memory (``(n, rows, cols)`` array).
    diameter_px : float
        Particle diameter, pixels.
    surface : "auto", (x0, y0, x1, y1) or None
        The free surface at the first frame, upstream (feed-zone) point first; None (or
        ``"none"``): any granular video, tracked in the image frame (the whole frame or the
        ``roi``, no surface following; ``xs, zs`` are NaN).
    fps, px_size : float, optional
        Frame rate (1/s) and pixel size (m/px): both given -> ``xs, zs`` in metres.
    frames : str, optional
        ``"A:B[:S]"`` of a video file.
    depth, above : float
        The band analysed: ``depth`` diameters below the surface to ``above`` above it.
    polarity : {"auto", "bright", "dark", "both", "any"}
        The locator (:class:`ptv.locate.LocateParams`): ``"auto"`` (default) chooses between
        ``"bright"`` (blobs: ceramic, steel) and ``"any"`` (centres of radial symmetry: clear
        glass as well) on the references, or on the first frames without them
        (:func:`resolve_polarity`; the choice is in ``attrs["heapseg"]["polarity"]``).
    background : ndarray or path, optional
        Static background image subtracted before locating.
    workers : int
        Locating processes (0: in this process).
    search_range, min_length
        Linking radius (pixels, default 0.35 d) and stub filter (detections).
    params : TrackParams, optional
        All of the above at once (then ``diameter_px`` and the band options are ignored).
    heavy_ref, light_ref : image, stack of frames or path, optional
        Stills or short videos of a pure heavy and a pure light bed (same lighting and bead
        size): the species are labelled by a classifier trained on them
        (:func:`train_species`; its cross-validated accuracy in ``attrs["heapseg"]["species_model"]``).
        Without them: the appearance threshold, checked (one ``SpeciesWarning`` line on failure).
    c0 : float, optional
        Light fraction of the feed (the check without references).
    label_every : int
        With references, label every k-th frame (each track takes its labelled rows' mean).
    roi : sequence of (x, y), optional
        Polygon (image pixels) outside which detections are dropped.

    Returns
    -------
    DataFrame
        ``frame, particle, x, y`` (trackpy's columns, image pixels), ``xs, zs`` (the rising
        surface frame: x down the slope from the upstream point, z normal to the surface,
        0 on it; metres with ``fps``/``px_size``, else pixels), ``species`` and
        ``species_conf`` (posterior probability of the label) and ``p_light`` (probability of being light).  ``attrs["heapseg"]`` holds
        the tracking summary (surface, rise velocity, units, species model) that
        :func:`kinematics` needs.
    """
    check_positive(diameter_px if params is None else params.diameter_px, "diameter_px")
    _units(fps, px_size)
    v = _as_video(video, frames)
    p = params or TrackParams(float(diameter_px), depth=depth, above=above, workers=max(0, int(workers)),
                              polarity=polarity, search_range=search_range, min_length=min_length,
                              background=background if not isinstance(background, np.ndarray) else None,
                              roi=roi)
    _check_length(v, p)
    bg = background if isinstance(background, np.ndarray) else _load_background(p.background, v.shape)
    if bg is not None and bg.shape != tuple(v.shape):
        raise InputError(f"background: image is {bg.shape[1]}x{bg.shape[0]}, frames are {v.shape[1]}x{v.shape[0]}")
    bg = None if bg is None else bg.astype(np.float32)
    p, choice = resolve_polarity(p, v, heavy_ref, light_ref, bg)
    clf = train_species(heavy_ref, light_ref, p, bg)
    tr = _run(v, Tracker(p, v.shape, surface, background=bg, classifier=clf, c0=c0, label_every=label_every),
              p.workers, progress)
    t = tr.tracks(fps, px_size, v.range.step)
    t.attrs["heapseg"]["video"] = str(getattr(v, "path", "")) or None
    t.attrs["heapseg"]["polarity"] = _polarity_record(p, choice)
    return t


def _polarity_record(p: TrackParams, choice: PolarityChoice | None) -> dict:
    return choice.to_dict() if choice is not None else {"polarity": p.polarity, "basis": "given"}


def resolve_polarity(params: TrackParams, video, heavy_ref=None, light_ref=None, background=None):
    """``params`` with ``polarity="auto"`` replaced by the chosen locator.

    Parameters
    ----------
    params : TrackParams
    video : Video
        Its first frames are used when there are no references.
    heavy_ref, light_ref : image, stack or path, optional
        The pure references (both or neither): the choice is made on their beads.
    background : ndarray, optional

    Returns
    -------
    (TrackParams, PolarityChoice or None)
        The parameters to track with and the choice (None when the polarity was given).
    """
    if params.polarity != "auto":
        return params, None
    if heavy_ref is not None and light_ref is not None:
        choice = choose_polarity(params.diameter_px, heavy_ref=_ref_frames(heavy_ref, 1),
                                 light_ref=_ref_frames(light_ref, 1), background=background)
    else:
        choice = choose_polarity(params.diameter_px, frames=first_frames(video, 2), background=background)
    log.debug(choice.reason)  # (said after a successful run: heap-ptv's and heapseg run's line)
    return dataclasses.replace(params, polarity=choice.polarity), choice


def train_species(heavy_ref, light_ref, params: TrackParams, background=None):
    """The reference-trained species classifier for a video tracked with ``params``.

    The references' beads are located with the video's locator settings, minus the video's
    background when the references have its size (:func:`train_from_references`).

    Parameters
    ----------
    heavy_ref, light_ref : image, stack or path, or None
        Pure heavy and pure light references: both or neither.
    params : TrackParams
        The video's tracking parameters (diameter, polarity).
    background : ndarray, optional
        The video's static background.

    Returns
    -------
    SpeciesClassifier or None
        None without references.
    """
    if heavy_ref is None and light_ref is None:
        return None
    if heavy_ref is None or light_ref is None:
        raise InputError("give both heavy_ref and light_ref (pure heavy and pure light reference images) or neither")
    h, lt = _ref_frames(heavy_ref, 10), _ref_frames(light_ref, 10)
    if not h or not lt:
        raise InputError("heavy_ref/light_ref: a reference has no frames")
    bg = background
    if bg is not None and any(fr.shape != bg.shape for fr in h + lt):
        bg = None  # references of another size (e.g. the deposit's): located without it
    d = params.diameter_px
    clf = train_from_references(h, lt, d, locate_params=LocateParams(d, polarity=params.polarity), background=bg)
    n_heavy, n_light = (int(n) for n in clf.n_train)
    check_reference_counts(n_heavy, n_light, sum(f.size for f in h), sum(f.size for f in lt), params.polarity)
    return clf


def _check_length(video, p: TrackParams) -> None:
    if len(video) < max(3, p.min_length):
        raise InputError(f"frames: need at least {max(3, p.min_length)} frames to link and measure "
                         f"velocities, got {len(video)}")


# --- kinematics from tracks --------------------------------------------------------


# --- the tracks file ------------------------------------------------------------------


def track(video_path, diameter_px: float, out, surface="auto", fps: float | None = None,
          px_size: float | None = None, frames: str | None = None, bins: Bins = Bins(),
          params: TrackParams | None = None, progress: bool = True, max_lag: float | None = None,
          heavy_ref=None, light_ref=None, c0: float | None = None, label_every: int = 3,
          segment_frames: int | None = None) -> Kinematics:
    """Track a heap video and write the kinematics folder atomically (``heap-ptv track``).

    The work is that of :func:`track_frames` and :func:`kinematics`, streamed: the
    linked rows go to a temporary file as they come, then to ``tracks.parquet`` and the
    field accumulators a few frames at a time, so memory does not grow with the video.

    Parameters
    ----------
    video_path : path-like
        Video file, TIFF stack, ``.cine`` or folder of numbered images.
    diameter_px : float
        Particle diameter in pixels.
    out : path-like
        Output folder: ``tracks.parquet, field.csv, profiles.csv, diffusion.csv,
        kinematics.json, kinematics.png, diffusion.png``.
    surface : "auto", (x0, y0, x1, y1) or None
        The free surface at the first selected frame, upstream point first.  None (or
        ``"none"``): any granular video in the image frame (:mod:`ptv.image_frame`): writes
        ``tracks.parquet``, ``image_field.csv`` (square bins of ``bins.dx`` diameters) and
        ``kinematics.json`` saying that the heap kinematics are not measured; returns an
        :class:`ptv.image_frame.ImageField`.
    fps, px_size : float, optional
        Frame rate (1/s) and pixel size (m/px): both given -> SI units.
    frames : str, optional
        ``"A:B[:S]"``.
    bins : Bins
        Bin sizes for the fields, diameters.
    params : TrackParams, optional
    heavy_ref, light_ref, c0, label_every :
        Species labelling, as in :func:`track_frames`.
    segment_frames : int, optional
        A video of more frames than this (default :data:`ptv.parallel.SEGMENT_FRAMES`), or
        long enough to give each of ``params.workers`` processes a segment, is tracked in
        segments by that many processes, stitched, and resumable (:mod:`ptv.parallel`);
        0: always in one stream.

    Returns
    -------
    Kinematics or ImageField
        What was written (its ``summary`` is ``kinematics.json``).
    """
    check_positive(diameter_px, "diameter_px")
    _units(fps, px_size)
    video = open_video(video_path, frames)
    p = params or TrackParams(float(diameter_px))
    _check_length(video, p)
    bg = _load_background(p.background, video.shape)
    log.debug("track %s: %d frames of %dx%d px, %s", video_path, len(video), video.shape[1], video.shape[0], p)
    p, choice = resolve_polarity(p, video, heavy_ref, light_ref, bg)
    clf = train_species(heavy_ref, light_ref, p, bg)
    image = surface is None or (isinstance(surface, str) and surface.lower() == "none")
    if image:
        return _track_image(video, video_path, out, p, bg, clf, fps, px_size, bins, progress, choice)
    segs = parallel.plan(len(video), p.workers, segment_frames)
    with output_dir(out) as tmp:
        raw_path = tmp / ".raw_tracks.npy"
        with open(raw_path, "wb") as raw:
            tr = Tracker(p, video.shape, surface, background=bg, sink=lambda rows: np.save(raw, rows),
                         classifier=clf, c0=c0, label_every=label_every)
            if segs:  # in parallel segments, stitched; resumable
                key = parallel.staging_key(video_path, frames, p, segs, surface, heavy_ref=heavy_ref,
                                     light_ref=light_ref, c0=c0, label_every=label_every)
                try:
                    parallel.run_segments(video, video_path, frames, tr, p, segs, out, tmp, key=key, background=bg,
                                          classifier=clf, c0=c0, label_every=label_every, workers=p.workers,
                                          progress=progress)
                except InputError:  # bad input fails again: nothing to resume, nothing left behind
                    parallel.clean_staging(out)
                    raise
            else:
                _run(video, tr, p.workers, progress)
        tr.close_gaps(_iter_raw(raw_path), video.range.step)
        if clf is not None:  # one label per track: its labelled rows' p_light, first
            for a in _iter_raw(raw_path):
                tr.track_labels(a)
        meta = tr.meta(fps, px_size, video.range.step, str(video_path), max_lag=max_lag)
        writer = TracksWriter(tmp / TRACKS_FILE)
        try:
            kin = _kinematics_of((tr.table(a, meta) for a in _iter_raw(raw_path)), meta, bins,
                                 on_chunk=writer.write,
                                 again=lambda: _table_again(tr, raw_path, meta))
        finally:
            writer.close()
        raw_path.unlink()
        if clf is not None:  # (the rows of tracks seen on no labelled frame were dropped meanwhile)
            kin.summary["species_model"] = tr.species_summary()
        kin.summary["polarity"] = _polarity_record(p, choice)
        write_kinematics(tmp, kin)
    if segs:
        parallel.clean_staging(out)
    return kin


def _track_image(video, video_path, out, p, bg, clf, fps, px_size, bins, progress, choice) -> ImageField:
    """:func:`track` without a heap: one stream over the whole frame (or the roi), the tracks
    and the image-frame velocity field (:mod:`ptv.image_frame`)."""
    with output_dir(out) as tmp:
        raw_path = tmp / ".raw_tracks.npy"
        with open(raw_path, "wb") as raw:
            tr = Tracker(p, video.shape, None, background=bg, sink=lambda rows: np.save(raw, rows),
                         classifier=clf)
            _run(video, tr, p.workers, progress)
        if clf is not None:
            for a in _iter_raw(raw_path):
                tr.track_labels(a)
        meta = tr.meta(fps, px_size, video.range.step, str(video_path))
        writer = TracksWriter(tmp / TRACKS_FILE)

        def chunks():
            for a in _iter_raw(raw_path):
                t = tr.table(a, meta)
                writer.write(t)
                yield t
        try:
            res, _ = image_field(chunks(), meta, bins.dx)
        finally:
            writer.close()
        raw_path.unlink()
        res.summary["polarity"] = _polarity_record(p, choice)
        res.summary["roi"] = [list(v) for v in p.roi] if p.roi is not None else None
        write_image_field(tmp, res)
    return res


def _table_again(tr: Tracker, raw_path, meta: dict):
    """The tracks table of the saved rows once more (the second pass for D), leaving the
    tracker's count of unlabelled rows as the first pass left it."""
    n = tr.labeller.n_unlabelled
    for a in _iter_raw(raw_path):
        yield tr.table(a, meta)
    tr.labeller.n_unlabelled = n


def rebin(folder, bins: Bins = Bins()) -> Kinematics:
    """Recompute the fields, profiles and ``kinematics.json`` of a track folder with other bins.

    What ``heap-ptv fields`` does; the tracks are streamed from ``tracks.parquet`` by row group.

    Parameters
    ----------
    folder : path-like
        A ``heap-ptv track`` folder (``tracks.parquet``, ``kinematics.json``).
    bins : Bins
        Bin sizes, diameters.

    Returns
    -------
    Kinematics
        What was written into the folder.
    """
    import pyarrow.parquet as pq

    tp, meta = _folder_files(folder)
    if meta.get("frame") == "image":
        raise InputError(f"{folder} was tracked in the image frame (surface none): no heap kinematics to re-bin")
    base = dict(meta)  # keeps what others added (e.g. the segregation results); kinematics are replaced
    for k in ("units", "surface_L", "diameter"):
        if k not in base:
            raise InputError(f"{Path(folder) / 'kinematics.json'} lacks '{k}': not written by heap-ptv track")

    def chunks():
        try:
            f = pq.ParquetFile(tp)
            for b in f.iter_batches(batch_size=200_000, columns=["frame", "particle", "xs", "zs", "species"]):
                yield b.to_pandas()
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read {tp}: {exc}") from None

    kin = _kinematics_of(chunks(), base, bins, again=chunks)
    with output_dir(folder) as tmp:
        write_kinematics(tmp, kin)
    return kin
