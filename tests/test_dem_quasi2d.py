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
