"""The paper's quasi-2D heap in LAMMPS (§2a, Figure 1): spheres between a front and a back plate.

Geometry
--------
A 3D box of spheres (``atom_style sphere``, ``fix nve/sphere``, no ``enforce2d``):
``0 < x < W`` streamwise (side walls), ``y`` up (gravity along -y) and
``0 < z < T`` across the gap (``z = 0`` is the front plate, the one the camera
looks through; the trajectories call it ``y_gap``).  The side walls and both
plates are flat frictional walls (``fix wall/gran`` with the beads' contact
model: hooke + linear_history, mu).  The bottom is inclined at 16 deg (falling
towards the right wall) and covered with immobilised spheres (``fix freeze``) on
a square lattice of pitch ~d across the gap.  The bed starts pre-packed (a loose
lattice below a surface at ``init_angle_deg``, which settles in the first tenth
of a second) instead of being filled from empty.  The feed is the paper's
rising gate: beads owed at the volume rate Q = q T (times a packing fraction)
are inserted over ``0 < x < W'_F`` just above the material there.

Parallel runs
-------------
Every MPI rank runs the same Python driver; LAMMPS owns the atoms of its
sub-domain (``processors * 1 1`` along x, ``fix balance``), and the driver sees
all atoms through ``gather_atoms_concat`` (an all-gather), so its decisions (the
feed) are the same on every rank.  Only rank 0 writes files and progress.  New beads are
created with ``lammps_create_atoms`` once the ghost atoms are cleared (:meth:`SlabHeap.add`):
that function writes over them, and with two ranks it segfaulted in ``Atom::map_set``.

Restart
-------
Every ``restart_every`` steps the driver writes ``write_restart`` plus its own
state (the feed's owed beads, the gate, the random generator, the frames already
recorded) into a staging folder; :func:`simulate_quasi2d` with ``resume=True``
continues from it: the box, the atoms and their diameters and masses come from
the restart file, the fixes are defined again with the same IDs and the pair
coefficients issued again.  Whether LAMMPS carries the contacts' tangential
history across the resume has not been checked here; the tests check that a
resumed run feeds the beads the uninterrupted one feeds.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from heapseg.errors import InputError

from .dem_lammps import G, DemRun, LammpsHeap, mpirun_path

__all__ = ["relaunch_under_mpi", "under_mpi", "setup_commands_quasi2d", "SlabHeap", "simulate_quasi2d", "Progress"]

_STATE = "driver_state.json"
_FRAMES = "frames_{:07d}.npz"      # the frames recorded since the previous restart, from frame {}
_RESTART = "heap_{:09d}.restart"   # LAMMPS restart at step k; the state names the one to read


def setup_commands_quasi2d(p, restart: str | None = None) -> list[str]:
    """LAMMPS commands of the box, the contact model, gravity, walls and plates.

    With ``restart`` the box, atoms and pair coefficients come from that file and only
    the settings a restart file does not keep (fixes, neighbour settings) are issued.
    """
    d, W, H, T = p.diameter, p.width, p.height_d * p.diameter, p.gap
    m_l, m_h = p.mass(p.rho_light), p.mass(p.rho_heavy)
    meff = {(1, 1): m_l / 2, (2, 2): m_h / 2, (1, 2): m_l * m_h / (m_l + m_h),
            (1, 3): m_l, (2, 3): m_h, (3, 3): 0.5 * (m_l + m_h) / 2}
    eta = 2.0 * p.gamma_n           # damping mass_velocity: eta_n = 2 gamma_n m_eff (§2a)
    if restart is None:
        cmds = ["units si", "dimension 3", "boundary f f f", "atom_style sphere",
                "atom_modify map array sort 1000 %g" % (2 * d), "processors * 1 1",
                f"region domain block 0 {W!r} {-0.5 * d!r} {H!r} {-0.05 * T!r} {1.05 * T!r}",
                "create_box 3 domain"]
    else:
        cmds = ["processors * 1 1", f"read_restart {restart}"]
    cmds += ["comm_modify vel yes", f"neighbor {0.25 * d!r} bin", "neigh_modify delay 0 every 1 check yes",
             "pair_style granular"]
    for (i, j), m in meff.items():
        kn = p.k_n(m)
        cmds.append(f"pair_coeff {i} {j} hooke {kn!r} {eta!r} tangential linear_history {2.0 / 7.0 * kn!r} 0.0 "
                    f"{p.friction!r} damping mass_velocity")
    kn_w = p.k_n((1 - p.c0) * m_h + p.c0 * m_l)
    def wall(mu):
        return (f"granular hooke {kn_w!r} {eta!r} tangential linear_history {2.0 / 7.0 * kn_w!r} 0.0 "
                f"{mu!r} damping mass_velocity")
    mu_plates = p.friction if p.plate_friction is None else p.plate_friction
    cmds += [f"timestep {p.dt!r}", f"fix grav all gravity {G!r} vector 0 -1 0", "fix integ all nve/sphere",
             f"fix sides all wall/gran {wall(p.friction)} xplane 0.0 {W!r}",
             f"fix plates all wall/gran {wall(mu_plates)} zplane 0.0 {T!r}",
             "fix bal all balance 2000 1.1 shift x 10 1.05",
             "thermo_modify lost ignore", "thermo 0"]
    return cmds


class SlabHeap(LammpsHeap):
    """The LAMMPS instance of the quasi-2D heap and the driver's bookkeeping (MPI-aware)."""

    def __init__(self, p, restart: str | None = None):
        super().__init__(p, 17)
        self.rank = int(self.lmp.extract_setting("world_rank"))
        self.nprocs = int(self.lmp.extract_setting("world_size"))
        self.lmp.commands_list(setup_commands_quasi2d(p, restart))
        if restart is not None:
            self.lmp.commands_list(["group base type 3", "fix freeze base freeze"])
        self.lmp.command("group nobody empty")     # see add(): deleting it clears the ghost atoms
        self.next_id, self.y_gate, self.owed, self.n_inserted = 1, 0.0, 0.0, 0
        self.n_saved = 0          # frames already in the staging folder

    # --- atoms ------------------------------------------------------------------------
    def add(self, pos: np.ndarray, diam, typ, vel=(0.0, 0.0, 0.0)):
        """Create spheres (explicit ids) and set their diameters and masses (scatter by id)."""
        n = len(pos)
        if n == 0:
            return
        p = self.p
        ids = list(range(self.next_id, self.next_id + n))
        self.next_id += n
        v = np.tile(np.asarray(vel, float), (n, 1))
        typ = [int(t) for t in typ]
        # lammps_create_atoms (LAMMPS 22Jul2025) appends the new atoms at index nlocal, over this
        # rank's ghost atoms, without clearing them (the create_atoms command sets nghost = 0
        # first), then rebuilds the id map over nlocal + nghost slots: it reads the ids of slots
        # past the old end, never written (whatever malloc left there: the full-size heap found
        # ids like -65748944 on rank 0), and indexes the map with them: under MPI, a segfault in
        # Atom::map_set.  delete_atoms of no atom sets nghost = 0 and rebuilds the map (the next
        # run's setup makes the ghosts again); on one rank (no ghosts: boundary f f f) it changes
        # nothing.
        self.lmp.command("delete_atoms group nobody compress no")
        if int(self.lmp.extract_global("nghost")) != 0:
            raise RuntimeError("delete_atoms left ghost atoms: lammps_create_atoms would overwrite them")
        self.lmp.create_atoms(n, ids, typ, np.asarray(pos, float).ravel().tolist(), v.ravel().tolist())
        rho = np.array([0.0, p.rho_light, p.rho_heavy, p.rho_heavy])[typ]
        diam = np.asarray(diam, float)
        self._scatter(ids, "radius", 0.5 * diam)
        self._scatter(ids, "rmass", rho * math.pi / 6 * diam ** 3)

    def _scatter(self, ids, name, values):
        n = len(ids)
        self.lmp.scatter_atoms_subset(name, 1, 1, n, (ctypes.c_int * n)(*ids),
                                      (ctypes.c_double * n)(*map(float, values)))

    def _lattice_z(self, pitch):
        """Positions across the gap of a row of spheres of pitch >= ``pitch`` touching neither plate."""
        T = self.p.gap
        n = max(1, int((T - 0.2 * self.p.diameter) // pitch))
        a = (T - 0.2 * self.p.diameter) / n
        return 0.1 * self.p.diameter + a * (np.arange(n) + 0.5)

    def build(self):
        """Frozen rough bottom across the gap and the initial loose lattice of the bed."""
        p, d, W = self.p, self.p.diameter, self.p.width
        c = math.cos(math.radians(p.base_angle_deg))
        s = np.arange(0.5 * d, W / c, d)
        xb = s * c
        xb = xb[xb < W - 0.5 * d]
        zs = self._lattice_z(d)
        pos = np.array([(x, float(p.base_y(x)), z) for x in xb for z in zs])
        self.add(pos, np.full(len(pos), d), np.full(len(pos), 3))
        self.lmp.commands_list(["group base type 3", "fix freeze base freeze"])
        a = 1.04 * d * (1 + p.size_spread)
        top0 = p.base_y(W) + p.bed_d * d
        t = math.tan(math.radians(p.init_angle_deg))
        pts = []
        for k, z in enumerate(self._lattice_z(a)):
            for row in range(1000):
                y = p.base_y(W) + 0.5 * d + a + row * a * math.sqrt(3) / 2
                if y > top0 + W * t:
                    break
                off = 0.5 * a * ((row + k) % 2)
                xs = np.arange(0.6 * d + off, W - 0.6 * d, a)
                keep = (y > p.base_y(xs) + 1.05 * a) & (y < top0 + (W - xs) * t)
                pts += [(xx, y, z) for xx in xs[keep]]
        pts = np.array(pts).reshape(-1, 3)
        self.add(pts, self.diameters(len(pts)), self.species(len(pts)))
        self.y_gate = float(pts[:, 1].max()) if len(pts) else float(p.base_y(0))

    def state(self):
        """All atoms (every rank gets the same arrays): ids, types, positions, velocities, radii."""
        lmp = self.lmp
        n = int(lmp.get_natoms())

        def get(name, typ, count):
            a = np.ctypeslib.as_array(lmp.gather_atoms_concat(name, typ, count), shape=(n * count,))
            return a.reshape(n, count) if count > 1 else a.copy()

        return (get("id", 0, 1).astype(np.int64), get("type", 0, 1), get("x", 1, 3).copy(),
                get("v", 1, 3).copy(), get("radius", 1, 1))

    # --- the feed ---------------------------------------------------------------------
    def _gate(self, x, v, r, typ):
        p, d = self.p, self.p.diameter
        zone = (x[:, 0] < p.feed_d * d + d) & (typ != 3)
        resting = zone & (np.linalg.norm(v, axis=1) < 0.4)
        if resting.any():
            self.y_gate = max(self.y_gate, float(np.max(x[resting, 1] + r[resting])) + 0.5 * d)  # only rises
        return zone

    def feed(self, interval: float):
        """Insert the beads owed for ``interval`` seconds just above the material of the feed zone."""
        p, d, T = self.p, self.p.diameter, self.p.gap
        self.owed += p.bead_rate * interval
        n = int(self.owed)
        if n <= 0:
            return
        ids, typ, x, v, r = self.state()
        zone = self._gate(x, v, r, typ)
        near = zone | (x[:, 1] > self.y_gate - 2 * d)
        occ, rocc = x[near], r[near]
        diam = self.diameters(n)
        new = []
        for k in range(n):
            rk = 0.5 * diam[k]
            for _ in range(60):
                q = np.array([rk + 0.05 * d + self.rng.random() * (p.feed_d * d - 2 * rk - 0.1 * d),
                              self.y_gate + rk + self.rng.random() * 4.0 * d,
                              rk + 0.02 * d + self.rng.random() * (T - 2 * rk - 0.04 * d)])
                if len(occ) and np.any(np.linalg.norm(occ - q, axis=1) < rocc + rk + 0.02 * d):
                    continue
                if any(np.linalg.norm(q - qq) < 0.5 * dq + rk + 0.02 * d for qq, dq in zip(new, diam)):
                    continue
                new.append(q)
                break
            else:
                break      # no room now: the rest stays owed
        if new:
            self.add(np.array(new), diam[:len(new)], self.species(len(new)), vel=(0.05, -0.6, 0.0))
        self.booked(len(new))

    def record(self, t: float) -> dict:
        ids, typ, x, v, r = self.state()
        m = typ != 3
        o = np.argsort(ids[m])
        return {"t": t, "id": ids[m][o], "x": x[m][o, 0], "y": x[m][o, 1], "z": x[m][o, 2],
                "d": 2 * r[m][o], "light": typ[m][o] == 1}

    # --- restart ----------------------------------------------------------------------
    def save(self, folder: Path, k: int, frames: list):
        """``write_restart`` plus the driver's state: a killed run resumes at frame ``k``."""
        folder.mkdir(parents=True, exist_ok=True)
        name = _RESTART.format(k)
        self.lmp.command(f"write_restart {folder / name}")
        if self.rank != 0:
            return
        st = {"k": k, "restart": name, "next_id": self.next_id, "y_gate": self.y_gate, "owed": self.owed,
              "n_inserted": self.n_inserted, "particle_steps": self.particle_steps,
              "rng": self.rng.bit_generator.state, "n_frames": len(frames)}
        if len(frames) > self.n_saved:     # only the new frames: a long run does not rewrite its past
            np.savez(folder / "frames.tmp.npz", **{f"{key}_{i}": fr[key] for i, fr in
                                                   enumerate(frames[self.n_saved:]) for key in fr})
            (folder / "frames.tmp.npz").replace(folder / _FRAMES.format(self.n_saved))
            self.n_saved = len(frames)
        tmp = folder / (_STATE + ".tmp")
        tmp.write_text(json.dumps(st))
        tmp.replace(folder / _STATE)          # the state and its restart change together
        for old in folder.glob("heap_*.restart"):
            if old.name != name:
                old.unlink()

    def load(self, folder: Path) -> tuple[int, list]:
        st = json.loads((folder / _STATE).read_text())
        self.next_id, self.y_gate, self.owed = st["next_id"], st["y_gate"], st["owed"]
        self.n_inserted, self.particle_steps = st["n_inserted"], st["particle_steps"]
        self.rng.bit_generator.state = st["rng"]
        frames = []
        keys = ("t", "id", "x", "y", "z", "d", "light")
        while len(frames) < st["n_frames"]:
            z = np.load(folder / _FRAMES.format(len(frames)))
            n = len({k.rsplit("_", 1)[1] for k in z.files})
            frames += [{key: (float(z[f"{key}_{i}"]) if key == "t" else z[f"{key}_{i}"]) for key in keys}
                       for i in range(n)]
        del frames[st["n_frames"]:]        # frames saved after this state (a kill between the two writes)
        self.n_saved = len(frames)
        return int(st["k"]), frames


def under_mpi() -> bool:
    """True inside an MPI launch (MPICH's hydra, Open MPI or Slurm set these)."""
    return any(k in os.environ for k in ("PMI_RANK", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_RANK"))


def relaunch_under_mpi(nprocs: int, argv: list[str] | None = None) -> int:
    """Run this ``heap-synth dem`` command again as ``mpirun -np N python -m heapseg.synthetic ...``.

    ``--np`` is dropped from the arguments; inside an MPI launch already (a cluster's
    ``mpirun -np N heap-synth dem ...``) it is an InputError: the launcher sets the ranks.
    """
    if under_mpi():
        raise InputError("--np inside mpirun: the launcher already sets the number of processes; drop --np")
    mpirun = mpirun_path()
    if mpirun is None:
        raise InputError("--np needs mpirun: pip install mpich (or put an MPI launcher on PATH)")
    argv = list(sys.argv[1:] if argv is None else argv)
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--np":
            skip = True
        elif not a.startswith("--np="):
            out.append(a)
    return subprocess.call([mpirun, "-np", str(int(nprocs)), sys.executable, "-m", "heapseg.synthetic", *out])


class Progress:
    """One stderr line every ``every`` wall seconds: simulated time, atoms, atom-steps/s, time left."""

    def __init__(self, total_s: float, enabled: bool, every: float = 10.0):
        self.total, self.enabled, self.every = total_s, enabled, every
        self.t0 = self.last = time.perf_counter()
        self.steps0 = None

    def __call__(self, t_sim: float, natoms: int, particle_steps: float, force: bool = False):
        now = time.perf_counter()
        if self.steps0 is None:
            self.steps0, self.tsim0 = particle_steps, t_sim
        if not self.enabled or (now - self.last < self.every and not force):
            return
        self.last = now
        el = max(now - self.t0, 1e-9)
        rate = (particle_steps - self.steps0) / el
        done = max(t_sim - self.tsim0, 1e-12)
        left = el / done * (self.total - t_sim)
        print(f"heap-synth dem: t = {t_sim:.3f}/{self.total:.3f} s simulated, {natoms} atoms, "
              f"{rate:.3g} atom-steps/s, ~{left / 60:.1f} min left", file=sys.stderr, flush=True)


def simulate_quasi2d(p, progress: bool = True, staging: Path | None = None, resume: bool = False,
                     restart_every: int = 20000) -> DemRun:
    """Build (or resume) the quasi-2D heap, feed it for ``spinup`` seconds, then record ``seconds``.

    ``staging``: folder of the restart files (written every ``restart_every`` steps, at
    whole chunks); ``resume``: continue from them.  Returns the frames (on every rank).
    """
    t0 = time.perf_counter()
    fs = p.frame_steps
    chunk_frames = max(1, int(round(0.01 / p.frame_dt)))
    n_spin = int(round(p.spinup / p.frame_dt))
    n_film = int(round(p.seconds / p.frame_dt)) + 1
    can_resume = resume and staging is not None and (Path(staging) / _STATE).is_file()
    if resume and not can_resume:
        raise InputError(f"--resume: no restart files in {staging}")
    restart = None
    if can_resume:
        restart = str(Path(staging) / json.loads((Path(staging) / _STATE).read_text())["restart"])
    heap = SlabHeap(p, restart=restart)
    k, frames = heap.load(Path(staging)) if can_resume else (0, [])
    if not can_resume:
        heap.build()
    run = DemRun(params=p, lammps_version=int(heap.lmp.version()))
    prog = Progress((n_spin + n_film - 1) * p.frame_dt, progress and heap.rank == 0)
    since_save = 0
    while k < n_spin + n_film - 1:
        if k >= n_spin:
            if len(frames) == k - n_spin:
                frames.append(heap.record((k - n_spin) * p.frame_dt))
            nf = 1
        else:
            nf = min(chunk_frames, n_spin - k)
        heap.feed(nf * p.frame_dt)
        heap.run(nf * fs)
        k += nf
        since_save += nf * fs
        prog(k * p.frame_dt, int(heap.lmp.get_natoms()), heap.particle_steps)
        if staging is not None and since_save >= restart_every:
            heap.save(Path(staging), k, frames)
            since_save = 0
    frames.append(heap.record((n_film - 1) * p.frame_dt))
    prog(k * p.frame_dt, int(heap.lmp.get_natoms()), heap.particle_steps, force=True)
    run.frames = frames
    run.runtime_s = time.perf_counter() - t0
    run.n_steps = (n_spin + n_film - 1) * fs
    run.particle_steps = heap.particle_steps
    run.n_inserted = heap.n_inserted
    run.n_owed = heap.owed
    run.rank, run.nprocs = heap.rank, heap.nprocs
    run.log = [f"ranks {heap.nprocs}", f"resumed {bool(can_resume)}"]
    if heap.nprocs > 1:
        run.lmp = heap.lmp           # closed by run.finish() once rank 0 has written
    else:
        heap.lmp.close()
    return run
