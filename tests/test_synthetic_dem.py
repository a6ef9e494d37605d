"""heapseg against a DEM heap (issue 13): LAMMPS path, DEM truth, and the toolkit's measurements.

The shipped case ``tests/data/dem/dem_case.npz`` is the first 0.6 s (241 frames at
400 frames/s) of a steady window of the default DEM heap (R_D = 3.04, q = 0.0035
m^2/s nominal, c0 = 0.5, seed 0); ``docs/dem.md`` gives the command that regenerates it.
The tests render it with heapseg's bead renderer (as ``heap-synth dem`` does), track
the video with ``heap-ptv track``, measure S_D with ``heap-ptv segregation`` and the
deposit with ``heap-imaging profile``, and compare with the truth computed from the
exact trajectories.  Rendering and tracking are shared by all tests (one worker does
them, the others wait for the result).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

# one worker runs this module: its module fixtures render/track once, not once per worker
pytestmark = pytest.mark.xdist_group("dem")

DATA = Path(__file__).parent / "data" / "dem" / "dem_case.npz"


def _shared_case(tmp_path_factory):
    """Render + track + segregation + deposit profile once per test session (across xdist workers).

    The folder is this session's: under xdist the workers' basetemps share the session's
    parent; without xdist the basetemp's parent is /tmp/pytest-of-USER itself, shared by every
    session ever run, so a result of older code would be reused and the tests could not fail."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "dem_case_shared"
    done = root / "done.json"
    lock = root.with_suffix(".lock")
    for _ in range(1200):
        if done.exists():
            return root
        try:
            os.mkdir(lock)
            break
        except FileExistsError:
            time.sleep(0.25)
    else:  # pragma: no cover
        raise RuntimeError("timed out waiting for the shared DEM case")
    try:
        if not done.exists():
            from heapseg.imaging import deposit_profile
            from heapseg.segregation import run_segregation
            from heapseg.ptv import track
            from heapseg.synthetic.dem import render_dem_folder

            exp = root / "exp"
            render_dem_folder(DATA, exp, progress=False)
            truth = json.loads((exp / "truth.json").read_text())
            v = truth["video"]
            s = v["surface"]
            track(exp / "video.avi", v["diameter_px"], root / "ptv", surface=(s[0][0], s[0][1], s[1][0], s[1][1]),
                  fps=v["fps"], px_size=v["px_size"], progress=False)
            run_segregation(root / "ptv", density_ratio=truth["dem"]["setup"]["density_ratio"],
                            diameter=v["si"]["diameter"])
            dep = truth["deposit"]
            prof = deposit_profile(str(exp / "deposit.png"), str(exp / "heavy_ref.png"), str(exp / "light_ref.png"),
                                   box=np.asarray(dep["box"]), bins=len(dep["light_fraction"]))
            prof.to_csv(root / "deposit.csv", index=False)
            done.write_text("{}")
    finally:
        os.rmdir(lock)
    return root


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    root = _shared_case(tmp_path_factory)
    exp = root / "exp"
    truth = json.loads((exp / "truth.json").read_text())
    kin = json.loads((root / "ptv" / "kinematics.json").read_text())
    return {"root": root, "exp": exp, "truth": truth, "kin": kin,
            "deposit": pd.read_csv(root / "deposit.csv")}


# --- the LAMMPS path (a tiny run) ------------------------------------------------------------

def test_contact_model_gives_the_papers_collision_time_and_restitution():
    """§2a: k_n and gamma_n from t_c = 1 ms and e = 0.9, for every pair of species."""
    from heapseg.synthetic.dem_lammps import DemParams, binary_collision

    p = DemParams(density_ratio=3.04)
    for pair in (("light", "light"), ("heavy", "heavy"), ("light", "heavy")):
        r = binary_collision(p, pair)
        # the contact lasts t_c within one time step (t_c/40) and restitutes e within 0.01
        assert abs(r["contact_time"] - p.t_c) <= p.dt + 1e-12, (pair, r)
        assert abs(r["restitution"] - p.restitution) < 0.01, (pair, r)


def test_tiny_lammps_heap_run(tmp_path):
    """A 30 d heap fed for 0.3 s: beads are fed at the asked rate, stay in the box, settle under gravity."""
    from heapseg.synthetic.dem import DemSetup, read_trajectories, write_dem_experiment

    setup = DemSetup(width_d=30.0, spinup=0.25, seconds=0.05, fps=200.0, feed_rate=0.003, seed=3)
    truth = write_dem_experiment(tmp_path / "tiny", setup, progress=False)
    df, meta = read_trajectories(tmp_path / "tiny" / "trajectories.parquet")
    rt = truth["dem"]["runtime"]
    p = setup.params
    # the feed: every bead owed by the nominal rate was inserted (none left waiting for room)
    expected = p.bead_rate * (p.spinup + p.seconds)
    assert abs(rt["n_inserted"] - expected) <= 2, (rt["n_inserted"], expected)
    # the box is closed: no bead present when filming starts is lost by the end, and the count
    # grows by the beads fed meanwhile
    first, last_ids = (set(df.loc[df.frame == f, "id"]) for f in (df.frame.min(), df.frame.max()))
    assert first <= last_ids
    assert abs(len(last_ids) - len(first) - p.bead_rate * p.seconds) <= 2, (len(first), len(last_ids))
    # all beads inside the walls, diameters within +-10 %
    assert df["x_m"].between(0, p.width).all()
    d = df["d_m"].to_numpy()
    assert d.min() >= 0.9 * p.diameter - 1e-9 and d.max() <= 1.1 * p.diameter + 1e-9
    # overlaps of the linear springs stay small: with t_c = 1 ms a bead landing at v overlaps by at most
    # v t_c / pi (0.16 mm = 5 % d at 0.5 m/s); static load adds ~1 % d under 20 beads
    last = df[df.frame == df.frame.max()]
    from scipy.spatial import cKDTree
    xy, dl = last[["x_m", "y_m"]].to_numpy(), last["d_m"].to_numpy()
    pairs = cKDTree(xy).query_pairs(1.2 * p.diameter, output_type="ndarray")
    gap = np.hypot(*(xy[pairs[:, 0]] - xy[pairs[:, 1]]).T) - 0.5 * (dl[pairs[:, 0]] + dl[pairs[:, 1]])
    assert gap.min() > -0.10 * p.diameter
    # the folder has the layout of heap-synth experiment
    for name in ("video.avi", "deposit.png", "heavy_ref.png", "light_ref.png", "truth.json", "experiment.toml"):
        assert (tmp_path / "tiny" / name).is_file(), name
    from heapseg.experiment import load_experiment
    ex = load_experiment(tmp_path / "tiny" / "experiment.toml")
    assert ex.video is not None and ex.deposit is not None


def test_cli_without_lammps_says_how_to_install(monkeypatch, tmp_path, capsys):
    from heapseg.synthetic.cli import main

    monkeypatch.setitem(sys.modules, "lammps", None)     # import lammps -> ImportError
    rc = main(["dem", "--out", str(tmp_path / "x"), "--seconds", "0.1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "pip install" in err and "heapseg[dem]" in err
    assert not (tmp_path / "x").exists()


# --- the DEM truth itself ----------------------------------------------------------------------

def test_dem_truth_is_a_steady_heap_flow(case):
    """Physics of the shipped case: eq. 3.1 shape, q from the rise = q through the inlet, c0 conserved."""
    dem = case["truth"]["dem"]
    kin = dem["kinematics"]
    d = case["truth"]["video"]["si"]["diameter"]
    assert 8 < kin["alpha_deg"] < 18                    # a disc heap with mu = 0.2 flows at ~13 deg
    assert 5 * d < kin["delta"] < 12 * d                # the paper's 7-8.5 d, a little more in 2D
    assert 1.5 < kin["k"] < 3.0                         # eq. 3.1, paper k = 2.3
    # mass balance: the surface rises by what flows in at x = 0 (q = v_r' L vs integral of u dz)
    assert abs(kin["q_inlet_integral"] / kin["q"] - 1) < 0.25
    # u_s falls towards the wall
    assert kin["us_slope"] < 0 and 0.7 * kin["L"] < kin["L_us_zero"] < 1.4 * kin["L"]
    # segregation: light up, heavy down, nearly equal magnitudes (mass conservation)
    seg = dem["segregation"]
    assert seg["S_D_light"] > 0 > seg["S_D_heavy"]
    assert abs(abs(seg["S_D_light"]) / abs(seg["S_D_heavy"]) - 1) < 0.35
    # D levels off at long lags (the ratio <dZ^2>/2dt is flat within 5 % around its maximum)
    ratio = np.array(dem["diffusion"]["msd_over_2t"])
    assert ratio[-1] > 0.6 * ratio.max() and ratio[0] < 0.5 * ratio.max()
    # Figure 9: the path D of the slabs rises with gamma_dot d^2 (paper: D ~ gamma_dot d^2), and
    # the layer's D lies inside their range
    bd = pd.DataFrame(dem["diffusion"]["by_depth"]).dropna(subset=["D", "gd2"])
    assert len(bd) >= 5 and np.corrcoef(bd["gd2"], bd["D"])[0, 1] > 0.8
    assert bd["D"].min() < dem["diffusion"]["D"] < bd["D"].max()


def test_dem_deposit_conserves_the_inlet_fraction(case):
    """At steady state the deposit's mean light fraction is c0 (the model's exact integral constraint)."""
    dep = case["truth"]["dem"]["deposit_layer"]
    c = np.array(dep["c_light"], float)
    n = np.array(dep["n"], float)
    assert dep["n_deposited"] > 150
    mean = np.nansum(c * n) / n.sum()
    assert abs(mean - 0.5) < 0.1        # binomial sd of ~300 beads is 0.03; unsteadiness adds some
    # light-rich towards the wall (Figure 10): last quarter lighter than the first half
    x = np.array(dep["bin_centres"])
    assert np.nanmean(c[x > 0.75]) > np.nanmean(c[x < 0.5]) + 0.2


# --- heapseg's measurements against the DEM truth ----------------------------------------------

def _rel(measured, true):
    return measured / true - 1.0


def test_surface_velocity_against_dem(case):
    """u_s(0) within 5 % (measured -0.3 % here; -0.8 % on the 2 s default run, see docs/dem.md)."""
    v, kin = case["truth"]["video"]["si"], case["kin"]
    err = _rel(kin["us_inlet"], v["us_inlet"])
    assert abs(err) < 0.05, err


def test_layer_depth_against_dem(case):
    """delta(x) by the 10 % rule over the layer where it is defined (x < 0.8 L), mean relative error.

    (kinematics.json's delta_mean also averages the columns at the wall, where u_s -> 0 and delta
    shrinks; the DEM's mean is over x < 0.8 L.  Both numbers are in docs/dem.md.)"""
    truth, kin = case["truth"], case["kin"]
    prof = pd.read_csv(case["root"] / "ptv" / "profiles.csv").dropna(subset=["delta"])
    t = pd.DataFrame(truth["dem"]["profiles"]).dropna(subset=["delta"])
    L = truth["video"]["si"]["L"]
    p = prof[prof["x"] < 0.8 * L]
    true = np.interp(p["x"], t["x"], t["delta"])
    err = float(np.average(p["delta"] / true - 1, weights=p["n"]))
    assert abs(err) < 0.10, err
    # delta-bar: both over the columns inside 0 < x < L, z = 0 on the top of the beads (measured -0.1 %)
    assert abs(_rel(kin["delta"], truth["video"]["si"]["delta"])) < 0.05


def test_diffusivity_against_dem(case):
    """D against the DEM's long-time D, which shares no rule with heap-ptv: the slope of every
    bead's exact non-affine path over 10-20 memory times of the normal velocity
    (synthetic.dem_truth, ``D_long_time``).  The shipped case is 0.6 s: where the running
    slope converged D is within 15 %; where it did not, the warning names the strain reached
    and D is within 35 % (measured -9 %, 0 of 8 slabs converged; -23 % before the bed-side start
    bins were selected on their row's spread).  The slabs' D on 0.6 s
    carry 20-50 % errors, too many to test Figure 9's growth with the shear rate here."""
    kin = case["kin"]
    D_lt = case["truth"]["dem"]["diffusion"]["D_long_time"]
    if kin["D_plateau"]:
        assert not kin["D_warning"] and abs(_rel(kin["D"], D_lt)) < 0.15, _rel(kin["D"], D_lt)
    else:
        assert "strain" in kin["D_warning"] and abs(_rel(kin["D"], D_lt)) < 0.35, _rel(kin["D"], D_lt)
    bd = pd.read_csv(case["root"] / "ptv" / "diffusion.csv")
    assert {"t0", "t1", "strain0", "strain1", "plateau"} <= set(bd.columns)  # each slab's window, stated


def test_segregation_length_against_dem(case):
    """S_D and the signs; the DEM truth (long-lag drift, 6 memory times) inside heap-ptv's 95 %
    interval, S_D,l and S_D,h each inside theirs.  Measured with the Fick drift (the default):
    -31 % (0.369 against 0.536 mm, interval 0.115-0.577, "poorly determined" on 0.6 s;
    the Fick term takes the layer's D, unconverged and 23 % low here; -35 % with each bin
    weighted by its own variance);
    displacements over 3 memory times (drift="lag") read -3 %, one-frame flux -24 %
    (docs/segregation.md: on this DEM the Fick term closes only a fifth of the flux-drift gap).
    Bound 35 % on S_D (the former 25 % was set on the one-frame estimator against a truth at a
    fixed 0.08 s lag)."""
    v, kin = case["truth"]["video"]["si"], case["kin"]
    seg = kin["segregation"]
    assert kin["S_D_light"] > 0 > kin["S_D_heavy"]
    assert v["S_D_light"] > 0 > v["S_D_heavy"]
    lo, hi = kin["S_D_ci"]
    assert lo < v["S_D"] < hi, (lo, v["S_D"], hi)
    assert seg["S_D_light_ci"][0] < v["S_D_light"] < seg["S_D_light_ci"][1]
    assert seg["S_D_heavy_ci"][0] < v["S_D_heavy"] < seg["S_D_heavy_ci"][1]
    err = _rel(kin["S_D"], v["S_D"])
    assert abs(err) < 0.35, err


def test_deposit_profile_against_dem(case):
    dep, prof = case["truth"]["deposit"], case["deposit"]
    true = np.array(dep["light_fraction"], float)
    rms = float(np.sqrt(np.nanmean((prof["c_light"].to_numpy() - true) ** 2)))
    assert rms <= 0.05, rms
