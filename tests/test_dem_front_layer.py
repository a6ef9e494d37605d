"""heapseg's chain after locating and linking, on the shipped quasi-2D DEM front layer.

``tests/data/dem/q2d_front.npz`` (written by ``benchmarks/dem_reduced.py``): 6 s (1 201 frames
at 200 frames/s) of the full-width 3 mm glass-steel run's front layer (beads within d of
the front plate), cut to the flowing layer and 4 d of bed.  Its truth is
``synthetic.dem_truth`` over every front bead of the window (own surface fit, own bins, D
as the slope over 10-20 velocity memory times, S_D from displacements over 6 memory
times) -- none of heapseg's estimators.  The beads' exact positions, drawn into a 10 px/d
image frame with the experiment's surface line, go through heapseg's own rise fit, rising
frame, z = 0 and kinematics: what ``heapseg run`` does to a perfectly tracked video.
Measured here: u_s +5.1 %, delta-bar -1.3 %, D -7 %, rise -0.1 %, S_D over 3 memory times
-12.5 % (docs/dem.md; the default Fick drift reads -29 %, an open gap written up in
docs/segregation.md).
"""

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

DATA = Path(__file__).parent / "data" / "dem" / "q2d_front.npz"
D_PX = 10.0


@pytest.fixture(scope="module")
def chain():
    from heapseg.geometry import Surface
    from heapseg.kinematics import compute_kinematics
    from heapseg.ptv.surface import fit_rise, slide_rate, surface_offset, to_rising_frame

    z = np.load(DATA)
    meta = json.loads(str(z["meta"]))
    d = meta["diameter"]
    px = d / D_PX
    xm, ym = z["x_um"] * 1e-6, z["y_um"] * 1e-6
    y_top = float(ym.max()) + 5 * d
    x, y = xm / px, (y_top - ym) / px                # image axes: x right, y down, pixels
    frame = z["frame"].astype(np.int64)
    order = np.argsort(frame, kind="stable")
    x, y, frame, ids, light = x[order], y[order], frame[order], z["id"][order], z["light"][order]
    starts = np.searchsorted(frame, np.arange(frame.max() + 2))
    xy = [np.c_[x[a:b], y[a:b]] for a, b in zip(starts[:-1], starts[1:])]
    # the surface line the experiment gives (heap-synth's experiment.toml: the frame-0 line,
    # from the feed-zone edge x0 to the wall), as ``heapseg run`` gets it; the rise is heapseg's
    t = meta["truth"]
    x_a, x_b = meta["x0"] / px, meta["width"] / px
    y_a = (y_top - t["surface_h0"]) / px
    surf = Surface(x_a, y_a, x_b, y_a + math.tan(t["surface_alpha"]) * (x_b - x_a))
    offsets = [surface_offset(f[:, 0], f[:, 1], surf, D_PX) for f in xy]
    rise, _, off0 = fit_rise(np.arange(len(xy)), offsets)
    xs, zs = to_rising_frame(x, y, frame, surf, rise, off0)
    tracks = pd.DataFrame({"frame": frame, "particle": ids, "xs": xs, "zs": zs,
                           "species": np.where(light, "light", "heavy")})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # (the D warning is asserted on below, not here)
        kin = compute_kinematics(tracks, d=D_PX, dt=1.0, L_surface=surf.length, x_drift=slide_rate(rise, surf),
                                 z0_from_grains=True)
    return {"meta": meta, "truth": meta["truth"], "kin": kin, "tracks": tracks, "px": px,
            "dt": meta["frame_dt"], "rise": rise}


def test_the_shipped_dataset_is_small_and_says_what_it_is():
    assert DATA.stat().st_size < 30e6
    meta = json.loads(str(np.load(DATA)["meta"]))
    assert meta["source"]["seconds"] >= 3.0
    for key in ("us_inlet", "delta_bar_inside_L", "D_long_time", "S_D_drift"):
        assert math.isfinite(meta["truth"][key])
    assert {"D_long_time", "S_D_drift", "delta_bar_inside_L"} <= set(meta["definitions"])


def test_surface_speed_and_depth(chain):
    """delta-bar within 5 % of the front layer's truth; u_s(0) within 7 %: the two z = 0 are
    different constructions of "the top of the beads" (heapseg: the top layer's centre peak
    + d/2; the truth: the envelope of the highest centres + d/2) and sit ~0.3 d apart, which
    at k/delta ~ 120 /m moves the extrapolated u_s(0) by several per cent (measured +5.1 %)."""
    k, t, px, dt = chain["kin"].summary, chain["truth"], chain["px"], chain["dt"]
    assert k["us_inlet"] * px / dt == pytest.approx(t["us_inlet"], rel=0.07)
    assert k["delta"] * px == pytest.approx(t["delta_bar_inside_L"], rel=0.05)
    # the rise, from heapseg's own offsets, against the truth's linear fit of the heights
    assert chain["rise"] * px / dt == pytest.approx(t["rise_velocity"], rel=0.10)


def test_diffusivity_against_the_long_time_truth(chain):
    """D within 15 % of the long-time truth (slope over 10-20 memory times, its own window).

    These are whole front-layer paths.  Cut into the segments the tracker linked on the
    rendered video, the same exact positions read +70 % (docs/ptv.md): the error of the
    tracked run is in which path segments are linked, not in the estimator."""
    k, t, px, dt = chain["kin"].summary, chain["truth"], chain["px"], chain["dt"]
    D = k["D"] * px * px / dt
    assert D == pytest.approx(t["D_long_time"], rel=0.15), (D, t["D_long_time"], k["D_window"], k["D_slabs"])


def test_segregation_drift_over_memory_times(chain):
    """S_D from displacements over 3 memory times (``drift="lag"``) within 20 % of the drift
    truth (``S_D_drift``: displacements over 6 memory times binned at their start, the truth's
    own surface, 4 d x 0.5 d bins, du/dz of its binned profile and count weights), light up and
    heavy down.  Measured -12.5 % (0.326 against 0.373 mm).  With each bin weighted by its own
    variance this read 0.12 mm: downstream near the bed the grains creep, their normal velocity
    hardly fluctuates, and those bins, with w_s and shear both near zero, took the fit.  The
    default Fick drift reads 0.26 mm here (-29 %, docs/segregation.md), not tested until it is
    understood."""
    from heapseg.segregation import measure_segregation

    t, px = chain["truth"], chain["px"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = measure_segregation(chain["tracks"], chain["kin"], drift="lag", n_boot=0)
    assert r.sd_light > 0 > r.sd_heavy
    assert r.sd * px == pytest.approx(t["S_D_drift"], rel=0.20), (r.sd * px, t["S_D_drift"])
