"""A bounded-heap DEM in LAMMPS (the paper's §2a), driven through the LAMMPS Python interface.

Discs in 2D
-----------
The heap is a true 2D system of discs (``dimension 2``, ``atom_style sphere``,
``fix nve/sphere disc``, ``fix enforce2d``), not a thin 3D slab.  The camera of
the experiment sees one layer of beads against the front plate, heapseg measures
in-plane motion only, and the model (eq. 4.2) is 2D; a 2D heap of discs has the
same ingredients (collisions, velocity memory, rattling, avalanching surface,
density segregation) at ~1/5 of the particles of a five-bead-thick slab, which
is what makes a 60 d heap run to steady flow in minutes on one core.  What is
lost: friction on the front and back plates (it sets the quasi-2D repose angle
and part of the layer's depth), so the repose angle and delta/d of a disc heap
differ from the paper's and are measured, not assumed.  Disc masses are those of
the spheres they stand for (areal density ``rho * 2 d_mean / 3``), so forces
and stiffnesses are physical.

Contact model (§2a)
-------------------
``pair_style granular`` with ``hooke`` normal force, ``damping mass_velocity``
(``F_n = k_n eps - 2 gamma_n m_eff v_n``, eta_n0 = 2 gamma_n, gamma_n = -ln e / t_c)
and ``tangential linear_history`` (a linear spring k_t = 2/7 k_n on the
accumulated tangential displacement, capped by Coulomb friction mu |F_n|, no
tangential damping).  k_n = m_eff ((pi/t_c)^2 + gamma_n^2) is set per pair of
species with the m_eff of two mean-size beads (LAMMPS stiffness is per type
pair), so t_c = 1 ms exactly for mean-size pairs and within about +-10 % across
the +-10 % size spread.  Time step t_c/40.

Geometry and feed
-----------------
A box ``0 < x < W`` (W = 60 d by default) with smooth side walls
(``fix wall/gran``), a rough bottom of frozen discs inclined at 12 deg
(falling towards the right wall, as in the paper's Figure 1) and gravity
along -y.  The paper inclines its bottom at 16 deg, a little below its
18-21 deg repose angle, to save filling time; discs with mu = 0.2 flow at about
14 deg, so the bottom here is at 12 deg for the same purpose.  The heap starts
as a slightly loose hexagonal pack below a 14 deg surface, which settles in the
first tenth of a second.  Beads are fed
at the left, in ``0 < x < W_F``, at a fixed number rate (the chosen q times
a packing fraction), just above the top of the material in the feed zone: the
equivalent of the paper's rising gate (the insertion height only rises, and
beads start at most 4 d above it, so they hardly bounce).  Everything is a function of
the seed: the lattice, the species and diameters, the insertion positions.
"""

from __future__ import annotations

import ctypes
import glob
import importlib.metadata
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from heapseg.errors import InputError
from heapseg.progress import plain_bar

__all__ = ["INSTALL_HINT", "DemParams", "DemRun", "binary_collision", "load_lammps", "lammps_available", "simulate"]

INSTALL_HINT = "LAMMPS is not installed: pip install 'heapseg[dem]'  (or: pip install lammps mpich)"

G = 9.81
PHI_3D = 0.60            # volume fraction of a settled +-10 % sphere bed (quasi2d: Q = q T into a bead rate)
PHI_BULK = 0.82          # area fraction of a settled +-10 % disc bed (used to turn q into a bead rate)


def _mpich_file(name: str) -> str | None:
    """Absolute path of the installed ``mpich`` distribution's file called ``name`` (or None).

    Found through the distribution's own file list (``importlib.metadata``), so it works in
    any environment where ``pip install mpich`` put it, also a venv that reaches another
    venv's site-packages through a ``.pth`` file (there ``sys.prefix`` is the wrong place).
    """
    try:
        files = importlib.metadata.distribution("mpich").files or []
    except importlib.metadata.PackageNotFoundError:
        return None
    for f in files:
        if f.name == name:
            path = os.path.realpath(str(f.locate()))
            if os.path.isfile(path):
                return path
    return None


def _preload_mpi() -> None:
    """Load MPICH's libmpi.so.12 globally before LAMMPS is opened (liblammps needs it on the loader path)."""
    cands = [c for c in (_mpich_file("libmpi.so.12"),) if c]
    for base in {sys.prefix, sys.base_prefix, os.path.dirname(os.path.dirname(sys.executable))}:
        cands += glob.glob(os.path.join(base, "lib", "libmpi.so.12*"))
    for path in cands:
        try:
            ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
            return
        except OSError:
            continue


def mpirun_path() -> str | None:
    """The ``mpirun`` of the installed mpich package (or one on PATH)."""
    return _mpich_file("mpirun") or shutil.which("mpirun")


def load_lammps():
    """Return the ``lammps.lammps`` class, or raise InputError saying how to install it."""
    try:
        _preload_mpi()
        import lammps  # lazy: optional dependency (heapseg[dem]), loads MPI
    except Exception:  # noqa: BLE001 -- missing package or library
        raise InputError(INSTALL_HINT) from None
    return lammps.lammps


def lammps_available() -> bool:
    try:
        lmp_cls = load_lammps()
        lmp = lmp_cls(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
        ok = bool(lmp.has_package("GRANULAR"))
        lmp.close()
        return ok
    except Exception:  # noqa: BLE001
        return False


@dataclass(frozen=True)
class DemParams:
    """Physical and numerical parameters of the heap (SI units).

    Parameters
    ----------
    density_ratio : float
        R_D = rho_heavy / rho_light.
    feed_rate : float
        Nominal 2D feed rate q (m^2/s of bed); the realised q = v_r' L is measured.
    c0 : float
        Light area fraction of the feed.
    spinup, seconds : float
        Simulated time before filming (to reach steady flow) and filmed time, s.
    fps : float
        Frames per second of the recorded trajectories.
    seed : int
        Seed of the lattice, species, diameters and insertion.
    diameter : float
        Mean diameter d (m); diameters uniform in d (1 +- size_spread).
    width_d : float
        Heap width W in diameters.
    feed_d : float
        Width of the feed zone W_F in diameters.
    rho_heavy : float
        Density of the heavy beads (steel, kg/m^3).
    t_c, restitution, friction : float
        Binary collision time, restitution coefficient e and friction mu (§2a).
    base_angle_deg : float
        Inclination of the bottom wall.
    bed_d : float
        Initial bed thickness at the right wall, diameters.
    geometry : str
        ``"disc2d"`` (2D discs, this module) or ``"quasi2d"`` (spheres between a front and a
        back plate, :mod:`synthetic.dem_quasi2d`).
    gap : float
        Gap T between the plates (m; quasi2d only).
    plate_friction : float, optional
        Friction mu of the bead-plate contacts (quasi2d only; default ``friction``, the
        paper's identical material properties).  For sensitivity studies: the plates'
        friction sets much of a quasi-2D heap's repose angle.
    """

    density_ratio: float = 3.04
    feed_rate: float = 0.0035
    c0: float = 0.5
    spinup: float = 2.5
    seconds: float = 2.0
    fps: float = 400.0
    seed: int = 0
    diameter: float = 3.0e-3
    size_spread: float = 0.10
    width_d: float = 60.0
    feed_d: float = 6.0
    rho_heavy: float = 7840.0
    t_c: float = 1.0e-3
    restitution: float = 0.9
    friction: float = 0.2
    base_angle_deg: float = 12.0
    init_angle_deg: float = 14.0
    bed_d: float = 8.0
    height_d: float = 110.0
    geometry: str = "disc2d"
    gap: float = 0.016
    plate_friction: float | None = None

    def __post_init__(self):
        if self.geometry not in ("disc2d", "quasi2d"):
            raise InputError(f"--geometry must be disc2d or quasi2d, got {self.geometry!r}")
        if not (math.isfinite(self.diameter) and 1e-3 <= self.diameter <= 1e-2):
            raise InputError(f"--diameter must be in [0.001, 0.01] m, got {self.diameter!r}")
        if self.geometry == "quasi2d" and not (math.isfinite(self.gap) and 2.0 <= self.gap / self.diameter <= 20):
            raise InputError(f"--gap must be 2-20 diameters, got {self.gap!r} m")
        if self.plate_friction is not None and self.geometry != "quasi2d":
            raise InputError("--plate-friction needs --geometry quasi2d (the disc heap has no plates)")
        if self.plate_friction is not None and not (math.isfinite(self.plate_friction)
                                                    and 0.0 <= self.plate_friction <= 2.0):
            raise InputError(f"--plate-friction must be in [0, 2], got {self.plate_friction!r}")
        if not 1.0 <= self.feed_d <= 0.3 * self.width_d:
            raise InputError(f"the feed zone must be 1 d to 0.3 W wide, got {self.feed_d:g} d")
        if not (math.isfinite(self.density_ratio) and self.density_ratio > 0):
            raise InputError(f"--density-ratio must be positive, got {self.density_ratio!r}")
        if not (math.isfinite(self.feed_rate) and 1e-4 <= self.feed_rate <= 0.02):
            raise InputError(f"--feed-rate must be in [1e-4, 0.02] m^2/s, got {self.feed_rate!r}")
        if not 0.0 <= self.c0 <= 1.0:
            raise InputError(f"--c0 must be in [0, 1], got {self.c0!r}")
        if not (self.seconds > 0 and self.spinup >= 0):
            raise InputError(f"--seconds must be positive, got {self.seconds!r}")
        if not self.fps > 0:
            raise InputError(f"--fps must be positive, got {self.fps!r}")
        if self.frame_steps < 1:
            raise InputError(f"--fps {self.fps:g} is faster than the DEM time step allows")
        if not 20 <= self.width_d <= 400:
            raise InputError(f"width must be 20-400 diameters, got {self.width_d!r}")

    # --- derived -----------------------------------------------------------------------
    @property
    def rho_light(self) -> float:
        return self.rho_heavy / self.density_ratio

    @property
    def dt(self) -> float:
        return self.t_c / 40.0

    @property
    def frame_steps(self) -> int:
        """DEM steps between two camera frames (the frame interval is rounded to whole steps)."""
        return int(round(1.0 / (self.fps * self.dt)))

    @property
    def frame_dt(self) -> float:
        return self.frame_steps * self.dt

    @property
    def width(self) -> float:
        return self.width_d * self.diameter

    @property
    def gamma_n(self) -> float:
        return -math.log(self.restitution) / self.t_c

    def mass(self, rho: float, d: float | None = None) -> float:
        """Mass of a bead of density rho: the sphere's (a disc of areal density rho 2 d_mean/3)."""
        d = self.diameter if d is None else d
        return rho * 2.0 * self.diameter / 3.0 * math.pi * d * d / 4.0

    def k_n(self, m_eff: float) -> float:
        """k_n = m_eff ((pi/t_c)^2 + gamma_n^2) (§2a)."""
        return m_eff * ((math.pi / self.t_c) ** 2 + self.gamma_n ** 2)

    @property
    def x0(self) -> float:
        """Start of the analysed flowing layer (the paper's W'_F ~ 2.5 feed-zone widths)."""
        return 2.5 * self.feed_d * self.diameter

    @property
    def bead_rate(self) -> float:
        """Beads fed per second for the nominal q.

        q = v_r' L = v_r (W - x0) (§2a), and the bed grows by W v_r of area per
        second, so the feed is q W / (W - x0) of bed area, PHI_BULK of it beads.
        """
        if self.geometry == "quasi2d":
            # Q = q T of bed volume (same W / (W - x0) scaling), PHI_3D of it beads
            mean_vol = math.pi / 6 * self.diameter ** 3 * (1 + self.size_spread ** 2)
            return self.feed_rate * self.gap * self.width / (self.width - self.x0) * PHI_3D / mean_vol
        mean_area = math.pi / 4 * self.diameter ** 2 * (1 + self.size_spread ** 2 / 3)
        return self.feed_rate * self.width / (self.width - self.x0) * PHI_BULK / mean_area

    def base_y(self, x):
        """Height of the bottom wall's line of frozen-disc centres."""
        return self.diameter + (self.width - np.asarray(x, float)) * math.tan(math.radians(self.base_angle_deg))

    def as_dict(self) -> dict:
        out = asdict(self)
        out.update(rho_light=self.rho_light, dt=self.dt, frame_steps=self.frame_steps, frame_dt=self.frame_dt,
                   width=self.width, x0=self.x0, gamma_n=self.gamma_n, bead_rate=self.bead_rate, phi_bulk=PHI_BULK)
        return out


@dataclass
class DemRun:
    """The recorded frames of a run: per frame arrays of the mobile beads (SI, y up)."""

    params: DemParams
    frames: list = field(default_factory=list)      # dicts id, x, y, light, d, (t)
    runtime_s: float = 0.0
    n_steps: int = 0
    particle_steps: float = 0.0
    n_inserted: int = 0
    n_owed: float = 0.0
    lammps_version: int = 0
    log: list = field(default_factory=list)
    rank: int = 0          # MPI rank of this process (only rank 0 writes)
    nprocs: int = 1
    lmp: object = field(default=None, repr=False)    # an MPI run's LAMMPS, open until finish()

    def finish(self) -> None:
        """Under MPI: wait for every rank (rank 0 has written its files), then close LAMMPS and MPI.

        A rank that exits while rank 0 is still writing makes the launcher end the job."""
        if self.lmp is None:
            return
        self.lmp.command("run 0 post no")       # collective: the barrier
        self.lmp.close()
        self.lmp.finalize()
        self.lmp = None


def _setup_commands(p: DemParams) -> list[str]:
    d = p.diameter
    W, H = p.width, p.height_d * d
    m_l, m_h = p.mass(p.rho_light), p.mass(p.rho_heavy)
    meff = {(1, 1): m_l / 2, (2, 2): m_h / 2, (1, 2): m_l * m_h / (m_l + m_h),
            (1, 3): m_l, (2, 3): m_h, (3, 3): 0.5 * (m_l + m_h) / 2}
    eta = 2.0 * p.gamma_n           # damping mass_velocity: eta_n = eta_n0 m_eff = 2 gamma_n m_eff
    cmds = [
        "units si", "dimension 2", "boundary f f p", "atom_style sphere",
        "atom_modify map array sort 1000 %g" % (2 * d),
        "comm_modify vel yes",
        f"region domain block 0 {W!r} {-0.5 * d!r} {H!r} {-0.5 * d!r} {0.5 * d!r}",
        "create_box 3 domain",
        f"neighbor {0.25 * d!r} bin", "neigh_modify delay 0 every 1 check yes",
        "pair_style granular",
    ]
    for (i, j), m in meff.items():
        kn = p.k_n(m)
        cmds.append(f"pair_coeff {i} {j} hooke {kn!r} {eta!r} tangential linear_history {2.0 / 7.0 * kn!r} 0.0 "
                    f"{p.friction!r} damping mass_velocity")
    kn_w = p.k_n((1 - p.c0) * m_h + p.c0 * m_l)
    cmds += [
        f"timestep {p.dt!r}",
        f"fix grav all gravity {G!r} vector 0 -1 0",
        "fix integ all nve/sphere disc",
        "fix plane all enforce2d",
        f"fix walls all wall/gran granular hooke {kn_w!r} {eta!r} tangential linear_history {2.0 / 7.0 * kn_w!r} "
        f"0.0 {p.friction!r} damping mass_velocity xplane 0.0 {W!r}",
        "thermo_modify lost ignore",
        "thermo 0",
    ]
    return cmds


class LammpsHeap:
    """What both heap drivers share: the LAMMPS instance (with its GRANULAR package), the
    random draws of the beads' diameters (+-size_spread) and species (light with probability
    c0), and the run that counts atom-steps."""

    def __init__(self, p, stream: int):
        self.p = p
        self.rng = np.random.default_rng([int(p.seed), int(stream)])
        self.lmp = load_lammps()(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
        if not self.lmp.has_package("GRANULAR"):
            raise InputError("this LAMMPS build has no GRANULAR package")
        self.particle_steps = 0.0

    def diameters(self, n):
        p = self.p
        return p.diameter * (1 + p.size_spread * (2 * self.rng.random(n) - 1))

    def species(self, n):
        return np.where(self.rng.random(n) < self.p.c0, 1, 2)

    def booked(self, m: int):
        """Book ``m`` fed beads against the owed ones; refuse to go on once the gate (the
        material at the feed) has reached the top of the box."""
        self.owed -= m
        self.n_inserted += m
        p = self.p
        if self.y_gate + 6 * p.diameter > p.height_d * p.diameter:
            raise InputError(f"the heap has filled its box ({p.height_d:g} d tall); film fewer seconds "
                             "or feed more slowly")

    def run(self, steps: int):
        n = int(self.lmp.get_natoms())
        self.lmp.command(f"run {int(steps)} pre yes post no")
        self.particle_steps += n * steps


class _Heap(LammpsHeap):
    """The disc heap's LAMMPS instance with its bookkeeping (serial)."""

    def __init__(self, p: DemParams):
        super().__init__(p, 13)
        if int(self.lmp.extract_setting("world_size")) > 1:
            raise InputError("the disc heap runs serially; under mpirun use --geometry quasi2d")
        self.lmp.commands_list(_setup_commands(p))
        self.next_id = 1
        self.light_of = {}       # id -> bool (mobile beads)
        self.y_gate = 0.0
        self.owed = 0.0
        self.n_inserted = 0

    # --- atoms ------------------------------------------------------------------------
    def add(self, x, y, diam, typ, vx=0.0, vy=0.0):
        """Create beads with explicit ids; set their diameters and masses with ``set``."""
        n = len(x)
        if n == 0:
            return
        ids = list(range(self.next_id, self.next_id + n))
        self.next_id += n
        pos = np.c_[x, y, np.zeros(n)].ravel().tolist()
        vel = np.c_[np.full(n, vx), np.full(n, vy), np.zeros(n)].ravel().tolist()
        self.lmp.create_atoms(n, ids, [int(t) for t in typ], pos, vel)
        p = self.p
        rho = {1: p.rho_light, 2: p.rho_heavy, 3: p.rho_heavy}
        cmds = []
        for i, dd, t in zip(ids, diam, typ):
            # areal density so that the disc has the mass of the sphere of diameter dd (x dd^2)
            cmds.append(f"set atom {i} diameter {float(dd)!r} density/disc {rho[int(t)] * 2 * p.diameter / 3!r}")
            if t != 3:
                self.light_of[i] = (t == 1)
        self.lmp.commands_list(cmds)

    def build(self):
        """Frozen rough bottom and the initial hexagonal pack."""
        p, d = self.p, self.p.diameter
        W = p.width
        # bottom: touching discs of diameter d along the inclined line
        L = W / math.cos(math.radians(p.base_angle_deg))
        s = np.arange(0.5 * d, L, d)
        xb = s * math.cos(math.radians(p.base_angle_deg))
        xb = xb[xb < W - 0.5 * d]
        yb = p.base_y(xb)
        self.add(xb, yb, np.full(xb.size, d), np.full(xb.size, 3))
        self.lmp.command("group base type 3")
        self.lmp.command("fix freeze base freeze")
        # loose hexagonal pack (spacing 1.02 d_max) below a surface at init_angle, bed_d thick at the wall
        a = 1.02 * d * (1 + p.size_spread)
        ys0 = p.base_y(W) + p.bed_d * d
        t = math.tan(math.radians(p.init_angle_deg))
        pts = []
        for row in range(400):
            y = p.base_y(W) + 0.5 * d + a + row * a * math.sqrt(3) / 2
            if y > ys0 + W * t:
                break
            off = 0.5 * a if row % 2 else 0.0
            xs = np.arange(0.6 * d + off, W - 0.6 * d, a)
            keep = (y > p.base_y(xs) + 1.05 * a) & (y < ys0 + (W - xs) * t)
            pts += [(xx, y) for xx in xs[keep]]
        pts = np.array(pts)
        n = len(pts)
        self.add(pts[:, 0], pts[:, 1], self.diameters(n), self.species(n))
        self.y_gate = float(pts[:, 1].max()) if n else float(p.base_y(0))

    def state(self):
        lmp = self.lmp
        nloc = lmp.extract_global("nlocal")
        ids = np.array(lmp.numpy.extract_atom("id")[:nloc], dtype=np.int64)
        typ = np.array(lmp.numpy.extract_atom("type")[:nloc])
        x = np.array(lmp.numpy.extract_atom("x")[:nloc, :2], dtype=float)
        v = np.array(lmp.numpy.extract_atom("v")[:nloc, :2], dtype=float)
        r = np.array(lmp.numpy.extract_atom("radius")[:nloc], dtype=float)
        return ids, typ, x, v, r

    def feed(self, interval: float):
        """Insert the beads owed for ``interval`` seconds just above the material in the feed zone."""
        p, d = self.p, self.p.diameter
        self.owed += p.bead_rate * interval
        n = int(self.owed)
        if n <= 0:
            return
        ids, typ, x, v, r = self.state()
        zone = (x[:, 0] < p.feed_d * d + d) & (typ != 3)
        speed = np.hypot(v[:, 0], v[:, 1])
        resting = zone & (speed < 0.4)
        if resting.any():
            top = float(np.max(x[resting, 1] + r[resting]))
            self.y_gate = max(self.y_gate, top + 0.5 * d)      # the gate only rises
        occupied = x[zone | (x[:, 1] > self.y_gate - 2 * d)]
        rad_occ = r[zone | (x[:, 1] > self.y_gate - 2 * d)]
        new_x, new_y = [], []
        diam = self.diameters(n)
        for k in range(n):
            rk = 0.5 * diam[k]
            for _ in range(60):
                xx = rk + 0.05 * d + self.rng.random() * (p.feed_d * d - 2 * rk - 0.1 * d)
                yy = self.y_gate + rk + self.rng.random() * 4.0 * d
                ok = True
                if len(occupied):
                    dist = np.hypot(occupied[:, 0] - xx, occupied[:, 1] - yy)
                    ok = bool(np.all(dist > rad_occ + rk + 0.02 * d))
                if ok:
                    for (qx, qy, qr) in zip(new_x, new_y, 0.5 * diam[:len(new_x)]):
                        if math.hypot(qx - xx, qy - yy) < qr + rk + 0.02 * d:
                            ok = False
                            break
                if ok:
                    new_x.append(xx)
                    new_y.append(yy)
                    break
            else:
                break          # no room now: the rest stays owed
        m = len(new_x)
        if m:
            self.add(np.array(new_x), np.array(new_y), diam[:m], self.species(m), vx=0.05, vy=-0.6)
        self.booked(m)

    def record(self, t: float) -> dict:
        ids, typ, x, v, r = self.state()
        m = typ != 3
        order = np.argsort(ids[m])
        return {"t": t, "id": ids[m][order], "x": x[m][order, 0], "y": x[m][order, 1],
                "d": 2 * r[m][order], "light": typ[m][order] == 1}


def simulate(p: DemParams, progress: bool = True) -> DemRun:
    """Build the disc heap, feed it for ``spinup`` seconds, then record ``seconds`` at ``fps``.

    Serial and not resumable; the quasi2d heap runs in :func:`synthetic.dem_quasi2d.simulate_quasi2d`.
    """
    t0 = time.perf_counter()
    heap = _Heap(p)
    heap.build()
    run = DemRun(params=p, lammps_version=int(heap.lmp.version()))
    fs = p.frame_steps
    # spin-up: chunks of whole frames, ~10 ms each, feeding between chunks
    chunk_frames = max(1, int(round(0.01 / p.frame_dt)))
    n_spin = int(round(p.spinup / p.frame_dt))
    n_film = int(round(p.seconds / p.frame_dt)) + 1
    bar = plain_bar(total=n_spin + n_film, desc="DEM", unit="frame", file=sys.stderr,
                    disable=None if progress else True)
    k = 0
    while k < n_spin:
        nf = min(chunk_frames, n_spin - k)
        heap.feed(nf * p.frame_dt)
        heap.run(nf * fs)
        k += nf
        bar.update(nf)
    for f in range(n_film):
        run.frames.append(heap.record(f * p.frame_dt))
        bar.update(1)
        if f + 1 < n_film:
            heap.feed(p.frame_dt)
            heap.run(fs)
    bar.close()
    run.runtime_s = time.perf_counter() - t0
    run.n_steps = (n_spin + n_film - 1) * fs
    run.particle_steps = heap.particle_steps
    run.n_inserted = heap.n_inserted
    run.n_owed = heap.owed
    heap.lmp.close()
    return run


def binary_collision(p: DemParams, species=("light", "heavy"), speed: float = 0.5) -> dict:
    """A head-on collision of two mean-size beads with the heap's LAMMPS contact model.

    Gravity and walls are removed; the beads approach at ``speed`` each.  Returns
    the contact duration (s; the model's binary collision time t_c) and the
    restitution coefficient |v_n after| / |v_n before| -- the two numbers the
    paper's k_n and gamma_n are chosen to give (§2a).
    """
    heap = _Heap(p)
    lmp, d = heap.lmp, p.diameter
    lmp.commands_list(["unfix grav", "unfix walls"])
    y = 0.5 * p.height_d * d
    xa, xb = 0.5 * p.width - 0.55 * d, 0.5 * p.width + 0.55 * d
    typ = {"light": 1, "heavy": 2}
    heap.add([xa], [y], [d], [typ[species[0]]], vx=speed)
    heap.add([xb], [y], [d], [typ[species[1]]], vx=-speed)
    v0 = 2 * speed
    contact_steps, v_after = 0, None
    lmp.command("run 0")
    for _ in range(int(20 * p.t_c / p.dt)):
        lmp.command("run 1 pre no post no")
        ids, typ_, x, v, r = heap.state()
        order = np.argsort(ids)
        x, v, r = x[order], v[order], r[order]
        gap = abs(x[1, 0] - x[0, 0]) - (r[0] + r[1])
        if gap < 0:
            contact_steps += 1
        elif contact_steps:
            v_after = abs(v[1, 0] - v[0, 0])
            break
    lmp.close()
    return {"contact_time": contact_steps * p.dt, "restitution": (v_after / v0) if v_after else float("nan"),
            "steps_per_contact": contact_steps}
