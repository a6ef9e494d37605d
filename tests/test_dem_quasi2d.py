"""The quasi-2D DEM heap (``heap-synth dem --geometry quasi2d``): spheres between two plates.

One small case (4 mm beads, a 0.12 m heap, gap 16 mm = 4 d, 0.3 s) is run once for the
module; the tests check the plates (no bead outside the gap), conservation (beads fed =
beads in the box), the camera's front layer, and the resume from restart files.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

pytestmark = pytest.mark.xdist_group("dem")

D, GAP, WIDTH = 0.004, 0.016, 0.12


def _setup(**kw):
    from heapseg.synthetic.dem import DemSetup, geometry_options

    base = dict(feed_rate=0.002, spinup=0.2, seconds=0.1, fps=200.0, seed=4,
                **geometry_options("quasi2d", D, WIDTH, GAP))
    base.update(kw)
    return DemSetup(**base)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from heapseg.synthetic.dem import write_dem_experiment

    out = tmp_path_factory.mktemp("q2d") / "exp"
    setup = _setup()
    truth = write_dem_experiment(out, setup, progress=False)
    tab = pd.read_parquet(out / "trajectories.parquet")
    return {"out": out, "setup": setup, "truth": truth, "tab": tab}


def test_no_bead_outside_the_gap(small):
    """The plates (fix wall/gran at z = 0 and T) hold every sphere: r - o <= y_gap <= T - r + o.

    o bounds a soft contact's overlap: a linear spring stopped from speed v overlaps by at most
    v t_c / pi; no bead is faster than a free fall through the box, v = sqrt(2 g H)."""
    p = small["setup"].params
    tab = small["tab"]
    r = 0.5 * tab["d_m"].to_numpy()
    gap = tab["y_gap"].to_numpy()
    o = np.sqrt(2 * 9.81 * p.height_d * p.diameter) * p.t_c / np.pi
    assert o < 0.5 * D                        # the bound is tight enough to catch a bead leaving
    assert np.all(gap >= r - o), (gap - r).min()
    assert np.all(gap <= GAP - r + o), (GAP - gap - r).min()
    assert tab["x_m"].between(0, WIDTH).all()


def test_beads_fed_are_beads_in_the_box(small):
    """Conservation: the beads in the box at the last frame are the pre-packed bed plus those fed."""
    rt = small["truth"]["dem"]["runtime"]
    p = small["setup"].params
    tab = small["tab"]
    n_first = int((tab["frame"] == tab["frame"].min()).sum())
    n_last = int((tab["frame"] == tab["frame"].max()).sum())
    ids_first = set(tab.loc[tab.frame == tab.frame.min(), "id"])
    ids_last = set(tab.loc[tab.frame == tab.frame.max(), "id"])
    assert ids_first <= ids_last                     # nobody leaves the box
    # every bead owed by the nominal rate was inserted (within the one left owed)
    assert abs(rt["n_inserted"] - p.bead_rate * (p.spinup + p.seconds)) <= 2
    # the beads inserted while filming are the growth of the count in the box
    fed_window = len(ids_last - ids_first)
    assert n_last - n_first == fed_window
    assert abs(fed_window - p.bead_rate * p.seconds) <= 2, (fed_window, p.bead_rate * p.seconds)


def test_camera_draws_only_the_front_layer(small):
    """The deposit still and truth describe the beads within d of the front plate, not the others."""
    import cv2

    from heapseg.synthetic.dem import front_layer

    out, tab = small["out"], small["tab"]
    truth = small["truth"]
    last = tab[tab.frame == tab.frame.max()]
    front = front_layer(last, D)
    back = last[last["y_gap"] >= D]
    assert len(front) and len(back)
    fl = truth["dem"]["front_layer"]
    assert fl["n_per_frame"] < fl["n_all_per_frame"]
    img = cv2.imread(str(out / "deposit.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    # centre pixels: a bead's centre is bright (ceramic) or has its specular spot (steel) only if drawn;
    # the back-layer centres that no front bead covers must show the dark background
    bg = np.median(img[img < np.percentile(img, 20)])
    x, y = front["x"].to_numpy(), front["y"].to_numpy()
    covered = np.zeros(img.shape, bool)
    yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
    rad = 0.5 * front["diameter_px"].to_numpy()
    for cx, cy, rr in zip(x, y, rad):
        lo_y, hi_y = int(max(cy - rr - 2, 0)), int(min(cy + rr + 3, img.shape[0]))
        lo_x, hi_x = int(max(cx - rr - 2, 0)), int(min(cx + rr + 3, img.shape[1]))
        sub = (yy[lo_y:hi_y, lo_x:hi_x] - cy) ** 2 + (xx[lo_y:hi_y, lo_x:hi_x] - cx) ** 2 <= (rr + 1.5) ** 2
        covered[lo_y:hi_y, lo_x:hi_x] |= sub
    bx, by = np.rint(back["x"].to_numpy()).astype(int), np.rint(back["y"].to_numpy()).astype(int)
    inside = (bx >= 0) & (bx < img.shape[1]) & (by >= 0) & (by < img.shape[0])
    bx, by = bx[inside], by[inside]
    free = ~covered[by, bx]
    assert free.sum() >= 5, free.sum()
    # the uncovered back-layer centres look like the background (not a bead's face)
    assert np.median(img[by[free], bx[free]]) < bg + 20, (np.median(img[by[free], bx[free]]), bg)
    # ... while the front-layer centres are drawn (brighter than the background)
    fx, fy = np.rint(x).astype(int), np.rint(y).astype(int)
    ok = (fx >= 0) & (fx < img.shape[1]) & (fy >= 0) & (fy < img.shape[0])
    assert np.median(img[fy[ok], fx[ok]]) > bg + 20


def test_truth_has_front_layer_and_gap_averaged_kinematics(small):
    truth = small["truth"]
    ga = truth["dem"]["gap_averaged"]
    v = truth["video"]["si"]
    for key in ("us_inlet", "delta", "q"):
        assert np.isfinite(ga["kinematics"][key]) and np.isfinite(v[key])
    # the plates' friction slows the front layer: its surface speed is not above the gap average by
    # more than the run's noise (a 0.1 s window: 30 %)
    assert v["us_inlet"] <= 1.3 * ga["kinematics"]["us_inlet"], (v["us_inlet"], ga["kinematics"]["us_inlet"])


def test_resume_continues_a_killed_run(tmp_path, small):
    """A run stopped after its first restart file resumes there and finishes with the same bead count."""
    from heapseg.synthetic.dem import staging_dir, write_dem_experiment
    from heapseg.synthetic.dem_quasi2d import simulate_quasi2d

    setup = small["setup"]
    out = tmp_path / "exp"
    staging = staging_dir(out)
    p = setup.params
    # a run stopped at 0.12 s: a run of that spin-up leaves the same restart files (the same
    # chunks, the same feed) as the full run would have left when killed there
    short = type(p)(**{**p.__dict__, "spinup": 0.12, "seconds": p.frame_dt})
    simulate_quasi2d(short, progress=False, staging=staging, restart_every=4000)
    st = json.loads((staging / "driver_state.json").read_text())
    assert st["k"] * p.frame_steps == 4000 and (staging / st["restart"]).is_file()
    truth = write_dem_experiment(out, setup, progress=False, resume=True, restart_every=4000)
    rt = truth["dem"]["runtime"]
    assert abs(rt["n_inserted"] - p.bead_rate * (p.spinup + p.seconds)) <= 2
    tab = pd.read_parquet(out / "trajectories.parquet")
    assert tab["frame"].nunique() == int(round(p.seconds / p.frame_dt)) + 1
    assert not staging.exists()          # removed once the folder is written
    # the resumed run fed the beads the uninterrupted one fed (the same feed; the trajectories
    # differ only by the wall contacts' history, restarted at the resume)
    assert abs(rt["n_inserted"] - small["truth"]["dem"]["runtime"]["n_inserted"]) <= 2


def test_plate_friction_sets_only_the_plates():
    """--plate-friction changes the bead-plate contacts' mu and nothing else; the disc heap,
    which has no plates, refuses it."""
    from heapseg.errors import InputError
    from heapseg.synthetic.dem_quasi2d import setup_commands_quasi2d

    def walls(cmds):
        return {c.split()[1]: c.split()[c.split().index("linear_history") + 3] for c in cmds
                if c.startswith("fix ") and "wall/gran" in c}

    same = setup_commands_quasi2d(_setup().params)
    assert walls(same) == {"sides": "0.2", "plates": "0.2"}       # the paper's identical properties
    other = setup_commands_quasi2d(_setup(plate_friction=0.05).params)
    assert walls(other) == {"sides": "0.2", "plates": "0.05"}
    assert [c for c in other if "wall/gran" not in c] == [c for c in same if "wall/gran" not in c]
    with pytest.raises(InputError, match="needs --geometry quasi2d"):
        from heapseg.synthetic.dem import DemSetup
        DemSetup(plate_friction=0.1)
    with pytest.raises(InputError, match=r"--plate-friction must be in \[0, 2\]"):
        _setup(plate_friction=-0.1)


# The driver of the two-rank run (every rank runs it; rank 0 writes the frames).  Before each
# insertion it fills the per-atom id slots past this rank's owned and ghost atoms with a huge id,
# what the full-size run found there (uninitialised memory: ids like 1416953008 and -65748944,
# read by LAMMPS's Atom::map_set when lammps_create_atoms had appended atoms over the ghosts
# without clearing them).  In the small heap those slots happen to hold zeros, which hid the
# crash; with them filled, the old driver segfaults at its second feed (the first with ghosts).
_MPI_DRIVER = r'''
import sys
import numpy as np
from heapseg.synthetic.dem import DemSetup, geometry_options
from heapseg.synthetic import dem_quasi2d as q

D, GAP, WIDTH = {D!r}, {GAP!r}, {WIDTH!r}
add = q.SlabHeap.add

def add_over_garbage(self, *args, **kw):
    lmp = self.lmp
    nall = lmp.extract_global("nlocal") + lmp.extract_global("nghost")
    nmax = lmp.extract_global("nmax")
    if nmax > nall:
        lmp.numpy.extract_atom("id", nelem=nmax)[nall:] = 2 ** 31 - 1
    return add(self, *args, **kw)

q.SlabHeap.add = add_over_garbage
setup = DemSetup(feed_rate=0.002, spinup=0.3, seconds=0.1, fps=200.0, seed=4,
                 **geometry_options("quasi2d", D, WIDTH, GAP))
run = q.simulate_quasi2d(setup.params, progress=False, staging=None)
if run.rank == 0:
    fr = run.frames
    np.savez(sys.argv[1], nprocs=run.nprocs, n_inserted=run.n_inserted, bead_rate=setup.params.bead_rate,
             n_frames=len(fr), **{{f"{{k}}_{{i}}": f[k] for i, f in enumerate(fr) for k in ("id", "x", "z", "d")}})
run.finish()
'''


def test_two_ranks_feed_past_the_old_crash(tmp_path):
    """``--np 2``: the heap runs under ``mpirun -np 2`` (0.4 s, past the 0.3-0.4 s where the
    full-size run segfaulted in lammps_create_atoms) and keeps its physics: every bead between
    the plates and inside the side walls, nobody lost, the beads fed while filming are the
    growth of the count in the box, and every bead owed was fed."""
    import subprocess
    import sys

    from heapseg.synthetic.dem_lammps import mpirun_path

    mpirun = mpirun_path()
    if mpirun is None:
        pytest.skip("no mpirun (pip install mpich)")
    script = tmp_path / "driver.py"
    script.write_text(_MPI_DRIVER.format(D=D, GAP=GAP, WIDTH=WIDTH))
    out = tmp_path / "frames.npz"
    res = subprocess.run([mpirun, "-np", "2", sys.executable, str(script), str(out)],
                         capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    z = np.load(out)
    assert int(z["nprocs"]) == 2
    n = int(z["n_frames"])
    assert n == 21
    p = _setup().params
    o = np.sqrt(2 * 9.81 * p.height_d * p.diameter) * p.t_c / np.pi      # as test_no_bead_outside_the_gap
    for i in range(n):
        r, gap, x = 0.5 * z[f"d_{i}"], z[f"z_{i}"], z[f"x_{i}"]
        assert np.all(gap >= r - o) and np.all(gap <= GAP - r + o), i
        assert np.all((x >= 0) & (x <= WIDTH)), i
        assert len(np.unique(z[f"id_{i}"])) == len(z[f"id_{i}"]), i        # each bead once
    first, last = set(z["id_0"].tolist()), set(z[f"id_{n - 1}"].tolist())
    assert first <= last                                                  # nobody leaves the box
    fed_window = len(last - first)
    assert len(last) - len(first) == fed_window
    rate = float(z["bead_rate"])
    assert abs(fed_window - rate * 0.1) <= 2, (fed_window, rate * 0.1)
    assert abs(int(z["n_inserted"]) - rate * 0.4) <= 2, (int(z["n_inserted"]), rate * 0.4)


def test_cli_resume_is_let_into_its_own_staging(tmp_path, monkeypatch):
    """``heap-synth dem --resume`` into the killed run's folder (only ``.dem-staging`` in it)
    passes the --out rule and reaches the run with ``resume``; without --resume, or with a file
    of the user's there too, the rule still refuses the folder (one line, exit 2)."""
    import heapseg.synthetic.dem as dem
    from heapseg.synthetic.cli import main

    out = tmp_path / "run"
    (out / ".dem-staging").mkdir(parents=True)
    (out / ".dem-staging" / "driver_state.json").write_text("{}")
    seen = {}

    def fake_write(o, setup, **kw):          # the run itself (LAMMPS) is not what is tested here
        seen.update(kw, out=o)
        return None                           # what an MPI rank other than 0 returns

    monkeypatch.setattr(dem, "write_dem_experiment", fake_write)
    monkeypatch.setattr(dem, "load_lammps", lambda: None)
    args = ["dem", "--geometry", "quasi2d", "--diameter", "0.004", "--width", "0.12", "--out", str(out)]
    assert main(args + ["--resume"]) == 0
    assert seen["resume"] is True and str(seen["out"]) == str(out)
    seen.clear()
    assert main(args) == 2 and not seen                   # a fresh run would write over the staging
    (out / "notes.txt").write_text("mine")
    assert main(args + ["--resume"]) == 2 and not seen    # a user's file: still refused
