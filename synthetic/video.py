"""High-speed videos of steady bounded-heap flow with exact ground truth.

API (for ``synthetic/__init__.py`` and ``cli.py``)::

    from heapseg.synthetic.video import HeapVideo, write_trajectories
    from heapseg.synthetic.writers import write_video

    video = HeapVideo()                      # defaults: 540x1000, 400 frames, d = 10 px,
                                             # u_s0 = 4 px/frame, delta = 80 px, k = 2.3, alpha = 20 deg
    video = HeapVideo(n_frames=200, D=0.056, sd=0.5, seed=3)  # with diffusion and segregation
    video = HeapVideo.fitting(3000, shape=(540, 640), x1=2000, D=0.056, sd=0.5)  # long: surface starts low,
                                             # wall beyond the image (slower rise); raises if it can't fit
    for img in video.frames(start=0, stop=10):   # lazy, one uint8/uint16 image at a time
        ...
    for st in video.states(0, 10):               # the particles (FrameState) without rendering
        ...
    video.surface_at(n)                          # heapseg.geometry.Surface at frame n (exact)
    truth = video.truth()                        # dict for truth.json["video"] (conventions.md keys + extras)
    truth = video.truth(realised=True)           # + "realised": D, S_D,l, S_D,h, u/u_eq3.1 measured from
                                                 #   the exact trajectories (one extra pass, ~1.5 ms/frame)
    write_trajectories(video, "out/trajectories.csv.gz")          # streamed, chunked
    write_trajectories(video, "t.csv.gz", bed="once")             # long videos: static bed rows only once
    write_video(video, "out/video.avi", "avi", trajectories="out/trajectories.csv.gz")  # one pass, atomic

Units: pixels and frames throughout (``px_size`` m/px and ``fps`` 1/s give SI,
reported under ``truth()["si"]``).  The kinematics, the inflow and the
approximations are described in :mod:`synthetic.flow`.

Definitions the truth relies on
-------------------------------
* The free surface at frame ``n`` is the frame-0 surface moved vertically up by
  ``n * vertical_rise_px_per_frame``; its ends stay in the same columns.  It is
  the top of the material: particle centres stay at ``zs <= -h/2``
  (``h = delta/round(delta/d)``, about half a diameter), so the tops of the
  topmost beads are at ``zs ≈ 0``.
* Lab-frame velocity of a flowing particle: ``u(xs, zs)`` along the surface
  tangent (eq. 3.1) and ``w(zs) + v_r'`` along its upward normal (eq. 3.2 in the
  rising frame); positions advance once per frame (forward Euler), so the
  frame-to-frame displacement is the velocity at the earlier position.  Note
  that ``xs`` of a point fixed in the lab grows by ``v_r sin(alpha)`` per frame
  because the surface origin rises vertically, not normally.
* Everything is a pure function of the parameters and ``seed``: frame ``n``'s
  kinematic noise comes from ``default_rng([seed, 1, n])``, its camera noise from
  ``default_rng([seed, 2, n])``.  ``frames(start=k)`` simulates (without
  rendering, ~1.5 ms/frame) from frame 0 and yields exactly the k-th frame.
* With the default relaxation of overlaps the realised D and S_D match the
  imposed ones within a few per cent plus sampling scatter for fresh steps
  (tau = 0, numbers in :mod:`synthetic.flow`); with velocity memory the relaxation
  cages the persistent walk and the realised D is well below the parameter (about
  -25 % at tau = 10 and -40 % at tau = 25 frames).  ``truth(realised=True)`` measures
  them; compare D with what the grains did, not with the parameter.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gzip
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from heapseg.errors import InputError, check_fraction, check_nonnegative, check_positive
from heapseg.geometry import Surface
from heapseg.io import atomic_path
from heapseg.progress import plain_bar

from .flow import FlowParams, FrameState, HeapFlow, normal_velocity, velocity
from .render import RenderStyle, check_shape, render_frame

__all__ = ["HeapVideo", "write_trajectories", "trajectory_frame", "realised_kinematics", "TRAJECTORY_COLUMNS"]

TRAJECTORY_COLUMNS = ["frame", "id", "x", "y", "species", "diameter_px", "xs", "zs", "flowing"]


def _default_surface() -> tuple:
    x0, y0, x1 = 10.0, 75.0, 990.0
    return (x0, y0, x1, y0 + (x1 - x0) * math.tan(math.radians(20.0)))


@dataclass(frozen=True)
class HeapVideo:
    """Parameters of a synthetic heap-flow video; frames and truth are generated lazily.

    Parameters
    ----------
    shape : (int, int)
        ``(height, width)`` of the frames, pixels.
    n_frames : int
        Length of the video.
    surface : (x0, y0, x1, y1)
        Free surface at frame 0, image pixels, upstream (feed-zone edge, x = 0)
        first, downstream end (the wall, x = L) second.
    diameter_px : float
        Mean bead diameter, pixels.
    size_spread : float
        Relative half-width of the uniform diameter distribution (0.1 = ±10 %).
    us_inlet : float
        Surface velocity at x = 0, u_s0, px/frame (eq. 3.1).
    delta : float
        Flowing-layer depth, px.
    k : float
        Exponential velocity-profile constant of eq. 3.1.
    D : float
        Diffusivity normal to the surface, px^2/frame (random walk, §3d).
    sd : float
        Segregation length S_D, px (eq. 3.3; light up, heavy down).
    c_light : float
        Light fraction of the inflow (and of the initial bed).
    fps : float
        Frame rate, 1/s (metadata for SI units).
    px_size : float
        Pixel size, m/px (metadata for SI units).
    heavy_material, light_material : str
        Looks of the two species (see :data:`synthetic.render.MATERIALS`).
    style : synthetic.render.RenderStyle, optional
        Camera and lighting; default ``RenderStyle.experiment()`` (blur, noise,
        uneven illumination).
    relax : bool
        Push overlapping beads apart each frame (see :mod:`synthetic.flow`).
    tau : float or None
        Correlation time of the grains' fluctuation velocity (AR(1), velocity
        memory), frames; 0 = a fresh random step every frame; ``None`` (default):
        the physical ``tau_strain / gamma_dot`` at each bead (capped at 100 frames).
    tau_strain : float
        Correlation strain used when ``tau`` is None (default 0.5).
    streamwise : float
        Streamwise fluctuation diffusivity as a multiple of ``D`` (default 0).
    warmup : int
        Frames the flow runs before the first filmed frame (default 0).  The flow starts
        from rows on a lattice, which the walk and the relaxation take some 40 frames to
        melt; until then the grains' long-lag spread is caged by it (docs/validation.md).
        ``surface`` stays the surface of the first filmed frame.
    seed : int
        Seed of everything random.
    """

    shape: tuple = (540, 1000)
    n_frames: int = 400
    surface: tuple = field(default_factory=_default_surface)
    diameter_px: float = 10.0
    size_spread: float = 0.10
    us_inlet: float = 4.0
    delta: float = 80.0
    k: float = 2.3
    D: float = 0.0
    sd: float = 0.0
    c_light: float = 0.5
    fps: float = 400.0
    px_size: float = 3.0e-4
    heavy_material: str = "steel"
    light_material: str = "ceramic"
    style: object = None
    relax: bool = True
    tau: float | None = None
    tau_strain: float = 0.5
    streamwise: float = 0.0
    seed: int = 0
    warmup: int = 0

    def __post_init__(self):
        h, w = check_shape(self.shape, minimum=16)
        object.__setattr__(self, "shape", (h, w))
        if int(self.n_frames) != self.n_frames or self.n_frames < 1:
            raise InputError(f"n_frames must be a positive integer, got {self.n_frames!r}")
        object.__setattr__(self, "surface", tuple(float(v) for v in np.asarray(self.surface, float).ravel()))
        surf = Surface.from_points(self.surface)
        if not 0.0 < surf.alpha_deg < 60.0:
            raise InputError(f"surface: the repose angle must be in (0, 60) degrees, got {surf.alpha_deg:.2f}")
        check_positive(self.diameter_px, "diameter_px")
        if not 0.0 <= self.size_spread < 0.5:
            raise InputError(f"size_spread must be in [0, 0.5), got {self.size_spread!r}")
        check_positive(self.us_inlet, "us_inlet")
        check_positive(self.k, "k")
        check_nonnegative(self.D, "D")
        check_nonnegative(self.sd, "sd")
        check_fraction(self.c_light, "c_light")
        if self.tau is not None:
            check_nonnegative(self.tau, "tau")
        check_positive(self.tau_strain, "tau_strain")
        check_nonnegative(self.streamwise, "streamwise")
        if int(self.warmup) != self.warmup or self.warmup < 0:
            raise InputError(f"warmup must be a non-negative integer of frames, got {self.warmup!r}")
        check_positive(self.fps, "fps")
        check_positive(self.px_size, "px_size")
        if check_positive(self.delta, "delta") < 2 * self.diameter_px:
            raise InputError(f"delta must be at least 2 diameters ({2 * self.diameter_px:g} px), got {self.delta!r}")
        if surf.length < 4 * self.delta:
            raise InputError(f"surface: the layer length L = {surf.length:.0f} px must be at least 4 delta")
        if self.us_inlet > 0.8 * self.diameter_px:
            raise InputError(f"us_inlet = {self.us_inlet:g} px/frame exceeds 0.8 diameters per frame")
        # the surface must be inside the image at frame 0 and stay there
        left = max(surf.x0, 0.0)
        for n in (0, self.n_frames - 1):
            y_top = float(self.surface_at(n).y_at(left))
            if not 0.5 * self.diameter_px <= y_top < h:
                fp = self.flow_params
                n_max = int((float(surf.y_at(left)) - 0.5 * self.diameter_px) / fp.rise_vertical)
                raise InputError(
                    f"n_frames: the surface (rising {fp.rise_vertical:.4f} px/frame) leaves the image "
                    f"after {max(n_max, 0)} frames; use fewer frames, a lower starting surface (HeapVideo.fitting) or a longer L")
        if self.style is not None:
            if not isinstance(self.style, RenderStyle):
                raise InputError("style must be a synthetic.render.RenderStyle")

    @classmethod
    def fitting(cls, n_frames: int, *, alpha_deg: float = 20.0, x0: float = 10.0, x1: float | None = None,
                **kw) -> "HeapVideo":
        """A video whose surface starts as low as the frame allows, so that it stays in view longest.

        The surface runs from column ``x0`` to column ``x1`` (default: 10 px
        from the right edge; it may lie beyond the image, which lengthens L and
        slows the rise ``v_r' = q/L``) at ``alpha_deg``; at frame 0 the layer
        bottom at the right edge of the image lies two diameters above the
        image bottom.  Raises :class:`InputError` saying how tall the frame
        must be when ``n_frames`` do not fit.  Other keywords as for the class.
        """
        shape = kw.pop("shape", cls.shape)
        h, w = (int(v) for v in shape)
        x1 = w - 10.0 if x1 is None else float(x1)
        t = math.tan(math.radians(alpha_deg))
        probe = cls(shape=shape, n_frames=1, surface=(x0, 0.5 * h, x1, 0.5 * h + (x1 - x0) * t), **kw)
        fp = probe.flow_params
        d = probe.diameter_px
        right = min(x1, w - 1.0)
        y0_max = h - 2 * d - fp.delta / math.cos(math.radians(alpha_deg)) - (right - max(x0, 0.0)) * t
        y0_min = d + fp.rise_vertical * (int(n_frames) - 1) - (max(x0, 0.0) - x0) * t
        if y0_min > y0_max:
            raise InputError(
                f"n_frames: {n_frames} frames need the surface to rise {fp.rise_vertical * (n_frames - 1):.0f} px; "
                f"use a frame at least {int(math.ceil(h + y0_min - y0_max))} px tall, a longer layer "
                f"(x1 beyond the image) or a smaller flow rate")
        return cls(shape=(h, w), n_frames=n_frames, surface=(x0, y0_max, x1, y0_max + (x1 - x0) * t), **kw)

    # --- derived ---------------------------------------------------------------
    @property
    def flow_params(self) -> FlowParams:
        """The flow's parameters; its frame ``n`` is the video's frame ``n - warmup``."""
        surf = Surface.from_points(self.surface)
        if self.warmup:
            # the surface of flow frame 0: ``warmup`` frames of rise below the first filmed one
            rise = FlowParams(surface=surf, shape=self.shape, diameter=self.diameter_px,
                              us_inlet=self.us_inlet, delta=self.delta, k=self.k).rise_vertical
            surf = surf.shifted(rise * float(self.warmup))
        return FlowParams(surface=surf, shape=self.shape,
                          diameter=self.diameter_px, size_spread=self.size_spread,
                          us_inlet=self.us_inlet, delta=self.delta, k=self.k, D=self.D,
                          sd=self.sd, c_light=self.c_light, relax=self.relax, tau=self.tau,
                          tau_strain=self.tau_strain, streamwise=self.streamwise, seed=self.seed)

    def surface_at(self, frame) -> Surface:
        """The exact free surface (top of the material) at frame ``frame``."""
        return self.flow_params.surface_at(frame + self.warmup)

    def render_style(self):
        return self.style if self.style is not None else RenderStyle.experiment()

    # --- generation --------------------------------------------------------------
    def _range(self, start, stop):
        stop = self.n_frames if stop is None else int(stop)
        start = int(start)
        if not 0 <= start <= stop <= self.n_frames:
            raise InputError(f"frame range {start}:{stop} is outside 0:{self.n_frames}")
        return start, stop

    def states(self, start: int = 0, stop: int | None = None) -> Iterator[FrameState]:
        """Yield the particle state of frames ``start .. stop-1`` (simulated from frame 0)."""
        start, stop = self._range(start, stop)
        flow = HeapFlow(self.flow_params)
        while flow.frame < start + self.warmup:
            flow.step()
        for n in range(start, stop):
            st = flow.state()
            yield dataclasses.replace(st, frame=n) if self.warmup else st
            if n + 1 < stop:
                flow.step()

    def render(self, st: FrameState) -> np.ndarray:
        """Render one state into a camera frame (bed first, the layer on top)."""
        return render_frame(self.shape, st.x, st.y, st.d, st.light,
                            heavy_material=self.heavy_material, light_material=self.light_material,
                            style=self.render_style(),
                            rng=np.random.default_rng([self.seed, 2, st.frame]), ids=st.ids + self.seed * 7919)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Yield the rendered frames ``start .. stop-1`` one at a time."""
        for st in self.states(start, stop):
            yield self.render(st)

    # --- truth -------------------------------------------------------------------
    def truth(self, trajectories: str | None = "trajectories.csv.gz", realised: bool = False) -> dict:
        """The ``video`` section of ``truth.json`` (keys of ``docs/conventions.md`` plus extras).

        With ``realised=True`` the kinematics the particles actually followed
        are measured from the exact trajectories (:func:`realised_kinematics`,
        one extra simulation pass without rendering) and added under
        ``"realised"``: compare measurements of D and S_D with these when the
        relaxation is on.
        """
        fp = self.flow_params
        surf = fp.surface
        px, fps = self.px_size, self.fps
        last = self.surface_at(self.n_frames - 1)
        out = {
            "units": "px,frame",
            "n_frames": int(self.n_frames),
            "fps": float(fps),
            "px_size": float(px),
            "shape": list(self.shape),
            "diameter_px": float(self.diameter_px),
            "size_spread": float(self.size_spread),
            "surface": surf.points,
            "surface_last_frame": last.points,
            "alpha_deg": surf.alpha_deg,
            "L_px": fp.L,
            "delta_px": float(self.delta),
            "k": float(self.k),
            "us_inlet_px_per_frame": float(self.us_inlet),
            "us_slope_px_per_frame_per_px": -float(self.us_inlet) / fp.L,
            "q_px2_per_frame": fp.q,
            "rise_velocity_px_per_frame": fp.rise_normal,
            "vertical_rise_px_per_frame": fp.rise_vertical,
            # xs of a lab-fixed point (the bed) in the frame of the vertically rising surface
            # grows by v_r sin(alpha) per frame; d(xs)/dt of a flowing bead is u + this
            "xs_drift_px_per_frame": fp.rise_vertical * math.sin(surf.alpha),
            # long-time D of the AR(1) fluctuation velocity (imposed).  The relaxation of
            # overlaps changes it: a little for fresh steps (tau = 0), a lot with memory,
            # whose persistent walk it cages (-25 % / -40 % at tau = 10 / 25 frames on the
            # tests' hard videos); truth(realised=True) measures what the grains did
            "D_px2_per_frame": float(self.D),
            "tau_frames": None if self.tau is None else float(self.tau),
            "tau_strain": None if self.tau is not None else float(self.tau_strain),
            "tau_inlet_surface_frames": float(fp.corr_time(0.0, fp.z_top)),
            "ar1_a_inlet_surface": (math.exp(-1.0 / float(fp.corr_time(0.0, fp.z_top)))
                                    if float(fp.corr_time(0.0, fp.z_top)) > 0 else 0.0),
            "streamwise_D_factor": float(self.streamwise),
            "S_D_px": float(self.sd),
            "c_light_inlet": float(self.c_light),
            "heavy_material": self.heavy_material,
            "light_material": self.light_material,
            "seed": int(self.seed),
            "relax": bool(self.relax),
            "z_top_px": fp.z_top,
            "x_inlet_px": fp.x_in,
            "n_rows": fp.n_rows,
            "definitions": {
                "surface": "frame n: frame-0 surface moved up vertically by n*vertical_rise_px_per_frame; "
                           "top of the material (bead centres at zs <= z_top_px)",
                "u": "lab velocity along the surface tangent: us_inlet*(1 - xs/L)*exp(k*zs/delta)  (eq. 3.1)",
                "w": "normal velocity in the rising frame: q/(L(1-exp(-k)))*(exp(k*zs/delta) - 1) (eq. 3.2); "
                     "lab normal velocity = w + rise_velocity",
                "diffusion": "normal fluctuation velocity v, AR(1): v' = a v + sqrt(1-a^2) s xi, a = exp(-1/tau), "
                             "s^2 = 2 D (1-a)/(1+a); long-time D = s^2 (1+a)/(2(1-a)); "
                             "<dZ^2>(n) = 2 D n [1 - 2a(1-a^n)/(n(1-a^2))]; tau = tau_frames, or "
                             "tau_strain/gamma (capped at 100 frames) when tau_frames is null; tau = 0: "
                             "a fresh step of variance 2 D per frame",
                "segregation": "normal velocity +S_D*gamma*(1-c_light) light, -S_D*gamma*c_light heavy, "
                               "gamma = k*u/delta, c_light local (coarse grid of flowing beads)",
                "deposit": "a bead whose centre falls below zs = -delta (or reaches the wall) is static forever",
                "step": "positions advance once per frame with the velocity at the earlier position",
                "relax": "overlapping pairs pushed apart each frame (non-affine, not in the kinematics above)",
            },
            "si": {
                "us_inlet": self.us_inlet * px * fps,                 # m/s
                "us_slope": -self.us_inlet * fps / fp.L,              # 1/s
                "delta": self.delta * px,                            # m
                "L": fp.L * px,                                      # m
                "rise_velocity": fp.rise_normal * px * fps,          # m/s
                "vertical_rise": fp.rise_vertical * px * fps,        # m/s
                "D": self.D * px * px * fps,                         # m^2/s
                "S_D": self.sd * px,                                 # m
                "q": fp.q * px * px * fps,                           # m^2/s
                "diameter": self.diameter_px * px,                   # m
            },
        }
        if trajectories:
            out["trajectories"] = str(trajectories)
        if realised:
            out["realised"] = realised_kinematics(self)
        return out

    # kinematics at arbitrary points (for tests and for checking a measurement)
    def u(self, xs, zs):
        """Streamwise velocity (eq. 3.1), px/frame."""
        return velocity(self.flow_params, xs, zs)

    def w(self, zs):
        """Normal velocity in the rising frame (eq. 3.2), px/frame."""
        return normal_velocity(self.flow_params, zs)


def trajectory_frame(video: HeapVideo, st: FrameState, bed: str = "all", seen=None):
    """One frame of the trajectory table as a dict of columns (visible particles only).

    ``bed``: ``"all"`` lists bed particles in every frame, ``"once"`` only in
    the first written frame where each appears (they never move again; ``seen``
    is the set of ids already written), ``"none"`` never.
    """
    h, w = video.shape
    vis = (st.x > -0.5) & (st.x < w - 0.5) & (st.y > -0.5) & (st.y < h - 0.5)
    if bed == "none":
        vis &= st.flowing
    elif bed == "once":
        fresh = ~np.isin(st.ids, seen) if seen is not None and len(seen) else np.ones(st.ids.size, bool)
        vis &= st.flowing | fresh
    elif bed != "all":
        raise InputError(f"bed must be 'all', 'once' or 'none', got {bed!r}")
    n = int(vis.sum())
    return {
        "frame": np.full(n, st.frame, dtype=np.int64),
        "id": st.ids[vis],
        "x": st.x[vis],
        "y": st.y[vis],
        "species": np.where(st.light[vis], "light", "heavy"),
        "diameter_px": st.d[vis],
        "xs": st.xs[vis],
        "zs": st.zs[vis],
        "flowing": st.flowing[vis].astype(np.int8),
    }


class TrajectoryWriter:
    """Append frames of trajectories to a gzip CSV, in chunks, atomically on close."""

    def __init__(self, video: HeapVideo, path, bed: str = "all", chunk: int = 50):
        import pandas as pd  # noqa: F401  (lazy: `import heapseg.synthetic` and heap-synth start without pandas, ~1 s)
        if bed not in ("all", "once", "none"):
            raise InputError(f"bed must be 'all', 'once' or 'none', got {bed!r}")
        self.video, self.bed, self.chunk = video, bed, chunk
        self.path = Path(path)
        if self.path.parent and not self.path.parent.is_dir():
            raise InputError(f"folder of the trajectories file does not exist: {self.path.parent}")
        self._atomic = contextlib.ExitStack()  # heapseg.io.atomic_path, closed in close()
        self._tmp = self._atomic.enter_context(atomic_path(self.path))
        self._fh = gzip.open(self._tmp, "wt", compresslevel=4, newline="")
        self._buf, self._header, self._seen = [], True, np.empty(0, np.int64)

    def add(self, st: FrameState) -> None:
        cols = trajectory_frame(self.video, st, self.bed, self._seen)
        if self.bed == "once":
            fresh_bed = cols["id"][cols["flowing"] == 0]
            self._seen = np.union1d(self._seen, fresh_bed)
        self._buf.append(cols)
        if len(self._buf) >= self.chunk:
            self._flush()

    def _flush(self):
        import pandas as pd  # lazy: see __init__
        if not self._buf:
            return
        df = pd.DataFrame({k: np.concatenate([b[k] for b in self._buf]) for k in TRAJECTORY_COLUMNS})
        df.to_csv(self._fh, index=False, header=self._header, float_format="%.5f")
        self._header = False
        self._buf = []

    def close(self, ok: bool = True) -> None:
        try:
            if ok:
                if self._header and not self._buf:  # empty table: still a header
                    self._fh.write(",".join(TRAJECTORY_COLUMNS) + "\n")
                self._flush()
        except BaseException:
            ok = False
            raise
        finally:
            self._fh.close()
            if ok:
                self._atomic.close()  # renamed into place
            else:
                self._atomic.__exit__(RuntimeError, RuntimeError("not written"), None)  # removed


def write_trajectories(video: HeapVideo, path, *, start: int = 0, stop: int | None = None,
                       bed: str = "all", progress: bool = True) -> Path:
    """Stream the exact particle trajectories of frames ``start..stop-1`` to a gzip CSV.

    Columns: ``frame,id,x,y,species,diameter_px,xs,zs,flowing`` -- image centres
    (px), species ``light``/``heavy``, surface-frame coordinates of that
    frame's surface (px) and 1 for the flowing layer, 0 for the bed.
    Written atomically (temporary name, then rename).
    """
    writer = TrajectoryWriter(video, path, bed=bed)
    ok = False
    try:
        s0, s1 = video._range(start, stop)
        for st in plain_bar(video.states(s0, s1), total=s1 - s0, desc="trajectories", unit="frame",
                            file=sys.stderr, disable=None if progress else True):
            writer.add(st)
        ok = True
    finally:
        writer.close(ok)
    return Path(path)


class _Realised:
    """The sums of :func:`realised_kinematics`, frame by frame along the exact flow."""

    def __init__(self, fp, lag: int, x_range):
        self.fp, self.lag = fp, lag
        self.lags = [n for n in (1, 2, 5, 10, 20, 40, 80, 160, 320, 640) if n < lag] + [lag]
        self.x_lo, self.x_hi = x_range[0] * fp.L, x_range[1] * fp.L
        self.z_lo, self.z_hi = -fp.delta + fp.diameter, fp.z_top - fp.diameter
        self.cum = np.zeros(1024)
        self.cum_p = np.zeros(1024)      # the non-affine path without the segregation drift
        self.ring = []                   # (ids, cum, zs, xs, cum_p) of flowing particles, last lag+1 frames
        self.path2 = {n: [0.0, 0.0, 0] for n in self.lags}   # lag -> sum, sum of squares, count of the path
        self.dz2 = {n: {} for n in self.lags}   # lag -> depth bin -> list of lagged displacements
        self.seg = {"light": [0.0, 0.0], "heavy": [0.0, 0.0]}   # sum X (w_i - w), sum X^2
        self.u_sum = [0.0, 0.0]

    def step(self, flow) -> None:
        """Advance ``flow`` one frame and add its displacements."""
        fp = self.fp
        surf = fp.surface_at(flow.frame)
        ids0, x0, y0, light0 = flow.f_ids.copy(), flow.f_x.copy(), flow.f_y.copy(), flow.f_light.copy()
        xs0, zs0 = surf.to_surface(x0, y0)
        c_imp = flow.light_fraction_of_others(xs0, zs0)   # the fraction HeapFlow's drift uses
        if self.cum.size <= flow._next_id + 1000:
            self.cum = np.concatenate([self.cum, np.zeros(self.cum.size + flow._next_id)])
            self.cum_p = np.concatenate([self.cum_p, np.zeros(self.cum_p.size + flow._next_id)])
        if not self.ring:
            self.ring.append((ids0, self.cum[ids0].copy(), zs0, xs0, self.cum_p[ids0].copy()))
        flow.step()
        _, i0, i1 = np.intersect1d(ids0, flow.f_ids, assume_unique=True, return_indices=True)
        # particles that deposited in this step moved with the kinematics too
        dx = flow.f_x[i1] - x0[i0]
        dy = flow.f_y[i1] - y0[i0]
        t, n = surf.tangent, surf.normal
        ut, wn = dx * t[0] + dy * t[1], dx * n[0] + dy * n[1]
        xs, zs = xs0[i0], zs0[i0]
        na = wn - normal_velocity(fp, zs) - fp.rise_normal
        self.cum[ids0[i0]] += na
        inside = (xs > self.x_lo) & (xs < self.x_hi) & (zs > self.z_lo) & (zs < self.z_hi)
        uk = velocity(fp, xs, zs)
        # the path without the imposed segregation drift either (eq. 3.3, as HeapFlow applied
        # it): the fluctuation the relaxation and the reflection left, summed
        drift = np.zeros_like(na)
        if fp.sd > 0:
            g_k = fp.k / fp.delta * uk
            drift = np.where(light0[i0], fp.sd * g_k * (1.0 - c_imp[i0]), -fp.sd * g_k * c_imp[i0])
        self.cum_p[ids0[i0]] += na - drift
        self.u_sum[0] += ut[inside].sum()
        self.u_sum[1] += uk[inside].sum()
        self._segregation(flow, xs, zs, na, uk, light0[i0], c_imp[i0])
        ids1 = flow.f_ids
        xs1, zs1 = fp.surface_at(flow.frame).to_surface(flow.f_x, flow.f_y)
        self.ring.append((ids1.copy(), self.cum[ids1].copy(), zs1, xs1, self.cum_p[ids1].copy()))
        if len(self.ring) > self.lag + 1:
            self.ring.pop(0)
        self._lagged(ids1)

    def _segregation(self, flow, xs, zs, na, uk, lt, c0) -> None:
        """w_s,i = w_i - w against gamma (1 - c_i) (eq. 3.3): the mixture's mean non-affine
        velocity of each grid cell in this frame (the cells on which c_light is counted)
        subtracted, whole grid cells only, without the top and the bottom row of cells.
        ``c0``: the light fraction of the particle's cell without it, as HeapFlow imposes the
        drift (the cell's drifts then sum to zero, so w holds no drift of its own)."""
        fp = self.fp
        gamma = fp.k / fp.delta * uk
        cell, ncell = flow.grid_cells(xs, zs)
        w_mix = (np.bincount(cell, weights=na, minlength=ncell)
                 / np.maximum(np.bincount(cell, minlength=ncell), 1))[cell]
        rel = na - w_mix
        in_cells = ((zs < -fp.row_spacing) & (zs > -fp.delta + fp.row_spacing) & (xs > self.x_lo)
                    & (xs < self.x_hi))
        for name, m, xv in (("light", in_cells & lt, gamma * (1 - c0)),
                            ("heavy", in_cells & ~lt, -gamma * c0)):
            self.seg[name][0] += np.sum(xv[m] * rel[m])
            self.seg[name][1] += np.sum(xv[m] ** 2)

    def _lagged(self, ids1) -> None:
        """The lagged displacements from each earlier frame of the ring to this one."""
        fp = self.fp
        for n_lag in self.lags:
            if len(self.ring) < n_lag + 1:
                continue
            a_ids, a_cum, a_zs, a_xs, a_cp = self.ring[-1 - n_lag]
            _, j0, j1 = np.intersect1d(a_ids, ids1, assume_unique=True, return_indices=True)
            ok = ((a_xs[j0] > self.x_lo) & (a_xs[j0] < self.x_hi) & (a_zs[j0] > self.z_lo)
                  & (a_zs[j0] < self.z_hi))
            d = self.cum[ids1[j1]][ok] - a_cum[j0][ok]
            dp = self.cum_p[ids1[j1]][ok] - a_cp[j0][ok]
            self.path2[n_lag][0] += float(dp.sum())
            self.path2[n_lag][1] += float((dp * dp).sum())
            self.path2[n_lag][2] += int(dp.size)
            b = np.floor(-a_zs[j0][ok] / fp.delta * 8).astype(int)
            for k in np.unique(b):
                self.dz2[n_lag].setdefault(int(k), []).append(d[b == k])

    def result(self, s0: int, s1: int) -> dict:
        """The dict :func:`realised_kinematics` returns."""
        curve = []
        nsum = 0
        for n_lag in self.lags:
            m2, cnt = 0.0, 0
            for vals in self.dz2[n_lag].values():
                v = np.concatenate(vals)
                if v.size > 1:
                    m2 += np.sum((v - v.mean()) ** 2)
                    cnt += v.size
            if cnt:
                curve.append([n_lag, m2 / cnt])
            if n_lag == self.lag:
                nsum = cnt
        D_long = None
        if len(curve) >= 2:
            (n1, m1), (n2, m2) = curve[-2], curve[-1]
            D_long = (m2 - m1) / (2.0 * (n2 - n1))
        # the diffusive D of the path: the largest slope of its mean square between lags
        path_curve = [[n, (q2 - q1 * q1 / c) / c, c] for n, (q1, q2, c) in self.path2.items() if c >= 200]
        slopes = [(b[1] - a[1]) / (2.0 * (b[0] - a[0])) for a, b in zip(path_curve[:-1], path_curve[1:])]
        D_path = max(slopes) if slopes else None
        sd_fit = {name: (a / b if b > 0 else None) for name, (a, b) in self.seg.items()}
        # the fits give S_D,light = +S_D and, with the regressor -gamma c_l, S_D,heavy = -S_D
        sd_fit["heavy"] = -sd_fit["heavy"] if sd_fit["heavy"] is not None else None
        return {
            "units": "px,frame",
            "lag_frames": self.lag,
            "frames": [s0, s1],
            "D_px2_per_frame": D_long,
            "msd": curve,
            "D_path_px2_per_frame": D_path,
            "msd_path": path_curve,
            "S_D_light_px": sd_fit["light"],
            "S_D_heavy_px": sd_fit["heavy"],
            "u_ratio": self.u_sum[0] / self.u_sum[1] if self.u_sum[1] > 0 else None,
            "n_samples_D": int(nsum),
        }


def realised_kinematics(video: HeapVideo, start: int = 0, stop: int | None = None, *, lag: int | None = None,
                        x_range=(0.0, 0.8), progress: bool = False) -> dict:
    """What the particles actually did, measured from the exact trajectories.

    The kinematic parameters of :class:`HeapVideo` are *imposed*; the
    relaxation of overlaps (see :mod:`synthetic.flow`) adds a non-affine
    motion of its own, so the realised diffusivity and segregation differ a
    little from ``D`` and ``S_D``.  Measured here, with the estimators the
    paper uses, on flowing particles with ``x_range[0] L < xs < x_range[1] L``
    and centres at least one diameter inside the layer:

    * ``msd``: ``[[n, <dZ^2>(n)], ...]`` of the non-affine normal displacement
      over ``n`` frames (displacement minus the kinematic ``w + v_r'`` of eq. 3.2
      summed along the path, the mean of each delta/8 bin of starting depth
      subtracted), §3d, for n = 1, 2, 5, 10, 20, ... up to ``lag`` (default:
      160 frames or a third of the frame range);
    * ``D_px2_per_frame``: the long-time slope ``(<dZ^2>(n2) - <dZ^2>(n1))/(2 (n2 - n1))``
      of the two longest lags (with velocity memory, ``<dZ^2>/(2 n)`` at short
      lags is smaller than D);
    * ``msd_path``, ``D_path_px2_per_frame``: the exact non-affine path -- each step
      minus the imposed kinematics *and* the imposed segregation drift, i.e. the
      fluctuation the walk, the relaxation and the reflection left -- ``[[n, <dZ^2>(n),
      pairs], ...]``, and its diffusive D, the largest slope between consecutive lags
      (eq. 4.2's D; with velocity memory the relaxation cages the persistent walk and
      this is well below the parameter ``D``: docs/validation.md);
    * ``S_D_light_px``, ``S_D_heavy_px``: slopes through the origin of the
      per-frame species velocity relative to the mixture, ``w_i - w`` (the
      mean non-affine normal velocity of each grid cell in that frame subtracted),
      against ``gamma (1 - c_i)`` (``c_i`` and ``w`` counted on the generator's grid, without the particle itself),
      eq. 3.3; the top diameter of the layer, held at ``z_top``, is excluded;
    * ``u_ratio``: mean measured streamwise displacement over the mean of eq. 3.1.
    """
    s0, s1 = video._range(start, stop)
    fp = video.flow_params
    if lag is None:
        lag = max(2, min(160, (s1 - s0) // 3))
    lag = int(lag)
    if lag < 1 or s1 - s0 <= lag:
        raise InputError(f"lag must be >= 1 and shorter than the frame range, got {lag}")
    acc = _Realised(fp, lag, x_range)
    flow = HeapFlow(fp)
    while flow.frame < s0 + video.warmup:
        flow.step()
    it = plain_bar(range(s0, s1 - 1), desc="realised kinematics", unit="frame", file=sys.stderr,
                   disable=None if progress else True)
    for _ in it:
        acc.step(flow)
    return acc.result(s0, s1)
