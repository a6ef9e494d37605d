"""TODO docstring."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from heapseg.errors import InputError, check_positive
from heapseg.geometry import Surface
from heapseg.ptv.gaps import RADIUS_D, TrackEnds, join_map, relabel
from heapseg.ptv.link import LinkParams, StreamLinker
from heapseg.ptv.locate import LocateParams, band_strips, locate_array
from heapseg.ptv.polarity import choose_polarity
from heapseg.ptv.surface import (
    check_surface_in_frame,
    fit_rise,
    slide_rate,
    surface_from_positions,
    surface_offset,
    to_rising_frame,
)
from heapseg.species.labeller import ThresholdLabeller, make_labeller
from heapseg.species.threshold import learn_species

__all__ = ["TrackParams", "in_polygon", "LAG", "Tracker", "Setup", "tracking_summary", "rows_table"]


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
        ``"auto"`` (default: ``"bright"`` or ``"any"``, whichever finds the beads, chosen on the
        references or on the first frame; :func:`ptv.polarity.choose_polarity`), ``"bright"``,
        ``"dark"``, ``"both"`` or ``"any"`` (see :class:`ptv.locate.LocateParams`).
    search_range : float, optional
        Linking search radius around the prediction, pixels (default 0.35 d).
    min_length : int
        Stub filter, detections.
    memory : int
        Frames a bead may go undetected and keep its track (trackpy's ``memory``; with
        ``memory > 0`` the links are made by :class:`trackpy.linking.Linker` around the same
        predictions).  The frames a bead is missed in are not random: cut there, the tracks
        of a front layer between plates lose the returns of the normal motion and D reads
        high (``docs/ptv.md``, "Gaps in the tracks").
    close_gaps : int
        After linking, join a track's end to a track that starts at most this many frames
        later where the two extrapolate onto each other (:mod:`ptv.gaps`; 0: off).
    background : path, optional
        Static background image subtracted from every frame before locating.
    roi : sequence of (x, y), optional
        Vertices of a polygon (image pixels): detections outside it are dropped (brackets,
        walls or labels around the cell).
    """

    diameter_px: float
    depth: float = 14.0
    above: float = 2.0
    workers: int = 2
    polarity: str = "auto"
    search_range: float | None = None
    min_length: int = 3
    memory: int = 0
    close_gaps: int = 0
    predict: bool = True
    background: str | None = None
    roi: tuple | None = None

    def __post_init__(self):
        for name in ("memory", "close_gaps"):
            n = getattr(self, name)
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
                raise InputError(f"{name} must be a whole number of frames >= 0, got {n!r}")
        if self.roi is not None:
            pts = np.asarray(self.roi, float)
            if pts.ndim == 1 and pts.size % 2 == 0:
                pts = pts.reshape(-1, 2)
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.all(np.isfinite(pts)):
                raise InputError(f"roi must be three or more (x, y) vertices in image pixels, got {self.roi!r}")
            object.__setattr__(self, "roi", tuple(map(tuple, pts.tolist())))


def in_polygon(x, y, vertices) -> np.ndarray:
    """Whether the points ``(x, y)`` lie inside the polygon ``vertices`` (even-odd rule)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    v = np.asarray(vertices, float)
    inside = np.zeros(x.shape, bool)
    for (x0, y0), (x1, y1) in zip(v, np.roll(v, -1, axis=0)):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    return inside



#: frames between the surface estimate and the frame whose band it places (ptv.parallel.stream's lag)
LAG = 16



def _strips_for(surface: Surface, shape, d, depth, above, n: int = 4):
    """Column strips (:func:`ptv.locate.band_strips`) of the band ``-depth d <= zs <= above d``.

    A tilted band's bounding box is most of the frame; ``n`` strips, each cropped to
    its own rows with a margin of 2 d, cover a third less area and half the beads
    (the static bed below the band is left out)."""
    st = band_strips(surface, shape, -depth * d, above * d, -above * d, surface.length + above * d, n, 2 * d)
    if not st:
        raise InputError("the band around the surface lies outside the frame")
    return st



class Tracker:
    """Surface following, band, species labelling and linking, one frame at a time.

    Feed it frames (:meth:`feed`) or located features (:meth:`add_features`) in frame
    order; the first ``n_setup`` frames are located on the whole frame and set it up
    (the surface, unless given, is detected on them; the species threshold is learned
    on their features in the band); every later frame is located only in column strips
    of the band around the surface as estimated ``LAG`` frames earlier
    (:meth:`strips_for`), so the tracks do not depend on how frames are scheduled.
    :meth:`close` releases the last rows; :meth:`tracks` is the table.

    Parameters
    ----------
    params : TrackParams
    shape : (rows, cols)
        Frame shape.
    surface : "auto", Surface or (x0, y0, x1, y1)
        The free surface at the first frame (upstream point first).
    background : ndarray, optional
        Static background (grey, ``shape``) subtracted before locating.
    sink : callable, optional
        Called with each block of released rows (an ``(n, 6)`` float array ``frame,
        particle, x, y, is_bright_species, species_conf``; with a ``classifier``
        ``frame, particle, x, y, p_light, species_conf``, NaN on unlabelled frames);
        default: kept in memory.
    n_setup : int
        Frames the surface detection and the species threshold are learned on.
    classifier : species.SpeciesClassifier, optional
        Reference-trained species classifier (:func:`species.train_from_references`):
        the band's beads of every ``label_every``-th frame are labelled with it
        (:func:`species.label_positions`) and every row of a track gets the track's
        label (the mean log-odds of ``p_light`` over its labelled rows, :meth:`track_labels`).  None:
        the appearance threshold learned on the first frames, checked by
        :func:`species.learn_unsupervised` (one :class:`SpeciesWarning` line when the
        classes do not separate or disagree with ``c0``).
    c0 : float, optional
        Light fraction of the feed, for the check without references.
    label_every : int
        Label every k-th frame (with a ``classifier``); ``k <= min_length`` puts a
        labelled frame in every gap-free track.
    preset : ptv.parallel.Setup, optional
        The set-up (surface, species model, checks) of another Tracker on the video's first
        frames (:mod:`ptv.parallel`): used instead of detecting and learning it here; with
        ``preset.follow`` (a segment starting later in the video) every frame is located in
        the band, which starts ``preset.offset0`` above the reference surface.

    Examples
    --------
    >>> tr = Tracker(TrackParams(10.0), video.shape)          # doctest: +SKIP
    >>> for i, img in video.frames():                           # doctest: +SKIP
    ...     tr.feed(i, img)
    >>> tracks = tr.tracks()                                    # doctest: +SKIP
    """

    def __init__(self, params: TrackParams, shape, surface="auto", background=None, sink=None,
                 n_setup: int = 5, classifier=None, c0: float | None = None, label_every: int = 1,
                 preset=None, labeller=None):
        self.p = params
        #: the choice of ``polarity="auto"`` (made on the first located frame), else None
        self.polarity_choice = None
        self.lp = None if params.polarity == "auto" else LocateParams(params.diameter_px, polarity=params.polarity)
        self.shape = tuple(shape)
        #: no heap (``surface=None`` or ``"none"``): the whole frame (or the roi), no surface following
        self.image_frame = surface is None or (isinstance(surface, str) and surface.lower() == "none")
        if self.image_frame:  # the image's top edge: xs = x, zs = -y (the linker's grid only)
            surface = Surface(0.0, 0.0, float(self.shape[1]), 0.0)
        elif not isinstance(surface, (str, Surface)):
            surface = Surface.from_points(surface)
        if isinstance(surface, str) and surface != "auto":
            raise InputError(f"surface must be (x0, y0, x1, y1), 'auto' or 'none', got {surface!r}")
        self._surface_arg = surface
        self.background = background
        self.n_setup = max(1, int(n_setup))
        self._sink = sink
        self._rows: list[np.ndarray] = []
        self._pending: list[tuple[int, np.ndarray]] = []
        self.surface: Surface | None = None
        self.species_model = None
        self.labeller = labeller if labeller is not None else make_labeller(classifier, c0, label_every)
        self.species_checks = None
        self._images: dict = {}  # frame -> grey image, for the species features (popped when handled)
        self.linker = None
        self.frames: list[int] = []     # handled frames
        self.offsets: list[float] = []  # surface height above the reference per handled frame
        self._cur_offset = 0.0
        self._rise = 0.0
        self._states: dict = {}  # surface estimate after the n-th handled frame (until LAG later)
        self._calls = 0
        self._last_strips = None
        self._n_first = 0
        self.n_rows = 0
        self.closed = False
        #: new track ids after gap closing (:meth:`close_gaps`), None: as linked
        self.gap_map = None
        self.n_gaps_closed = 0
        self._preset = preset
        if preset is not None and preset.follow:
            self._adopt_setup()

    # -- state --------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """Set up (surface and species model known): later frames are located in the band."""
        return self.linker is not None

    @property
    def classifier(self):
        """The labeller's reference-trained classifier (None: the appearance threshold)."""
        return self.labeller.classifier

    @property
    def n_links(self) -> int:
        return self.linker.n_links if self.linker is not None else 0

    # -- feeding ------------------------------------------------------------------
    def locate(self, i: int, img: np.ndarray) -> np.ndarray:
        """Features ``(n, 4)`` (x, y, mass, appearance) of frame ``i``: the whole frame
        while setting up, then the band's strips (:meth:`strips_for`)."""
        if img.shape != self.shape:
            raise InputError(f"frame {i} is {img.shape[1]}x{img.shape[0]}, expected {self.shape[1]}x{self.shape[0]}")
        if self.lp is None:  # polarity "auto": chosen on the first frame
            self.polarity_choice = choose_polarity(self.p.diameter_px, frames=[img], background=self.background)
            self.p = replace(self.p, polarity=self.polarity_choice.polarity)
            self.lp = LocateParams(self.p.diameter_px, polarity=self.p.polarity)
        strips = self.strips_for(i) if self.ready else None
        return locate_array(img, self.lp, background=self.background, strips=strips)

    def wants_image(self, i: int) -> bool:
        """Whether frame ``i``'s image is needed for the species labels (safe from another thread)."""
        return self.labeller.wants_image(i)

    def keep_image(self, i: int, img: np.ndarray) -> None:
        """Hold frame ``i``'s image until it is handled (the species features are measured on it)."""
        self._images[i] = np.array(img, copy=True)

    def feed(self, i: int, img: np.ndarray) -> None:
        """Locate frame ``i`` (grey image) and track it."""
        f = self.locate(i, img)
        if not self.ready or self.wants_image(i):
            self.keep_image(i, img)
        self.add_features(i, f)

    def add_features(self, i: int, f: np.ndarray) -> None:
        """Track frame ``i`` from its located features (an ``(n, 4)`` array)."""
        if self.closed:
            raise InputError("this Tracker is closed")
        if self.p.roi is not None and len(f):  # detections outside the region of interest
            f = f[in_polygon(f[:, 0], f[:, 1], self.p.roi)]
        if self.ready:
            self._handle(i, f)
            return
        self._pending.append((i, f))
        if len(self._pending) >= self.n_setup:
            self._setup()

    def _setup(self) -> None:
        p, d = self.p, self.p.diameter_px
        feats0 = [f for _, f in self._pending]
        if sum(len(f) for f in feats0) == 0:
            raise InputError(f"no particles found with diameter_px {d:g} (check the diameter and the video)")
        if self._preset is not None:  # set up on the video's first frames elsewhere (ptv.parallel)
            self._adopt_setup()
            return
        surface = self._surface_arg
        if self.image_frame:  # no band: every detection (inside the roi)
            app = np.concatenate([f[:, 3] for f in feats0])
            if app.size < 10:
                raise InputError(f"fewer than 10 particles found with diameter_px {d:g} in the first frames")
            self.surface, self.species_model = surface, learn_species(app)
            self._start_linking()
            return
        if isinstance(surface, str):
            surface = surface_from_positions([f[:, :2] for f in feats0], self.shape, d)
        else:
            check_surface_in_frame(surface, self.shape)
        # species threshold learned from the first frames, within the band
        app = []
        for f in feats0:
            xs, zs = surface.to_surface(f[:, 0], f[:, 1])
            sel = (zs > -p.depth * d) & (zs < p.above * d)
            app.append(f[sel, 3])
        app = np.concatenate(app)
        if app.size < 10:
            raise InputError("no particles found in the flowing layer below the surface "
                             "(check surface and diameter_px)")
        self.surface = surface
        self.species_model = learn_species(app)
        if isinstance(self.labeller, ThresholdLabeller):
            pairs = [(self._images[i], f) for i, f in self._pending if i in self._images]
            self.species_checks = self.labeller.check(pairs, surface, (-p.depth * d, p.above * d), d,
                                                      self.species_model)
        self._start_linking()

    def _start_linking(self) -> None:
        p, d = self.p, self.p.diameter_px
        zmin, zmax = (-self.shape[0] - d, d) if self.image_frame else (-p.depth * d, p.above * d)
        self.linker = StreamLinker(LinkParams(d, search_range=p.search_range, min_length=p.min_length,
                                              memory=p.memory, predict=p.predict), self.surface, zmin, zmax)
        pending, self._pending = self._pending, []
        self._n_first = len(pending)
        for i, f in pending:
            self._handle(i, f)
        if not self.labeller.keeps_images:
            self._images.clear()

    def _adopt_setup(self, feats0=None) -> None:
        """Set up from ``preset`` (the video's first frames, elsewhere); with ``preset.follow``
        at once (a later segment: every frame in the band, which starts ``preset.offset0``
        above the reference surface)."""
        pre = self._preset
        self.surface, self.species_model, self.species_checks = pre.surface, pre.species_model, pre.checks
        if pre.follow:
            self._cur_offset = float(pre.offset0)
            self._states[0] = (self._cur_offset, 0.0, 0)
        self._start_linking()

    @property
    def setup(self):
        """What the first frames set up (:class:`ptv.parallel.Setup`), for Trackers of later segments."""
        return Setup(self.surface, self.species_model, self.species_checks)

    def adopt(self, setup, frames, offsets, n_rows: int) -> None:
        """Take the results of segments tracked elsewhere (:mod:`ptv.parallel`): the set-up, the
        handled frames with their surface heights and the number of rows sent to the sink;
        the Tracker is then closed (:meth:`meta` and :meth:`table` work as after :meth:`close`)."""
        self.surface, self.species_model, self.species_checks = setup.surface, setup.species_model, setup.checks
        self.frames, self.offsets = [int(i) for i in frames], [float(o) for o in offsets]
        self.n_rows = int(n_rows)
        self.closed = True

    def _handle(self, i: int, f: np.ndarray) -> None:
        """One located frame: follow the surface, keep the band, label species, link; pass on
        the rows the linker releases."""
        p, d, surface = self.p, self.p.diameter_px, self.surface
        if self.image_frame:  # no surface to follow, no band
            self.frames.append(i)
            self.offsets.append(0.0)
            data = self.labeller.frame_data(self._images.pop(i, None), f, self.species_model)
            for rows in self.linker.feed_array(i, f[:, :2], data):
                self._emit(rows)
            return
        cur = surface.shifted(-self._cur_offset / math.cos(surface.alpha))
        xs, zs = cur.to_surface(f[:, 0], f[:, 1])
        keep = (zs > -p.depth * d) & (zs < p.above * d) & (xs > -p.above * d) & (xs < surface.length + p.above * d)
        f = f[keep]
        off = surface_offset(f[:, 0], f[:, 1], surface, d)
        self.frames.append(i)
        self.offsets.append(off)
        if len(self.offsets) >= 10 and len(self.offsets) % 10 == 0:
            v, _, c = fit_rise(self.frames[-200:], self.offsets[-200:])
            if math.isfinite(v):
                self._rise = v
                self._cur_offset = c + v * i
        self.linker.grid.surface = cur
        img = self._images.pop(i, None)  # (held for this frame only)
        data = self.labeller.frame_data(img, f, self.species_model)
        for rows in self.linker.feed_array(i, f[:, :2], data):
            self._emit(rows)
        self._states[len(self.frames)] = (self._cur_offset, self._rise, i)

    def _emit(self, rows: np.ndarray) -> None:
        if len(rows):
            self.n_rows += len(rows)
            if self._sink is not None:
                self._sink(rows)
            else:
                self._rows.append(rows)

    def strips_for(self, i: int) -> list:
        """The band's strips where the surface will be at frame ``i``, the next frame to
        locate: the estimate as it stood LAG frames earlier (:mod:`ptv.parallel.stream`: so the band
        does not depend on timing), moved on at its rise; the previous strips if that band
        leaves the frame.  Call once per frame, in frame order, after set-up.  None (the whole
        frame) in the image frame."""
        if self.image_frame:
            return None
        p, d, surface = self.p, self.p.diameter_px, self.surface
        # the k-th frame after set-up is located once frame k - LAG is handled (ptv.parallel.stream), so
        # the first n_first + k - LAG + 1 frames are handled; the set-up frames at least
        k = self._calls
        self._calls += 1
        n = self._n_first + max(0, k - LAG + 1)
        off0, v, last = self._states.pop(n) if n > self._n_first else self._states[n]
        s = surface.shifted(-(off0 + v * max(0, i - last)) / math.cos(surface.alpha))
        try:
            st = _strips_for(s, self.shape, d, p.depth, p.above + 1)
        except InputError:
            if self._last_strips is None:
                raise
            return self._last_strips
        self._last_strips = st
        return st

    def close(self) -> None:
        """Flush the linker (the last frames' rows); set up first if fewer than ``n_setup``
        frames came.  Raises :class:`InputError` if nothing could be tracked."""
        if self.closed:
            return
        if not self.ready:
            if not self._pending:
                raise InputError("no frames to track")
            self._setup()
        for rows in self.linker.close_array():
            self._emit(rows)
        self.closed = True
        if self.n_rows == 0:
            raise InputError(f"no particles could be tracked with diameter_px {self.p.diameter_px:g}")

    # -- results --------------------------------------------------------------------
    def raw_rows(self) -> np.ndarray:
        """The released rows kept in memory (no ``sink``): ``(n, 6)`` float array."""
        return np.concatenate(self._rows) if self._rows else np.zeros((0, 6))

    def meta(self, fps=None, px_size=None, frame_step: int = 1, video: str | None = None,
             max_lag: float | None = None) -> dict:
        """The tracking summary (``kinematics.json``'s tracking part, :func:`tracking_summary`)."""
        return tracking_summary(self, fps, px_size, frame_step, video, max_lag)

    def species_summary(self) -> dict:
        """``kinematics.json["species_model"]``: the labeller's summary (the classifier's
        ``to_dict`` with the labelling cadence, or the threshold model with its checks)."""
        return self.labeller.summary(self.species_model, self.species_checks)

    def close_gaps(self, blocks, frame_step: int = 1) -> int:
        """Join the tracks of beads missed for up to ``params.close_gaps`` frames
        (:mod:`ptv.gaps`), from every block of released rows once, before
        :meth:`track_labels`; returns the number of joins (0 when off)."""
        if self.p.close_gaps <= 0:
            return 0
        ends = TrackEnds()
        for raw in blocks:
            ends.add(raw)
        self.gap_map, self.n_gaps_closed = join_map(ends, self.p.close_gaps, RADIUS_D * self.p.diameter_px,
                                                    frame_step)
        return self.n_gaps_closed

    def track_labels(self, raw: np.ndarray) -> None:
        """Accumulate the released rows' labels per track (call on every block of rows once,
        before :meth:`table`)."""
        self.labeller.accumulate(relabel(raw, self.gap_map))

    def table(self, raw: np.ndarray, meta: dict) -> pd.DataFrame:
        """Released rows -> the tracks table (:func:`rows_table`), each track with its species."""
        raw, sm, p_light = self.labeller.species_of(relabel(raw, self.gap_map), self.species_model)
        return rows_table(raw, meta, self.surface, sm, p_light, float(self.frames[0]))

    def tracks(self, fps=None, px_size=None, frame_step: int = 1) -> pd.DataFrame:
        """Close and return the tracks table; ``DataFrame.attrs["heapseg"]`` holds :meth:`meta`."""
        self.close()
        raw = self.raw_rows()
        self.close_gaps([raw], frame_step)
        self.track_labels(raw)
        meta = self.meta(fps, px_size, frame_step)
        t = self.table(raw, meta)
        meta["species_model"] = self.species_summary()  # (with the rows of unlabelled tracks dropped)
        t.attrs["heapseg"] = meta
        return t



def _species_column(is_bright: np.ndarray, bright: str, dark: str) -> pd.Categorical:
    """``bright`` where ``is_bright`` else ``dark``, as a Categorical of the sorted names (built
    from codes: no string per row)."""
    cats = sorted({bright, dark})
    codes = np.where(is_bright, cats.index(bright), cats.index(dark)).astype(np.int8)
    return pd.Categorical.from_codes(codes, categories=cats)



def _rise_px(meta: dict) -> float:
    """The rise velocity of ``meta`` back in px/frame (0 if unknown)."""
    v = meta.get("rise_velocity")
    if v is None or not math.isfinite(float(v)):
        return 0.0
    if meta.get("units") == "m,s":
        return float(v) / float(meta["px_size"]) / float(meta["fps"])
    return float(v)



def _units(fps, px_size):
    if fps is not None:
        check_positive(fps, "fps")
    if px_size is not None:
        check_positive(px_size, "px_size")
    if (fps is None) != (px_size is None):
        raise InputError("give both fps and px_size (SI units) or neither (pixels and frames)")
    si = fps is not None
    return si, (float(px_size) if si else 1.0), (1.0 / float(fps) if si else 1.0)


@dataclass(frozen=True)
class Setup:
    """What a :class:`Tracker` learns on the first frames, for the Trackers of later segments.

    Parameters
    ----------
    surface : Surface
        The reference free surface.
    species_model : SpeciesModel
        The appearance threshold learned on the first frames.
    checks : dict, optional
        The species checks made without references.
    follow : bool
        The segment starts later in the video: every frame is located in the band.
    offset0 : float
        Pixels the surface is above the reference where the segment starts (:func:`find_offset`).
    """

    surface: object
    species_model: object
    checks: dict | None = None
    follow: bool = False
    offset0: float = 0.0


def tracking_summary(tr: Tracker, fps=None, px_size=None, frame_step: int = 1, video: str | None = None,
                     max_lag: float | None = None) -> dict:
    """The tracking summary of a closed :class:`Tracker` (``kinematics.json``'s tracking part).

    The surface, the rise fitted on all frames, units and the species model.

    Parameters
    ----------
    tr : Tracker
        A closed tracker.
    fps, px_size : float, optional
        Frame rate (1/s) and pixel size (m/px): both given -> SI units.
    frame_step : int
        Frames of the file between two tracked frames.
    video : str, optional
        The video's path, recorded.
    max_lag : float, optional
        Longest MSD lag for D, seconds.

    Returns
    -------
    dict
    """
    si, Lu, Tu = _units(fps, px_size)
    s = tr.surface
    d = tr.p.diameter_px
    v_px, v_err, _ = fit_rise(tr.frames, tr.offsets)
    return {"units": "m,s" if si else "px,frame", "alpha_deg": s.alpha_deg, "surface": s.points,
            "surface_L": s.length * Lu, "diameter": d * Lu, "diameter_px": float(d),
            "fps": fps, "px_size": px_size, "frame_step": int(frame_step),
            "rise_velocity": v_px * Lu / Tu if math.isfinite(v_px) else float("nan"),
            "rise_velocity_err": v_err * Lu / Tu if math.isfinite(v_err) else float("nan"),
            "vertical_rise_velocity": v_px / math.cos(s.alpha) * Lu / Tu if math.isfinite(v_px) else float("nan"),
            "n_frames": len(tr.frames), "species_model": tr.species_summary(),
            "video": video,
            # the feed-zone edge's slide along the surface (ptv.surface.to_rising_frame)
            "xs_drift": slide_rate(v_px if math.isfinite(v_px) else 0.0, s) * Lu / Tu,
            "max_lag_s": max_lag, "frame": "image" if tr.image_frame else "surface",
            "close_gaps": {"max_gap": int(tr.p.close_gaps), "joined": int(tr.n_gaps_closed)}}


def rows_table(raw: np.ndarray, meta: dict, surface: Surface, model, p_light, frame0: float) -> pd.DataFrame:
    """Released rows -> the tracks table (:data:`TRACK_COLUMNS`).

    Image x, y (px); the rising surface frame xs, zs (z = 0 on the surface, rising at v_r';
    output units); the species name, its confidence and P(light).

    Parameters
    ----------
    raw : ndarray
        ``(n, 6)`` rows ``frame, particle, x, y, is_bright_species, species_conf``.
    meta : dict
        The tracking summary (:func:`tracking_summary`): units, pixel size, rise.
    surface : Surface
        The reference surface.
    model : SpeciesModel
        Names of the bright and dark species.
    p_light : ndarray
        P(light) per row.
    frame0 : float
        The first tracked frame (the rising frame's origin in time).

    Returns
    -------
    DataFrame
    """
    Lu = float(meta["px_size"]) if meta.get("px_size") else 1.0
    v = _rise_px(meta)
    xs, zs = to_rising_frame(raw[:, 2], raw[:, 3], raw[:, 0], surface, v, -v * frame0)
    if meta.get("frame") == "image":  # no surface frame without a heap
        xs = zs = np.full(len(raw), np.nan)
    return pd.DataFrame({"frame": raw[:, 0].astype(np.int64), "particle": raw[:, 1].astype(np.int64),
                         "x": raw[:, 2], "y": raw[:, 3], "xs": xs * Lu, "zs": zs * Lu,
                         "species": _species_column(raw[:, 4] > 0.5, model.bright, model.dark),
                         "species_conf": raw[:, 5].astype(np.float32),
                         "p_light": np.asarray(p_light, np.float32)})
