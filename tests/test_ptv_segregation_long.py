"""S_D from a rendered video through the whole chain, against the exact trajectories.

A streamed synthetic steel/ceramic heap-flow video (the first 300 frames, about one
residence time, are start-up and not rendered) is written as AVI frame by frame together
with its exact trajectories, tracked by ``ptv.track`` and analysed by ``heap-ptv
segregation``.  The flow is simulated once: the truth comes from the trajectories file
written in the same pass, through the plain estimator of ``plain_truth.plain_sd`` (never
from ``ptv``).  S_D = 1.5 px = 0.15 d over 800 frames has the same relative precision as
the paper's glass-steel ratio (0.1 d) over ~1800 frames (the interval shrinks as
1/(S_D sqrt(duration)), docs/segregation.md).  Bounds: S_D within 25 % of the set value
with both signs right, and within 15 % of what the exact trajectories realise.  Measured:
S_D 1.305 px [1.23, 1.41], -13 % of the set value and -3.8 % of the exact trajectories' 1.357
(over 1200 frames: 1.312 px, -12.6 % and -4.8 %; 800 frames keep the suite under 5 minutes).  The wall
lies beyond the image so the surface rises slowly (v_r' = q/L) and stays in view.
"""

import json
import math

import pandas as pd
import pytest

from heapseg.geometry import Surface
from heapseg.ptv.cli import main as ptv_main
from heapseg.ptv import TrackParams, track
from heapseg.synthetic.video import HeapVideo
from heapseg.synthetic.writers import write_video

from plain_truth import plain_sd

N0, N1, SD, D = 300, 1100, 1.5, 10.0


@pytest.mark.slow
def test_long_tracked_video_recovers_sd(tmp_path):
    video = HeapVideo.fitting(N1, shape=(540, 560), x1=1600.0, diameter_px=D, us_inlet=4.0, delta=80.0,
                              D=0.08, sd=SD, heavy_material="steel", light_material="ceramic", seed=3)
    write_video(video, tmp_path / "video.avi", "avi", start=N0, stop=N1, trajectories=tmp_path / "traj.csv.gz",
                bed="none", progress=False)
    s0 = video.surface_at(N0)
    x_end = video.shape[1] - 10.0          # the part of the surface in view
    track(tmp_path / "video.avi", D, tmp_path / "trk", surface=Surface(s0.x0, s0.y0, x_end, float(s0.y_at(x_end))).points,
          params=TrackParams(D, polarity="both"), progress=False)
    assert ptv_main(["segregation", str(tmp_path / "trk"), "--density-ratio", "3.04", "--diameter", str(D)]) == 0

    kin = json.loads((tmp_path / "trk" / "kinematics.json").read_text())
    assert kin["n_frames"] == N1 - N0
    assert kin["S_D_light"] > 0 > kin["S_D_heavy"]
    assert kin["S_D"] == pytest.approx(SD, rel=0.25)
    lo, hi = kin["S_D_ci"]
    assert lo < kin["S_D"] < hi and lo > 0          # significant
    tj = pd.read_csv(tmp_path / "traj.csv.gz").rename(columns={"id": "particle"})
    tr = video.truth()
    exact, _, _ = plain_sd(tj, {"delta": tr["delta_px"], "k": tr["k"], "us_inlet": tr["us_inlet_px_per_frame"],
                                "us_slope": tr["us_slope_px_per_frame_per_px"], "L": tr["L_px"],
                                "L_view": Surface(s0.x0, s0.y0, x_end, float(s0.y_at(x_end))).length})
    assert kin["S_D"] == pytest.approx(exact, rel=0.15)
    assert kin["C"] == pytest.approx(exact / (D * math.log(3.04)), rel=0.15)   # the truth's C, at S_D's bound
