"""The moving frame of the kinematics (issue 11, item 4): x from the feed-zone edge as the
surface rises vertically, the edge's slide v_r sin(alpha) along the surface included, and
bed grains at rest in it.  Exact trajectories of a long synthetic heap whose surface rises
fast (the slide is ~9 % of L by the last frame); no rendering."""

import math

import numpy as np
import pandas as pd
import pytest

from heapseg.kinematics import Bins, compute_kinematics
from heapseg.ptv.surface import slide_rate, to_rising_frame
from heapseg.synthetic.video import HeapVideo


@pytest.fixture(scope="module")
def heap():
    a = math.radians(20.0)
    n, L = 300, 400.0
    y0 = 40 + 0.35 * n
    surf = (10.0, y0, 10.0 + L * math.cos(a), y0 + L * math.sin(a))
    v = HeapVideo(shape=(int(surf[3] + 90), int(surf[2] + 20)), n_frames=n, surface=surf, diameter_px=10.0,
                  us_inlet=4.0, delta=80.0, D=0.0, tau=0.0, relax=False, seed=2)
    rows = []
    for st in v.states(0, n):
        m = st.zs > -v.delta - 60.0
        rows.append(pd.DataFrame({"frame": st.frame, "particle": st.ids[m], "x": st.x[m], "y": st.y[m],
                                  "xs_true": st.xs[m], "zs_true": st.zs[m], "flowing": st.flowing[m]}))
    return v, pd.concat(rows, ignore_index=True)


def test_slide_is_several_percent_of_L(heap):
    v, t = heap
    tr = v.truth()
    slide = tr["vertical_rise_px_per_frame"] * math.sin(math.radians(tr["alpha_deg"])) * (v.n_frames - 1)
    assert slide > 0.05 * tr["L_px"]


def test_rising_frame_measures_x_from_the_current_feed_edge(heap):
    """Image positions -> (xs, zs) with the frame-0 surface and the normal rise reproduce the
    generator's coordinates in each frame's own surface (x from the current edge)."""
    v, t = heap
    tr = v.truth()
    s0 = v.surface_at(0)
    xs, zs = to_rising_frame(t["x"].to_numpy(), t["y"].to_numpy(), t["frame"].to_numpy(), s0,
                             tr["rise_velocity_px_per_frame"])
    np.testing.assert_allclose(xs, t["xs_true"], atol=1e-6)
    np.testing.assert_allclose(zs, t["zs_true"], atol=1e-6)
    # the slide rate is v_r sin(alpha)
    assert slide_rate(tr["rise_velocity_px_per_frame"], s0) == pytest.approx(tr["xs_drift_px_per_frame"], rel=1e-12)


def test_bed_grains_are_still_and_u_follows_eq_3_1(heap):
    """With the slide subtracted, bed grains have u = 0 and the flowing layer's u_s(0) and L
    are those of eq. 3.1.  Measured (slide 8.5 % of L): u_s(0) +2.0 %, L -0.2 %; the
    former frame (x from the frame-0 edge) read u_s(0) -3.9 % and L -1.6 %."""
    v, t = heap
    tr = v.truth()
    s0 = v.surface_at(0)
    xs, zs = to_rising_frame(t["x"].to_numpy(), t["y"].to_numpy(), t["frame"].to_numpy(), s0,
                             tr["rise_velocity_px_per_frame"])
    tracks = pd.DataFrame({"frame": t["frame"], "particle": t["particle"], "xs": xs, "zs": zs})
    drift = slide_rate(tr["rise_velocity_px_per_frame"], s0)
    bed = t[~t["flowing"]]
    # straight from the definition: dxs/dt of a bed grain is the slide, so u = dxs/dt - slide = 0
    b = tracks[~t["flowing"].to_numpy()].sort_values(["particle", "frame"])
    dxs = np.diff(b["xs"].to_numpy())[np.diff(b["particle"].to_numpy()) == 0]
    assert len(bed) > 1000 and np.abs(dxs - drift).max() < 1e-9
    k = compute_kinematics(tracks, v.diameter_px, 1.0, Bins(), L_surface=s0.length, x_drift=drift).summary
    assert k["us_inlet"] == pytest.approx(tr["us_inlet_px_per_frame"], rel=0.03)
    assert k["L"] == pytest.approx(tr["L_px"], rel=0.05)
    # without the slide subtracted, u is biased by v_r sin(alpha) (the former frame)
    k0 = compute_kinematics(tracks, v.diameter_px, 1.0, Bins(), L_surface=s0.length).summary
    assert abs(k0["k"] - tr["k"]) > abs(k["k"] - tr["k"])
