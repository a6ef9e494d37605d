"""Tracking a heap video: the notebook API and ``heap-ptv track``.

- :class:`Tracker` follows the surface, keeps the band below it, labels species and links,
  frame by frame (frames or located features fed in order);
- :func:`track_frames` runs one over a video and returns the tracks table;
- :func:`kinematics` turns a tracks table into a :class:`ptv.fields.Kinematics`;
- :func:`track` is the writer: the same, streamed, into a folder (``tracks.parquet``,
  ``field.csv``, ``profiles.csv``, ``diffusion.csv``, ``kinematics.json``, figures).

Streaming: a thread of the main process decodes the video once, sequentially, into a
small ring of shared frames; worker processes band-pass and locate them (in strips
of a band around the current surface, :mod:`ptv.stream`); the main process feeds the
features to the :class:`Tracker`, whose released rows :func:`track` appends to a
temporary file as they come.  At most the ring's frames are in flight, so memory does
not grow with the number of frames.
"""

from __future__ import annotations

import json
import math
import sys
from contextlib import closing
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from heapseg.errors import InputError, check_positive
from heapseg.geometry import Surface
from heapseg.io import output_dir, write_json

from .fields import Bins, FieldAccumulator, Kinematics, kinematics_from
from .frames import open_video
from .link import LinkParams, StreamLinker
from .locate import LocateParams, band_strips, label_species, learn_species, locate_array
from .stream import locate_stream
from .surface import check_surface_in_frame, detect_surface, fit_rise, slide_rate, surface_offset, to_rising_frame

__all__ = ["TrackParams", "Tracker", "track_frames", "train_species", "kinematics", "track", "write_kinematics", "write_tracks",
           "read_tracks", "load_tracks", "rebin", "TRACK_COLUMNS"]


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
        raise InputError(f"background: cannot read image {path}")
    img = to_grey(img).astype(np.float32)
    if img.shape != tuple(shape):
        raise InputError(f"background: image is {img.shape[1]}x{img.shape[0]}, frames are {shape[1]}x{shape[0]}")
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
    classifier : ptv.species.SpeciesClassifier, optional
        Reference-trained species classifier (:func:`ptv.species.train_from_references`):
        the band's beads of every ``label_every``-th frame are labelled with it
        (:func:`ptv.species.label_positions`) and every row of a track gets the track's
        label (the mean log-odds of ``p_light`` over its labelled rows, :meth:`track_labels`).  None:
        the appearance threshold learned on the first frames, checked by
        :func:`ptv.species.learn_unsupervised` (one :class:`SpeciesWarning` line when the
        classes do not separate or disagree with ``c0``).
    c0 : float, optional
        Light fraction of the feed, for the check without references.
    label_every : int
        Label every k-th frame (with a ``classifier``); ``k <= min_length`` puts a
        labelled frame in every gap-free track.
    preset : ptv.segments.Setup, optional
        The set-up (surface, species model, checks) of another Tracker on the video's first
        frames (:mod:`ptv.segments`): used instead of detecting and learning it here; with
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
                 preset=None):
        self.p = params
        self.lp = LocateParams(params.diameter_px, polarity=params.polarity)
        self.shape = tuple(shape)
        if not isinstance(surface, (str, Surface)):
            surface = Surface.from_points(surface)
        if isinstance(surface, str) and surface != "auto":
            raise InputError(f"surface must be (x0, y0, x1, y1) or 'auto', got {surface!r}")
        self._surface_arg = surface
        self.background = background
        self.n_setup = max(1, int(n_setup))
        self._sink = sink
        self._rows: list[np.ndarray] = []
        self._pending: list[tuple[int, np.ndarray]] = []
        self.surface: Surface | None = None
        self.species_model = None
        self.classifier = classifier
        self.c0 = c0
        self.label_every = max(1, int(label_every))
        self.species_checks = None
        self._images: dict = {}  # frame -> grey image, for the species features (popped when handled)
        self._pl_sum = np.zeros(0)  # per particle: summed log-odds of p_light and labelled rows (track_labels)
        self._pl_n = np.zeros(0)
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
        self._preset = preset
        if preset is not None and preset.follow:
            self._adopt_setup()

    # -- state --------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """Set up (surface and species model known): later frames are located in the band."""
        return self.linker is not None

    @property
    def n_links(self) -> int:
        return self.linker.n_links if self.linker is not None else 0

    # -- feeding ------------------------------------------------------------------
    def locate(self, i: int, img: np.ndarray) -> np.ndarray:
        """Features ``(n, 4)`` (x, y, mass, appearance) of frame ``i``: the whole frame
        while setting up, then the band's strips (:meth:`strips_for`)."""
        if img.shape != self.shape:
            raise InputError(f"frame {i} is {img.shape[1]}x{img.shape[0]}, expected {self.shape[1]}x{self.shape[0]}")
        strips = self.strips_for(i) if self.ready else None
        return locate_array(img, self.lp, background=self.background, strips=strips)

    def wants_image(self, i: int) -> bool:
        """Whether frame ``i``'s image is needed for the species labels (safe from another thread)."""
        return self.classifier is not None and i % self.label_every == 0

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
        if self._preset is not None:  # set up on the video's first frames elsewhere (ptv.segments)
            self._adopt_setup()
            return
        surface = self._surface_arg
        if isinstance(surface, str):
            surface = detect_surface([f[:, :2] for f in feats0], self.shape, d)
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
        if self.classifier is None:
            self._check_unsupervised(feats0)
        self._start_linking()

    def _start_linking(self) -> None:
        p, d = self.p, self.p.diameter_px
        self.linker = StreamLinker(LinkParams(d, search_range=p.search_range, min_length=p.min_length,
                                              predict=p.predict), self.surface, -p.depth * d, p.above * d)
        pending, self._pending = self._pending, []
        self._n_first = len(pending)
        for i, f in pending:
            self._handle(i, f)
        if self.classifier is None:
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
        """What the first frames set up (:class:`ptv.segments.Setup`), for Trackers of later segments."""
        from .segments import Setup

        return Setup(self.surface, self.species_model, self.species_checks)

    def adopt(self, setup, frames, offsets, n_rows: int) -> None:
        """Take the results of segments tracked elsewhere (:mod:`ptv.segments`): the set-up, the
        handled frames with their surface heights and the number of rows sent to the sink;
        the Tracker is then closed (:meth:`meta` and :meth:`table` work as after :meth:`close`)."""
        self.surface, self.species_model, self.species_checks = setup.surface, setup.species_model, setup.checks
        self.frames, self.offsets = [int(i) for i in frames], [float(o) for o in offsets]
        self.n_rows = int(n_rows)
        self.closed = True

    def _check_unsupervised(self, feats0) -> None:
        """Without references: :func:`ptv.species.learn_unsupervised` on the set-up frames' band
        beads (separation of the two appearance classes; the labelled light fraction near the
        inlet, x_s < 0.2 L, against ``c0``), and the same c0 check of the threshold labels that
        are used; one :class:`ptv.species.SpeciesWarning` line when a check fails."""
        import warnings

        from .species import SpeciesWarning, features_at, learn_unsupervised

        p, d, s = self.p, self.p.diameter_px, self.surface
        fs, inlet, app = [], [], []
        for (i, f) in self._pending:
            img = self._images.get(i)
            if img is None:
                continue
            xs, zs = s.to_surface(f[:, 0], f[:, 1])
            sel = (zs > -p.depth * d) & (zs < p.above * d) & (xs > 0) & (xs < s.length)
            fs.append(features_at(img, f[sel, 0], f[sel, 1], d))
            inlet.append(xs[sel] < 0.2 * s.length)
            app.append(f[sel, 3])
        if not fs:
            return
        fs, inlet, app = np.concatenate(fs), np.concatenate(inlet), np.concatenate(app)
        try:
            _, checks = learn_unsupervised(fs, c0=self.c0, near_inlet=inlet if inlet.any() else None,
                                           diameter_px=d, warn=False)
        except InputError as exc:  # too few beads: nothing to check
            self.species_checks = {"ok": None, "problems": [str(exc)]}
            return
        checks = {k: v for k, v in checks.items()}
        # the labels actually used: the appearance threshold (brighter = light)
        problems = [q for q in checks["problems"] if not q.startswith("which class is light")]
        if self.c0 is not None and inlet.any():
            frac = float(np.mean(app[inlet] > self.species_model.threshold))
            tol = max(0.06, 3.0 * math.sqrt(self.c0 * (1 - self.c0) / int(inlet.sum())))
            checks["threshold_light_fraction"] = frac
            if abs(frac - self.c0) > tol:
                problems.append(f"the threshold labels' light fraction near the inlet {frac:.2f} disagrees with "
                                f"c0 {self.c0:.2f} (tolerance {tol:.2f})")
        checks["warning"] = None
        if problems:
            checks["warning"] = ("species labels without references may be wrong: " + "; ".join(problems)
                                 + "; give pure heavy/light reference images (--heavy-ref/--light-ref)")
            warnings.warn(checks["warning"], SpeciesWarning, stacklevel=2)
        self.species_checks = checks

    def _handle(self, i: int, f: np.ndarray) -> None:
        """One located frame: follow the surface, keep the band, label species, link; pass on
        the rows the linker releases."""
        p, d, surface = self.p, self.p.diameter_px, self.surface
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
        if self.classifier is not None:
            if img is not None:  # a labelled frame: p_light and its confidence per bead
                from .species import label_positions

                _, conf, pl = label_positions(img, f[:, 0], f[:, 1], self.classifier)
                data = np.c_[pl, np.round(conf, 4)]
            else:
                data = np.full((len(f), 2), np.nan)
        else:
            _, conf = label_species(f[:, 3], self.species_model)
            is_bright = (f[:, 3] > self.species_model.threshold).astype(float)
            data = np.c_[is_bright, np.round(conf, 4)]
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
        locate: the estimate as it stood LAG frames earlier (:mod:`ptv.stream`: so the band
        does not depend on timing), moved on at its rise; the previous strips if that band
        leaves the frame.  Call once per frame, in frame order, after set-up."""
        p, d, surface = self.p, self.p.diameter_px, self.surface
        # the k-th frame after set-up is located once frame k - LAG is handled (ptv.stream), so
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
        """The tracking summary (``kinematics.json``'s tracking part): surface, rise fitted on
        all frames, units, species model; ``max_lag`` (s) bounds the MSD lags of D."""
        si, Lu, Tu = _units(fps, px_size)
        s = self.surface
        d = self.p.diameter_px
        v_px, v_err, _ = fit_rise(self.frames, self.offsets)
        return {"units": "m,s" if si else "px,frame", "alpha_deg": s.alpha_deg, "surface": s.points,
                "surface_L": s.length * Lu, "diameter": d * Lu, "diameter_px": float(d),
                "fps": fps, "px_size": px_size, "frame_step": int(frame_step),
                "rise_velocity": v_px * Lu / Tu if math.isfinite(v_px) else float("nan"),
                "rise_velocity_err": v_err * Lu / Tu if math.isfinite(v_err) else float("nan"),
                "vertical_rise_velocity": v_px / math.cos(s.alpha) * Lu / Tu if math.isfinite(v_px) else float("nan"),
                "n_frames": len(self.frames), "species_model": self._species_summary(),
                "video": video,
                # the feed-zone edge's slide along the surface (ptv.surface.to_rising_frame)
                "xs_drift": slide_rate(v_px if math.isfinite(v_px) else 0.0, s) * Lu / Tu,
                "max_lag_s": max_lag}

    def _species_summary(self) -> dict:
        """``kinematics.json["species_model"]``: the classifier's :meth:`to_dict` (``cv_accuracy``,
        bead counts, reliability table) with the labelling cadence, or the threshold model with
        the unsupervised checks."""
        if self.classifier is not None:
            out = self.classifier.to_dict()
            n_lab = int((self._pl_n > 0).sum())
            out.update(label_every=self.label_every, labels="per track: mean log-odds of p_light over its labelled rows",
                       tracks_labelled=n_lab, rows_dropped_unlabelled=int(getattr(self, "_n_unlabelled", 0)))
            return out
        out = {"kind": "threshold", **self.species_model.to_dict()}
        if self.species_checks is not None:
            out["checks"] = self.species_checks
            out["warning"] = self.species_checks.get("warning")
        return out

    def track_labels(self, raw: np.ndarray) -> None:
        """Accumulate the released rows' ``p_light`` per track (with a ``classifier``; call on
        every block of rows once, before :meth:`table`)."""
        if self.classifier is None or not len(raw):
            return
        pid = raw[:, 1].astype(np.int64)
        ok = np.isfinite(raw[:, 4])
        n = int(pid.max()) + 1
        if n > len(self._pl_sum):
            self._pl_sum = np.r_[self._pl_sum, np.zeros(n - len(self._pl_sum))]
            self._pl_n = np.r_[self._pl_n, np.zeros(n - len(self._pl_n))]
        # a track's p_light: its rows' mean log-odds (a row shrunk towards 0.5 as atypical does
        # not drag a track whose other rows are sure; consistently unsure rows stay unsure)
        pr = np.clip(raw[ok, 4], 1e-6, 1 - 1e-6)
        self._pl_sum += np.bincount(pid[ok], np.log(pr / (1 - pr)), minlength=len(self._pl_sum))
        self._pl_n += np.bincount(pid[ok], minlength=len(self._pl_n))

    def table(self, raw: np.ndarray, meta: dict) -> pd.DataFrame:
        """Released rows -> the tracks table (:data:`TRACK_COLUMNS`): image x, y (px), the
        rising surface frame xs, zs (z = 0 on the surface, rising at v_r'; output units), the
        species name and its confidence."""
        s, sm = self.surface, self.species_model
        Lu = float(meta["px_size"]) if meta.get("px_size") else 1.0
        v = _rise_px(meta)
        f0 = float(self.frames[0])
        if self.classifier is not None:  # one label per track: the mean log-odds of its labelled rows
            pid = raw[:, 1].astype(np.int64)
            n = self._pl_n[pid] if len(self._pl_n) else np.zeros(len(raw))
            seen = n > 0
            self._n_unlabelled = getattr(self, "_n_unlabelled", 0) + int((~seen).sum())
            raw, pid = raw[seen], pid[seen]
            pl = 1.0 / (1.0 + np.exp(-self._pl_sum[pid] / self._pl_n[pid]))
            raw = raw.copy()
            raw[:, 4] = pl > 0.5
            raw[:, 5] = np.round(np.where(pl > 0.5, pl, 1 - pl), 4)
            sm = replace(sm, bright="light", dark="heavy")
            p_light = pl
        else:  # the threshold's posterior (not calibrated: the species_model checks say so)
            p_light = np.where((raw[:, 4] > 0.5) == (sm.bright == "light"), raw[:, 5], 1 - raw[:, 5])
        xs, zs = to_rising_frame(raw[:, 2], raw[:, 3], raw[:, 0], s, v, -v * f0)
        return pd.DataFrame({"frame": raw[:, 0].astype(np.int64), "particle": raw[:, 1].astype(np.int64),
                             "x": raw[:, 2], "y": raw[:, 3], "xs": xs * Lu, "zs": zs * Lu,
                             "species": _species_column(raw[:, 4] > 0.5, sm.bright, sm.dark),
                             "species_conf": raw[:, 5].astype(np.float32),
                             "p_light": np.asarray(p_light, np.float32)})

    def tracks(self, fps=None, px_size=None, frame_step: int = 1) -> pd.DataFrame:
        """Close and return the tracks table; ``DataFrame.attrs["heapseg"]`` holds :meth:`meta`."""
        self.close()
        raw = self.raw_rows()
        self.track_labels(raw)
        meta = self.meta(fps, px_size, frame_step)
        t = self.table(raw, meta)
        meta["species_model"] = self._species_summary()  # (with the rows of unlabelled tracks dropped)
        t.attrs["heapseg"] = meta
        return t


def _species_column(is_bright: np.ndarray, bright: str, dark: str) -> pd.Categorical:
    """``bright`` where ``is_bright`` else ``dark``, as a Categorical of the sorted names (built
    from codes: no string per row)."""
    cats = sorted({bright, dark})
    codes = np.where(is_bright, cats.index(bright), cats.index(dark)).astype(np.int8)
    return pd.Categorical.from_codes(codes, categories=cats)


#: columns of the tracks table (trackpy's frame, particle, x, y; heapseg's surface frame and species)
TRACK_COLUMNS = ["frame", "particle", "x", "y", "xs", "zs", "species", "species_conf", "p_light"]


def _rise_px(meta: dict) -> float:
    """The rise velocity of ``meta`` back in px/frame (0 if unknown)."""
    v = meta.get("rise_velocity")
    if v is None or not math.isfinite(float(v)):
        return 0.0
    if meta.get("units") == "m,s":
        return float(v) / float(meta["px_size"]) / float(meta["fps"])
    return float(v)


def _daemonic() -> bool:
    import multiprocessing as mp

    return bool(mp.current_process().daemon)


def _run(video, tracker: Tracker, workers: int, progress: bool = True) -> Tracker:
    """Stream ``video`` through ``tracker``: the first frames in this process, the rest
    decoded by one thread and located by ``workers`` processes (:mod:`ptv.stream`)."""
    from tqdm import tqdm

    mi, tqdm.monitor_interval = tqdm.monitor_interval, 0  # no monitor thread: with one, forking the
    try:                                                  # workers would not be safe (ptv.stream)
        bar = tqdm(total=len(video), desc="tracking", unit="frame", file=sys.stderr,
                   disable=None if progress else True)
    finally:
        tqdm.monitor_interval = mi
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
        from .frames import FrameRange, to_grey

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
                 above: float = 2.0, polarity: str = "bright", background=None, workers: int = 2,
                 search_range: float | None = None, min_length: int = 3, progress: bool = False,
                 params: TrackParams | None = None, heavy_ref=None, light_ref=None, c0: float | None = None,
                 label_every: int = 3) -> pd.DataFrame:
    """Locate and link the particles of a heap video: the tracks table, in memory.

    Parameters
    ----------
    video : path-like, Video, or sequence of images
        A video file / TIFF stack / ``.cine`` / folder of images, an opened
        :class:`ptv.frames.Video`, or frames in memory (``(n, rows, cols)`` array).
    diameter_px : float
        Particle diameter, pixels.
    surface : "auto" or (x0, y0, x1, y1)
        The free surface at the first frame, upstream (feed-zone) point first.
    fps, px_size : float, optional
        Frame rate (1/s) and pixel size (m/px): both given -> ``xs, zs`` in metres.
    frames : str, optional
        ``"A:B[:S]"`` of a video file.
    depth, above : float
        The band analysed: ``depth`` diameters below the surface to ``above`` above it.
    polarity : {"bright", "dark", "both"}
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
                              background=background if not isinstance(background, np.ndarray) else None)
    _check_length(v, p)
    bg = background if isinstance(background, np.ndarray) else _load_background(p.background, v.shape)
    if bg is not None and bg.shape != tuple(v.shape):
        raise InputError(f"background: image is {bg.shape[1]}x{bg.shape[0]}, frames are {v.shape[1]}x{v.shape[0]}")
    bg = None if bg is None else bg.astype(np.float32)
    clf = train_species(heavy_ref, light_ref, p, bg)
    tr = _run(v, Tracker(p, v.shape, surface, background=bg, classifier=clf, c0=c0, label_every=label_every),
              p.workers, progress)
    t = tr.tracks(fps, px_size, v.range.step)
    t.attrs["heapseg"]["video"] = str(getattr(v, "path", "")) or None
    return t


def train_species(heavy_ref, light_ref, params: TrackParams, background=None):
    """The reference-trained species classifier for a video tracked with ``params``
    (:func:`ptv.species.train_from_references`: the references' beads located with the video's
    locator settings, minus the video's background when the references have its size); None
    without references.  Both or neither must be given."""
    if heavy_ref is None and light_ref is None:
        return None
    if heavy_ref is None or light_ref is None:
        raise InputError("give both heavy_ref and light_ref (pure heavy and pure light reference images) or neither")
    from .species import _ref_frames, train_from_references

    h, lt = _ref_frames(heavy_ref, 10), _ref_frames(light_ref, 10)
    if not h or not lt:
        raise InputError("heavy_ref/light_ref: a reference has no frames")
    bg = background
    if bg is not None and any(fr.shape != bg.shape for fr in h + lt):
        bg = None  # references of another size (e.g. the deposit's): located without it
    d = params.diameter_px
    return train_from_references(h, lt, d, locate_params=LocateParams(d, polarity=params.polarity), background=bg)


def _check_length(video, p: TrackParams) -> None:
    if len(video) < max(3, p.min_length):
        raise InputError(f"frames: need at least {max(3, p.min_length)} frames to link and measure "
                         f"velocities, got {len(video)}")


def _units(fps, px_size):
    if fps is not None:
        check_positive(fps, "fps")
    if px_size is not None:
        check_positive(px_size, "px_size")
    if (fps is None) != (px_size is None):
        raise InputError("give both fps and px_size (SI units) or neither (pixels and frames)")
    si = fps is not None
    return si, (float(px_size) if si else 1.0), (1.0 / float(fps) if si else 1.0)


# --- kinematics from tracks --------------------------------------------------------

def kinematics(tracks: pd.DataFrame, bins: Bins = Bins(), meta: dict | None = None,
               max_lag: float | None = None) -> Kinematics:
    """Fields, profiles, delta, k, q, rise and D (paper §3) of a tracks table, in memory.

    Parameters
    ----------
    tracks : DataFrame
        From :func:`track_frames` (or :func:`load_tracks`): ``frame, particle, xs, zs``.
    bins : Bins
        Bin sizes, diameters.
    meta : dict, optional
        The tracking summary (``units``, ``diameter``, ``surface_L``, ``fps``,
        ``frame_step``); default ``tracks.attrs["heapseg"]``.
    max_lag : float, optional
        Longest lag of the mean-square displacement used for D, seconds (needs ``fps``);
        default: up to 256 frames, until MSD/(2 dt) levels off (:mod:`ptv.fields`).

    Returns
    -------
    Kinematics
        ``summary`` is what ``kinematics.json`` holds (the tracking summary, the
        measured kinematics, ``n_tracks``, ``bins``, units); ``field``, ``profiles``,
        ``diffusion``... the tables.
    """
    meta = meta if meta is not None else tracks.attrs.get("heapseg")
    if meta is None:
        raise InputError("tracks carry no tracking summary (attrs['heapseg']): pass meta=, or use "
                         "heapseg.ptv.compute_kinematics(tracks, d, dt, bins)")
    if max_lag is not None:  # seconds: the longest MSD lag for D (ptv.fields)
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


def write_kinematics(folder, kin: Kinematics) -> None:
    """``field.csv, profiles.csv, diffusion.csv, kinematics.json, kinematics.png,
    diffusion.png`` of ``kin`` into ``folder`` (not atomically: see :func:`heapseg.io.output_dir`)."""
    from .plot import plot_diffusion, plot_kinematics

    folder = Path(folder)
    kin.field.drop(columns=["ix", "iz"], errors="ignore").to_csv(folder / "field.csv", index=False)
    kin.profiles.to_csv(folder / "profiles.csv", index=False)
    kin.diffusion.to_csv(folder / "diffusion.csv", index=False)
    write_json(folder / "kinematics.json", kin.summary)
    _plot_both(kin, kin.summary, folder, plot_kinematics, plot_diffusion)


def _accumulate(chunks, acc: FieldAccumulator, step: int = 1, block: int = 256, on_chunk=None, add=None) -> int:
    """Feed frame-ordered track chunks to ``acc`` (``add``, default ``acc.add``) in blocks of frames; memory flat.

    Pairs up to ``acc.max_lag`` frames apart straddle blocks, so the last
    ``max_lag`` frames of a block are kept for the next.  Returns the number of tracks.
    """
    cols = ("frame", "particle", "xs", "zs", "species")  # species: per-species MSD (ptv.fields)
    pending = None  # the columns as arrays, frame-ordered
    ids = np.zeros(0, np.int64)
    lag = acc.max_lag
    add = acc.add if add is None else add
    cats: list = []  # categorical species: carried as codes into these categories (no strings per row)

    def column(ch, c):
        if c not in ch.columns:
            return np.zeros(len(ch), np.int8)
        v = ch[c]
        if c == "species" and isinstance(v.dtype, pd.CategoricalDtype) and (cats is not None):
            lut = np.array([cats.index(x) if x in cats else (cats.append(x) or len(cats) - 1)
                            for x in v.cat.categories] + [-1], np.int16)
            return lut[v.cat.codes.to_numpy()]
        return v.to_numpy()

    def frame_of(arrays):
        d = dict(zip(cols, arrays))
        if d["species"].dtype == np.int16:
            d["species"] = pd.Categorical.from_codes(d["species"], cats)
        return pd.DataFrame(d)

    for ch in chunks:
        if on_chunk is not None:
            on_chunk(ch)
        a = [column(ch, c) for c in cols]
        if step != 1:
            a[0] = a[0] // step
        ids = np.union1d(ids, np.unique(a[1]))  # (unique first: hashing, then a small sort)
        pending = a if pending is None else [np.concatenate([p_, a_]) for p_, a_ in zip(pending, a)]
        while len(pending[0]):
            f = pending[0]
            lo, hi = int(f[0]), int(f[-1])
            if hi - lo < block + lag:
                break
            cut, keep = np.searchsorted(f, [lo + block + lag, lo + block])
            add(frame_of([v[:cut] for v in pending]), first=lo, stop=lo + block)
            pending = [v[keep:] for v in pending]
    if pending is not None and len(pending[0]):
        add(frame_of(pending), first=int(pending[0][0]))
    return len(ids)


def _plot_both(kin, summary, folder: Path, plot_kinematics, plot_diffusion) -> None:
    """The two figures; the second drawn in a forked process meanwhile (both cores) where
    forking is safe (no other thread in this process: not in a Jupyter kernel), else in turn.
    Matplotlib (without pyplot: :mod:`ptv.plot`) is imported before the fork, once for both."""
    import multiprocessing as mp
    import threading

    from matplotlib.backends import backend_agg  # noqa: F401
    from matplotlib import figure  # noqa: F401

    ctx = None
    if threading.active_count() == 1 and "fork" in mp.get_all_start_methods():
        ctx = mp.get_context("fork")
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


# --- the tracks file ------------------------------------------------------------------

TRACKS_FILE = "tracks.parquet"


def _tracks_schema(species: list[str]):
    import pyarrow as pa

    return pa.schema([("frame", pa.int64()), ("particle", pa.int64()), ("x", pa.float64()),
                      ("y", pa.float64()), ("xs", pa.float64()), ("zs", pa.float64()),
                      ("species", pa.dictionary(pa.int8(), pa.string())), ("species_conf", pa.float32()),
                      ("p_light", pa.float32())])


class TracksWriter:
    """``tracks.parquet`` written chunk by chunk (one row group each; zstd): memory flat."""

    def __init__(self, path):
        self.path = Path(path)
        self._w = None

    def write(self, chunk: pd.DataFrame) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(chunk[TRACK_COLUMNS], preserve_index=False)
        table = table.cast(_tracks_schema([]))
        if self._w is None:
            self._w = pq.ParquetWriter(self.path, table.schema, compression="zstd")
        self._w.write_table(table)

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
            self._w = None


def write_tracks(path, tracks: pd.DataFrame) -> None:
    """Write a tracks table as ``tracks.parquet`` (typed columns, zstd)."""
    w = TracksWriter(path)
    try:
        for a in range(0, max(len(tracks), 1), 500_000):
            w.write(tracks.iloc[a:a + 500_000])
    finally:
        w.close()


def track(video_path, diameter_px: float, out, surface="auto", fps: float | None = None,
          px_size: float | None = None, frames: str | None = None, bins: Bins = Bins(),
          params: TrackParams | None = None, progress: bool = True, max_lag: float | None = None,
          heavy_ref=None, light_ref=None, c0: float | None = None, label_every: int = 3,
          segment_frames: int | None = None, _return_kinematics: bool = False) -> dict:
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
    surface : "auto" or (x0, y0, x1, y1)
        The free surface at the first selected frame, upstream point first.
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
        A video of more frames than this (default :data:`ptv.segments.SEGMENT_FRAMES`), or
        long enough to give each of ``params.workers`` processes a segment, is tracked in
        segments by that many processes, stitched, and resumable (:mod:`ptv.segments`);
        0: always in one stream.

    Returns
    -------
    The kinematics summary (as written to ``kinematics.json``).
    """
    check_positive(diameter_px, "diameter_px")
    _units(fps, px_size)
    video = open_video(video_path, frames)
    p = params or TrackParams(float(diameter_px))
    _check_length(video, p)
    bg = _load_background(p.background, video.shape)
    clf = train_species(heavy_ref, light_ref, p, bg)
    from . import segments as sg

    segs = sg.plan(len(video), p.workers, segment_frames)
    with output_dir(out) as tmp:
        raw_path = tmp / ".raw_tracks.npy"
        with open(raw_path, "wb") as raw:
            tr = Tracker(p, video.shape, surface, background=bg, sink=lambda rows: np.save(raw, rows),
                         classifier=clf, c0=c0, label_every=label_every)
            if segs:  # in parallel segments, stitched; resumable
                key = sg.staging_key(video_path, frames, p, segs, surface, heavy_ref=heavy_ref,
                                     light_ref=light_ref, c0=c0, label_every=label_every)
                sg.run_segments(video, video_path, frames, tr, p, segs, out, tmp, key=key, background=bg,
                                classifier=clf, c0=c0, label_every=label_every, workers=p.workers,
                                progress=progress)
            else:
                _run(video, tr, p.workers, progress)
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
            kin.summary["species_model"] = tr._species_summary()
        write_kinematics(tmp, kin)
    if segs:
        sg.clean_staging(out)
    return kin if _return_kinematics else kin.summary


def _table_again(tr: Tracker, raw_path, meta: dict):
    """The tracks table of the saved rows once more (the second pass for D), leaving the
    tracker's count of unlabelled rows as the first pass left it."""
    n = getattr(tr, "_n_unlabelled", 0)
    for a in _iter_raw(raw_path):
        yield tr.table(a, meta)
    tr._n_unlabelled = n


def _iter_raw(path, rows_per_chunk: int = 50_000):
    """Rows a :class:`Tracker` sink saved (a sequence of float arrays ``frame, particle, x, y,
    is_bright_species, species_conf``), concatenated into chunks."""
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


def _folder_files(folder) -> tuple[Path, dict]:
    folder = Path(folder)
    tp, kp = folder / TRACKS_FILE, folder / "kinematics.json"
    for f in (tp, kp):
        if not f.is_file():
            raise InputError(f"not a heap-ptv track folder (missing {f.name}): {folder}")
    try:
        meta = json.loads(kp.read_text())
    except (ValueError, OSError) as exc:
        raise InputError(f"cannot read {kp}: {exc}") from None
    return tp, meta


def read_tracks(path, columns=None) -> pd.DataFrame:
    """``tracks.parquet`` as a DataFrame (in one call)."""
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns).to_pandas()
    except (OSError, ValueError) as exc:  # pyarrow's errors derive from these
        raise InputError(f"cannot read {path}: {exc}") from None


def load_tracks(folder) -> tuple[pd.DataFrame, dict]:
    """Read ``tracks.parquet`` and ``kinematics.json`` of a ``heap-ptv track`` folder (in
    memory); the summary is also the table's ``attrs["heapseg"]`` (for :func:`kinematics`)."""
    tp, meta = _folder_files(folder)
    tracks = read_tracks(tp)
    tracks.attrs["heapseg"] = meta
    return tracks, meta


def rebin(folder, bins: Bins = Bins()) -> dict:
    """Recompute fields, profiles and ``kinematics.json`` of a track folder with other bins
    (``heap-ptv fields``); the tracks are streamed from ``tracks.parquet`` by row group."""
    import pyarrow.parquet as pq

    tp, meta = _folder_files(folder)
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
    return kin.summary
