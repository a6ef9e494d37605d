"""Particle kinematics of steady bounded-heap flow, stepped one frame at a time.

Units are pixels and frames.  The free surface at frame ``n`` is the frame-0
surface moved up vertically by ``v_r * n`` (its two ends stay in the same image
columns, a bounded heap).  In the frame of the current surface, ``xs`` runs
along it from the feed-zone edge and ``zs`` along its upward normal
(``heapseg.geometry.Surface``).  A particle of the flowing layer
(``-delta <= zs <= 0``) moves in the lab with

* tangential velocity ``u = u_s0 (1 - xs/L) exp(k zs/delta)`` (eq. 3.1),
* normal velocity ``w(zs) + v_r'`` with
  ``w = q/(L(1 - e^-k)) (exp(k zs/delta) - 1)`` (eq. 3.2, rising frame) and
  ``q = u_s0 delta (1 - e^-k)/k`` so that ``w(-delta) = -q/L = -v_r'``,

plus, optionally, a fluctuation velocity normal to the surface (and, with
``streamwise > 0``, along it) with *memory*: an AR(1) (discrete
Ornstein-Uhlenbeck) process per particle, ``v_{n+1} = a v_n + sqrt(1 - a^2) s xi``,
``a = exp(-1/tau)``, stationary variance ``s^2 = 2 D (1 - a)/(1 + a)``, so that
the long-time diffusivity is exactly ``D = s^2 (1 + a)/(2 (1 - a))`` (§3d) and
``<dZ^2>(n) = 2 D n [1 - 2 a (1 - a^n)/(n (1 - a^2))]`` (ballistic for
``n << tau``, diffusive for ``n >> tau``).  ``tau`` is the correlation time in
frames; by default (``tau=None``) it is a strain ``tau_strain`` (0.5) over the
local shear rate, ``tau = tau_strain / gamma_dot`` (capped at ``tau_max``), as
in a dense sheared layer (physics.md, "How real grains move").  ``tau = 0`` is
a fresh random step every frame, ``dz = sqrt(2 D dt) N(0, 1)``.  And the segregation velocity of eq. 3.3,
``w_s = +S_D gamma (1 - c_l)`` for light and ``-S_D gamma c_l`` for heavy
particles (``gamma = k u/delta``, ``c_l`` the local light fraction counted from
the other flowing particles of the particle's cell on a coarse ``(xs, zs)`` grid;
counting the particle itself imposed S_D (1 - 1/n) in a cell of n, 8-13 % low).  Positions are advanced
once per frame with the velocity at the start of the frame (forward Euler,
``dt = 1`` frame), so the displacement between consecutive frames *is* the
kinematics evaluated at the earlier position.

A particle whose centre falls below ``zs = -delta`` (the rising surface passes
it) or reaches the wall ``xs >= L`` is deposited: it becomes part of the static
bed and never moves again.  New particles enter upstream, at
``xs = x_in < 0`` just left of the feed-zone edge, in ``n_rows`` rows at the
mid-points ``zs_j = -(j + 1/2) delta/n_rows``, each row fed at its own rate
``u(x_in, zs_j)/s`` with spacing ``s`` along the row, so the inflow equals
``∫u dz`` (midpoint rule, error ~ (k/n_rows)^2/24) at the packing density
``1/(s h)``; within a row new particles are exactly ``s`` apart, rows are
``h = delta/n_rows`` apart, so nothing overlaps on entry.

Approximations (documented in the truth):

* The affine field of eqs. 3.1-3.2 decelerates the layer streamwise and
  stretches it normal to the surface, which squeezes neighbours along a
  streamline together (by a factor ~4 before they deposit; without correction
  the 1 % closest flowing pairs overlap by more than 30 % of a diameter after a
  hundred frames).  Real grains rearrange; here an optional *relaxation* step
  (on by default, two sweeps per frame) pushes apart flowing pairs closer than
  ``overlap = 0.92`` of their mean diameter, and flowing beads off bed beads
  closer than ``bed_overlap = 0.75`` (the bed is immovable; a larger value
  acts like friction and slows the bottom of the layer by >10 %).  Mild
  pushes act mainly along the surface: their normal part is scaled by
  ``relax_normal = 0.3``; pairs closer than 0.8 of the threshold are pushed
  apart in full.  The pushes are species-blind (any species dependence would
  segregate by itself) and, with ``relax_meanfree`` (default), their mean over
  each species in each cell of the coarse grid is removed, so the relaxation
  changes neither the mean flow nor the species' mean (segregation) velocities
  -- except in the top row of cells, where the net downward push is the
  discrete form of the flow carrying beads out of the compressed top layer.
  Relaxation also cages the random walk; with ``D > 0`` the walk amplitude is
  adapted (``HeapFlow.walk_scale``, ~1.1) so that the mean-square non-affine
  normal displacement over 10 frames is ``2 D * 10``.
* Measured without memory (tau = 0) on the default video (400 frames, D = 0.056 px^2/frame,
  S_D = 0.5 px, seed 1, from the exact trajectories; see
  :func:`synthetic.video.realised_kinematics`, lag 10): the mean streamwise
  displacement is within 0.5 % of eq. 3.1 in every delta/8 bin of depth, the
  lab normal one within 0.006 px/frame (5 % of v_r') of eq. 3.2 + v_r'; the
  99th percentile overlap of flowing pairs is ~17 % of a diameter
  (flowing-bed ~27 %); realised D = 0.0556 px^2/frame for D = 0.056 (the
  same within 2 % at lags 1, 5 and 20 frames), 0.0199 for D = 0.02 and 0.1997
  for D = 0.2 (the relaxation alone, with D = 0, gives ~0.006); realised
  S_D,l/S_D,h = +0.45/-0.50 px for S_D = 0.5 (seed-to-seed scatter ~0.1 px
  over 300 frames), and -0.06/+0.02 px for S_D = 0.  With ``relax=False`` all of these
  are exact (and overlaps grow without bound downstream).
* The centre of a particle never rises above ``zs = z_top = -h/2``
  (reflecting), so the tops of the topmost beads lie near ``zs = 0``: the
  truth's surface is the top of the material (the median visible top edge per
  column lies ~0.2 d lower, because the envelope of round beads dips between
  them and the top row has gaps).
* Inflow rows are fed at the midpoint depths, so the inflow matches ∫u dz to
  0.2 %; each new bead is exactly ``s`` behind the previous one of its row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from heapseg.geometry import Surface

__all__ = ["FlowParams", "HeapFlow", "FrameState", "velocity", "normal_velocity", "ar1_msd", "ar1_diffusivity"]


def ar1_diffusivity(var: float, tau: float) -> float:
    """Long-time D of an AR(1) velocity of stationary variance ``var`` and correlation
    time ``tau`` frames: ``var (1 + a) / (2 (1 - a))``, ``a = exp(-1/tau)`` (0 for tau = 0)."""
    a = math.exp(-1.0 / tau) if tau > 0 else 0.0
    return var * (1.0 + a) / (2.0 * (1.0 - a))


def ar1_msd(n, D: float, tau: float):
    """``<dZ^2>(n)`` of the AR(1) displacement of long-time diffusivity D, lag n frames:
    ``2 D n [1 - 2 a (1 - a^n) / (n (1 - a^2))]``."""
    n = np.asarray(n, dtype=float)
    a = math.exp(-1.0 / tau) if tau > 0 else 0.0
    return 2.0 * D * n * (1.0 - 2.0 * a * (1.0 - a ** n) / (np.maximum(n, 1e-300) * (1.0 - a * a)))


@dataclass(frozen=True)
class FlowParams:
    """Kinematic parameters of the synthetic heap flow (pixels, frames).

    Parameters
    ----------
    surface : Surface
        Free surface at frame 0 (upstream point = feed-zone edge, x = 0).
    shape : (int, int)
        ``(height, width)`` of the image; particles are created only where
        they can be seen (plus a margin) and below the surface.
    diameter : float
        Mean particle diameter, pixels.
    size_spread : float
        Diameters are uniform in ``diameter * [1 - size_spread, 1 + size_spread]``.
    us_inlet : float
        Surface velocity at x = 0, ``u_s0``, px/frame.
    delta : float
        Flowing-layer depth, px.
    k : float
        Exponential profile constant of eq. 3.1.
    D : float
        Normal diffusivity, px^2/frame (0: no random walk).
    sd : float
        Segregation length ``S_D``, px (0: no segregation).
    c_light : float
        Light fraction of the inflow and of the initial packing.
    spacing : float
        Particle spacing along a row, in mean diameters.
    relax : bool
        Push overlapping pairs apart each frame (see module notes).
    overlap : float
        Flowing pairs closer than ``overlap * (d_i + d_j)/2`` are pushed apart to that distance.
    bed_overlap : float
        The same for a flowing particle against the (immovable) bed; smaller,
        so that bed contacts, which act like friction, perturb the flow little.
    relax_normal : float
        Factor (0..1) on the component of the relaxation push normal to the
        surface; small values keep the realised normal diffusivity close to ``D``.
    tau : float or None
        Correlation time of the fluctuation velocity, frames (0: fresh steps, no
        memory).  ``None``: ``tau_strain / gamma_dot`` at the particle's position.
    tau_strain : float
        Correlation strain (``tau gamma_dot``) when ``tau`` is None.
    tau_max : float
        Upper bound of the strain-based ``tau`` (gamma_dot -> 0 at the wall), frames.
    streamwise : float
        Streamwise fluctuation diffusivity as a multiple of ``D`` (same ``tau``;
        0: none).
    seed : int
        Seed of all random draws (diameters, species, noise).
    """

    surface: Surface
    shape: tuple
    diameter: float = 10.0
    size_spread: float = 0.10
    us_inlet: float = 4.0
    delta: float = 80.0
    k: float = 2.3
    D: float = 0.0
    sd: float = 0.0
    c_light: float = 0.5
    spacing: float = 1.05
    relax: bool = True
    overlap: float = 0.92
    bed_overlap: float = 0.75
    relax_normal: float = 0.3
    relax_meanfree: bool = True
    tau: float | None = None
    tau_strain: float = 0.5
    tau_max: float = 100.0
    streamwise: float = 0.0
    seed: int = 0

    def corr_time(self, xs, zs):
        """Correlation time of the fluctuation velocity at ``(xs, zs)``, frames."""
        xs = np.asarray(xs, dtype=float)
        if self.tau is not None:
            return np.full(xs.shape, float(self.tau))
        gamma = self.k / self.delta * velocity(self, xs, zs)
        with np.errstate(divide="ignore"):
            return np.minimum(self.tau_strain / np.maximum(gamma, 1e-300), self.tau_max)

    def ar_coef(self, xs, zs):
        """``a = exp(-1/tau)`` and the stationary std ``s = sqrt(2 D (1-a)/(1+a))`` per point."""
        tau = self.corr_time(xs, zs)
        with np.errstate(divide="ignore"):
            a = np.where(tau > 0, np.exp(-1.0 / np.maximum(tau, 1e-300)), 0.0)
        return a, np.sqrt(2.0 * self.D * (1.0 - a) / (1.0 + a))

    # --- derived quantities (pixels, frames) --------------------------------
    @property
    def L(self) -> float:
        return self.surface.length

    @property
    def q(self) -> float:
        """2D flow rate ``∫u dz`` at x = 0, px^2/frame (eq. 3.1 integrated)."""
        return self.us_inlet * self.delta * (1.0 - math.exp(-self.k)) / self.k

    @property
    def rise_normal(self) -> float:
        """``v_r' = q/L``, px/frame, normal to the surface."""
        return self.q / self.L

    @property
    def rise_vertical(self) -> float:
        """``v_r = v_r'/cos(alpha)``, px/frame, vertically up in the image."""
        return self.rise_normal / math.cos(self.surface.alpha)

    @property
    def n_rows(self) -> int:
        return max(1, int(round(self.delta / self.diameter)))

    @property
    def row_spacing(self) -> float:
        return self.delta / self.n_rows

    @property
    def z_top(self) -> float:
        """Highest allowed centre position (zs), half a row below the surface."""
        return -0.5 * self.row_spacing

    @property
    def x_in(self) -> float:
        """Streamwise inlet position (px, < 0), just upstream of the image."""
        # far enough left that the inlet is outside the image (or 2 diameters upstream)
        s = self.surface
        left = min(0.0, -(s.x0 + 1.5 * self.diameter) / math.cos(s.alpha))
        return min(-2.0 * self.diameter, left)

    def surface_at(self, frame) -> Surface:
        """The exact free surface at (possibly fractional) frame ``frame``."""
        return self.surface.shifted(-self.rise_vertical * float(frame))


def velocity(p: FlowParams, xs, zs):
    """Streamwise velocity of eq. 3.1, px/frame (0 beyond the wall)."""
    xs = np.asarray(xs, dtype=float)
    zs = np.asarray(zs, dtype=float)
    return p.us_inlet * np.clip(1.0 - xs / p.L, 0.0, None) * np.exp(p.k * zs / p.delta)


def normal_velocity(p: FlowParams, zs):
    """Normal velocity of eq. 3.2 in the frame rising with the surface, px/frame."""
    zs = np.asarray(zs, dtype=float)
    return p.q / (p.L * (1.0 - math.exp(-p.k))) * (np.exp(p.k * zs / p.delta) - 1.0)


@dataclass
class FrameState:
    """Particles at one frame (views; copy them if you keep them).

    ``x, y`` image positions, ``d`` diameters (px), ``light`` species, ``flowing``
    False for bed particles, ``ids`` unique integer ids.  ``xs, zs`` are the
    coordinates in the frame of this frame's surface.
    """

    frame: int
    ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    d: np.ndarray
    light: np.ndarray
    flowing: np.ndarray
    xs: np.ndarray
    zs: np.ndarray
    surface: Surface


class HeapFlow:
    """The particle set of a steadily filling heap, advanced one frame per :meth:`step`.

    State is only the current particle set (bed + flowing layer), so memory
    does not grow with the number of frames: beads that leave the image for
    good (flowing past its right edge, deposited outside it) are dropped, and
    the bed gains the visible deposits, which fill the image as the surface
    rises.
    All random draws of frame ``n`` come from ``default_rng([seed, 1, n])``,
    so the sequence of states is a pure function of the parameters.
    """

    def __init__(self, params: FlowParams):
        self.p = params
        self.frame = 0
        self._next_id = 0
        #: amplitude factor of the random walk; with relaxation it is adapted so
        #: that the realised non-affine normal variance per frame is 2 D
        self.walk_scale = 1.0
        self._ring = []
        self._init_state()
        self.f_cum = np.zeros(self.f_x.size)

    # --- construction ----------------------------------------------------------
    def _draw(self, rng, n):
        p = self.p
        d = p.diameter * (1.0 + p.size_spread * rng.uniform(-1.0, 1.0, n))
        light = rng.random(n) < p.c_light
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        return ids, d, light

    def _init_state(self):
        p = self.p
        rng = np.random.default_rng([p.seed, 0])
        surf = p.surface
        h_img, w_img = p.shape
        s = p.spacing * p.diameter
        h = p.row_spacing
        margin = 1.5 * p.diameter
        # streamwise/normal extent that covers the visible image below the surface
        corners_x = np.array([-margin, w_img + margin, w_img + margin, -margin])
        corners_y = np.array([-margin, -margin, h_img + margin, h_img + margin])
        cxs, czs = surf.to_surface(corners_x, corners_y)
        z_min = float(czs.min())
        self._row_phase = rng.uniform(0.0, s, p.n_rows)

        xs_l, zs_l, flow_l = [], [], []
        # flowing rows: positions consistent with the inflow phase of each row
        for j in range(p.n_rows):
            z = -(j + 0.5) * h
            xs = p.x_in + self._row_phase[j] + s * np.arange(int((p.L - p.x_in) / s) + 1)
            xs = xs[xs < p.L - 0.5 * p.diameter]
            xs_l.append(xs)
            zs_l.append(np.full(xs.size, z))
            flow_l.append(np.ones(xs.size, bool))
        # bed rows: hexagonal continuation of the lattice below -delta
        j = 0
        x_lo, x_hi = float(cxs.min()), min(float(cxs.max()), p.L)
        while True:
            z = -p.delta - (j + 0.5) * h
            if z < z_min:
                break
            off = (0.5 * s if j % 2 else 0.0) + rng.uniform(0, s)
            xs = x_lo + off + s * np.arange(int((x_hi - x_lo) / s) + 2)
            xs = xs[xs < p.L - 0.5 * p.diameter]
            xs_l.append(xs)
            zs_l.append(np.full(xs.size, z))
            flow_l.append(np.zeros(xs.size, bool))
            j += 1
        xs = np.concatenate(xs_l)
        zs = np.concatenate(zs_l)
        flowing = np.concatenate(flow_l)
        # small jitter of the lattice (bed only; flowing rows keep the inflow structure)
        jit = 0.03 * p.diameter
        zs = zs + np.where(flowing, 0.0, rng.uniform(-jit, jit, zs.size))
        x, y = surf.to_image(xs, zs)
        keep = flowing | ((x > -margin) & (x < w_img + margin) & (y > -margin) & (y < h_img + margin))
        # no bed beyond the wall's column
        keep &= flowing | (x < surf.x1 + 0.5 * p.diameter)
        x, y, flowing = x[keep], y[keep], flowing[keep]
        ids, d, light = self._draw(rng, x.size)
        fl = flowing
        self.f_ids, self.f_x, self.f_y, self.f_d, self.f_light = ids[fl], x[fl], y[fl], d[fl], light[fl]
        self.b_ids, self.b_x, self.b_y, self.b_d, self.b_light = ids[~fl], x[~fl], y[~fl], d[~fl], light[~fl]
        self.f_vn, self.f_vt = self._stationary_velocities(surf, self.f_x, self.f_y, 0)
        if p.relax:
            for _ in range(3):
                self._relax(surf)

    def _stationary_velocities(self, surf: Surface, x, y, frame: int):
        """Fluctuation velocities (normal, streamwise) of new particles, drawn from the
        stationary AR(1) distribution (own stream ``[seed, 3, frame]``: the kinematic
        stream of ``tau = 0`` is unchanged)."""
        p = self.p
        if p.D <= 0 or x.size == 0:
            return np.zeros(x.size), np.zeros(x.size)
        rng = np.random.default_rng([p.seed, 3, int(frame)])
        xs, zs = surf.to_surface(x, y)
        a, sig = p.ar_coef(xs, zs)
        vn = np.where(a > 0, sig * rng.standard_normal(x.size), 0.0)
        vt = np.where(a > 0, math.sqrt(p.streamwise) * sig * rng.standard_normal(x.size), 0.0)
        return vn, vt

    # --- one frame ---------------------------------------------------------------
    def state(self) -> FrameState:
        """The particles now (bed first, then the flowing layer)."""
        surf = self.p.surface_at(self.frame)
        x = np.concatenate([self.b_x, self.f_x])
        y = np.concatenate([self.b_y, self.f_y])
        xs, zs = surf.to_surface(x, y)
        return FrameState(
            frame=self.frame,
            ids=np.concatenate([self.b_ids, self.f_ids]),
            x=x, y=y,
            d=np.concatenate([self.b_d, self.f_d]),
            light=np.concatenate([self.b_light, self.f_light]),
            flowing=np.concatenate([np.zeros(self.b_x.size, bool), np.ones(self.f_x.size, bool)]),
            xs=xs, zs=zs, surface=surf)

    def grid_cells(self, xs, zs):
        """Cell index and cell count of the coarse ``(xs, zs)`` grid used for ``c_light``.

        ``n_rows`` bins across the layer and streamwise bins of about 12 diameters.
        """
        p = self.p
        nx = max(1, int(round((p.L - p.x_in) / (12.0 * p.diameter))))
        nz = p.n_rows
        ix = np.clip(((np.asarray(xs) - p.x_in) / (p.L - p.x_in) * nx).astype(int), 0, nx - 1)
        iz = np.clip(((-np.asarray(zs)) / p.delta * nz).astype(int), 0, nz - 1)
        return ix * nz + iz, nx * nz

    def light_fraction_of_others(self, xs, zs) -> np.ndarray:
        """Light fraction of the *other* flowing particles in each flowing particle's grid cell
        (:meth:`grid_cells`); ``xs, zs``: the surface coordinates of every flowing particle, in
        order.

        The fraction that sets the particle's segregation velocity (eq. 3.3): counting the
        particle itself would raise a light particle's c_l by (1 - c_l)/n in a cell of n and
        impose S_D (1 - 1/n) rather than S_D.  A particle alone in its cell takes the inlet
        fraction.
        """
        c, ncell = self.grid_cells(xs, zs)
        lt = self.f_light.astype(float)
        m = np.bincount(c, minlength=ncell)[c] - 1
        ml = np.bincount(c, weights=lt, minlength=ncell)[c] - lt
        return np.where(m > 0, ml / np.maximum(m, 1), self.p.c_light)

    def displacement(self, surf: Surface, rng=None):
        """Lab-frame displacement of every flowing particle over one frame.

        Returns ``(dx, dy, parts)`` with ``parts`` a dict of the streamwise
        (``u``) and normal (``w_lab = w + v_r'``, ``diffusion``, ``segregation``)
        components in px/frame.
        """
        p = self.p
        xs, zs = surf.to_surface(self.f_x, self.f_y)
        u = velocity(p, xs, zs)
        wn = normal_velocity(p, zs) + p.rise_normal
        dif = np.zeros_like(u)
        seg = np.zeros_like(u)
        ut = np.zeros_like(u)
        if p.D > 0 and rng is not None:
            # AR(1) fluctuation velocity: v <- a v + sqrt(1 - a^2) s xi (tau = 0: a = 0,
            # s = sqrt(2 D), the fresh step of earlier versions, same draws)
            a, sig = p.ar_coef(xs, zs)
            b = np.sqrt(1.0 - a * a) * sig
            self.f_vn = a * self.f_vn + b * rng.standard_normal(u.size)
            dif = self.walk_scale * self.f_vn
            if p.streamwise > 0:
                self.f_vt = a * self.f_vt + math.sqrt(p.streamwise) * b * rng.standard_normal(u.size)
                ut = self.walk_scale * self.f_vt
        if p.sd > 0:
            gamma = p.k / p.delta * u                      # shear rate, gamma = du/dz = (k/delta) u
            cl = self.light_fraction_of_others(xs, zs)
            seg = np.where(self.f_light, p.sd * gamma * (1.0 - cl), -p.sd * gamma * cl)   # eq. 3.3
        t, n = surf.tangent, surf.normal
        dn = wn + dif + seg
        dx = (u + ut) * t[0] + dn * n[0]
        dy = (u + ut) * t[1] + dn * n[1]
        return dx, dy, {"u": u, "w_lab": wn, "diffusion": dif, "segregation": seg, "streamwise": ut}

    def step(self) -> None:
        """Advance the particle set by one frame."""
        p = self.p
        n0 = self.frame
        rng = np.random.default_rng([p.seed, 1, n0])
        s0 = p.surface_at(n0)
        s1 = p.surface_at(n0 + 1)
        x0, y0 = self.f_x, self.f_y
        dx, dy, parts = self.displacement(s0, rng)
        self.f_x = self.f_x + dx
        self.f_y = self.f_y + dy
        self._inflow(s0, s1, rng)
        if p.relax:
            self._relax(s1)
        # reflect at the top, deposit at the bottom and at the wall
        xs, zs = s1.to_surface(self.f_x, self.f_y)
        above = zs > p.z_top
        if above.any():
            shift = 2.0 * (p.z_top - zs[above])
            self.f_x[above] += shift * s1.normal[0]
            self.f_y[above] += shift * s1.normal[1]
            zs[above] += shift
        adapt = p.relax and p.D > 0
        if adapt:
            # cumulative non-affine normal displacement (walk + relaxation + reflection)
            nf0, n = x0.size, s0.normal
            self.f_cum[:nf0] += ((self.f_x[:nf0] - x0) * n[0] + (self.f_y[:nf0] - y0) * n[1]
                                 - parts["w_lab"] - parts["segregation"])
        dep = (zs < -p.delta) | (xs >= p.L - 0.5 * self.f_d)
        # beads that can never be seen again are dropped: flowing ones past the
        # right edge of the image (they only move right) and deposits outside it
        h_img, w_img = p.shape
        m = 3.0 * p.diameter
        gone = self.f_x > w_img + m
        outside = (self.f_x < -m) | (self.f_x > w_img + m) | (self.f_y > h_img + m)
        to_bed = dep & ~outside
        drop = gone | dep
        if drop.any():
            for name in ("ids", "x", "y", "d", "light"):
                f = getattr(self, "f_" + name)
                if to_bed.any():
                    b = getattr(self, "b_" + name)
                    setattr(self, "b_" + name, np.concatenate([b, f[to_bed]]))
                setattr(self, "f_" + name, f[~drop])
            self.f_cum = self.f_cum[~drop]
            self.f_vn, self.f_vt = self.f_vn[~drop], self.f_vt[~drop]
        if adapt:
            self._adapt_walk(s1, lag=10 if p.tau == 0 else 40)
        self.frame = n0 + 1

    def _adapt_walk(self, surf: Surface, lag: int = 10, gain: float = 0.05) -> None:
        """Scale the walk so that the realised normal diffusivity over ``lag`` frames is ``D``.

        The relaxation cages the random walk (and adds a little motion of its
        own), so the walk amplitude is corrected by a small step each frame
        from the mean-square non-affine normal displacement over the last
        ``lag`` frames of the beads that were in the interior of the layer
        ``lag`` frames ago (an exponential average over ~1/gain frames),
        ``<dZ^2> = 2 D lag`` (§3d).
        """
        p = self.p
        xs, zs = surf.to_surface(self.f_x, self.f_y)
        inner = (zs < -p.row_spacing) & (zs > -p.delta + p.row_spacing) & (xs > 0) & (xs < 0.8 * p.L)
        self._ring.append((self.f_ids[inner], self.f_cum[inner]))
        if len(self._ring) <= lag:
            return
        ids0, cum0 = self._ring.pop(0)
        _, j0, j1 = np.intersect1d(ids0, self.f_ids, assume_unique=True, return_indices=True)
        if j0.size < 50:
            return
        msd = float(np.mean((self.f_cum[j1] - cum0[j0]) ** 2))
        # with memory the target is the AR(1) mean-square displacement at this lag
        # (ballistic part included), for each bead's correlation time where it is now
        target = 2.0 * p.D * lag
        if p.tau is None or p.tau > 0:
            a, _ = p.ar_coef(*surf.to_surface(self.f_x[j1], self.f_y[j1]))
            g = 1.0 - 2.0 * a * (1.0 - a ** lag) / (lag * (1.0 - a * a))
            target *= float(np.mean(g))
        if msd > 0:
            self.walk_scale = float(np.clip(self.walk_scale * (target / msd) ** (0.5 * gain), 0.3, 3.0))

    def _inflow(self, s0: Surface, s1: Surface, rng) -> None:
        p = self.p
        s = p.spacing * p.diameter
        zj = -(np.arange(p.n_rows) + 0.5) * p.row_spacing
        self._row_phase = self._row_phase + velocity(p, p.x_in, zj)
        new_xs, new_zs = [], []
        for j in range(p.n_rows):
            while self._row_phase[j] >= s:
                self._row_phase[j] -= s
                new_xs.append(p.x_in + self._row_phase[j])
                new_zs.append(zj[j])
        if new_xs:
            x, y = s1.to_image(np.array(new_xs), np.array(new_zs))
            ids, d, light = self._draw(rng, x.size)
            self.f_ids = np.concatenate([self.f_ids, ids])
            self.f_x = np.concatenate([self.f_x, x])
            self.f_y = np.concatenate([self.f_y, y])
            self.f_d = np.concatenate([self.f_d, d])
            self.f_light = np.concatenate([self.f_light, light])
            self.f_cum = np.concatenate([self.f_cum, np.zeros(x.size)])
            vn, vt = self._stationary_velocities(s1, x, y, self.frame + 1)
            self.f_vn = np.concatenate([self.f_vn, vn])
            self.f_vt = np.concatenate([self.f_vt, vt])

    def _relax(self, surf: Surface, iterations: int = 2) -> None:
        """Push apart flowing pairs (and flowing-bed pairs) that overlap too much."""
        p = self.p
        nf = self.f_x.size
        if nf == 0:
            return
        # bed particles near the layer bottom act as immovable obstacles
        bxs, bzs = surf.to_surface(self.b_x, self.b_y)
        near = bzs > -p.delta - 1.5 * p.diameter
        bx, by, bd = self.b_x[near], self.b_y[near], self.b_d[near]
        r_max = p.overlap * p.diameter * (1.0 + p.size_spread)
        for _ in range(iterations):
            px = np.concatenate([self.f_x, bx])
            py = np.concatenate([self.f_y, by])
            pd = np.concatenate([self.f_d, bd])
            pairs = cKDTree(np.column_stack([px, py])).query_pairs(r_max, output_type="ndarray")
            if pairs.size == 0:
                return
            i, j = pairs[:, 0], pairs[:, 1]
            ddx, ddy = px[j] - px[i], py[j] - py[i]
            dist = np.hypot(ddx, ddy)
            both = (i < nf) & (j < nf)
            target = np.where(both, p.overlap, p.bed_overlap) * 0.5 * (pd[i] + pd[j])
            bad = (dist < target) & ((i < nf) | (j < nf))
            if not bad.any():
                return
            i, j, ddx, ddy, dist, target = i[bad], j[bad], ddx[bad], ddy[bad], dist[bad], target[bad]
            dist = np.maximum(dist, 1e-6)
            mov_i, mov_j = i < nf, j < nf
            # each movable partner moves half the gap (all of it if the other is bed)
            share_i = np.where(mov_j, 0.5, 1.0) * mov_i
            share_j = np.where(mov_i, 0.5, 1.0) * mov_j
            push = (target - dist) / dist
            gx, gy = push * ddx, push * ddy          # pair push vector (j away from i)
            if p.relax_normal != 1.0:
                # damp the normal part of mild pushes: it would otherwise undo the
                # random walk (caging) and lower the realised diffusivity; severe
                # overlaps (closer than 0.8 (d_i + d_j)/2) are resolved in full
                t, nn = surf.tangent, surf.normal
                a = gx * t[0] + gy * t[1]
                # (species-blind: any species dependence here would segregate by itself)
                beta = np.where(dist < 0.8 * target / np.where(both[bad], p.overlap, p.bed_overlap),
                                1.0, p.relax_normal)
                b = beta * (gx * nn[0] + gy * nn[1])
                gx, gy = a * t[0] + b * nn[0], a * t[1] + b * nn[1]
            sx = np.zeros(px.size)
            sy = np.zeros(px.size)
            np.add.at(sx, i, -share_i * gx)
            np.add.at(sy, i, -share_i * gy)
            np.add.at(sx, j, share_j * gx)
            np.add.at(sy, j, share_j * gy)
            sx, sy = sx[:nf], sy[:nf]
            if p.relax_meanfree:
                # no net push on either species in any grid cell: the relaxation then
                # changes neither the mean flow nor the species' mean velocities
                fxs, fzs = surf.to_surface(self.f_x, self.f_y)
                cell, ncell = self.grid_cells(fxs, fzs)
                key = 2 * cell + self.f_light
                cnt = np.maximum(np.bincount(key, minlength=2 * ncell), 1)
                # except in the top row of cells, where the net downward push is
                # the discrete form of the flow carrying beads out of the
                # compressed top layer (without it the top row would thin out)
                # (its tangential mean is removed there too)
                below = (cell % p.n_rows) != 0
                t, nn = surf.tangent, surf.normal
                a = sx * t[0] + sy * t[1]
                b = sx * nn[0] + sy * nn[1]
                a = a - (np.bincount(key, weights=a, minlength=2 * ncell) / cnt)[key]
                b = b - below * (np.bincount(key, weights=b, minlength=2 * ncell) / cnt)[key]
                sx, sy = a * t[0] + b * nn[0], a * t[1] + b * nn[1]
            self.f_x = self.f_x + sx
            self.f_y = self.f_y + sy
