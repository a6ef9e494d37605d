"""S_D from a long rendered video through the whole chain (issue 6's accuracy target).

A streamed synthetic steel/ceramic heap-flow video of 3300 frames (the first 300,
about one residence time, are start-up and not tracked) is written as AVI frame by
frame, tracked by ``ptv.track`` and analysed by ``heap-ptv segregation``.  The set
S_D = 1 px = 0.1 d is the paper's glass-steel ratio (0.29 mm for 3 mm beads).
Bounds: S_D within 25 % of the set value with both signs right, and within 10 %
of what the exact trajectories of the same video realise (the generator's overlap
relaxation realises ~90 % of the set S_D).  The wall lies beyond the image so the
surface rises slowly (v_r' = q/L) and stays in view for the whole video.
"""

import json
import math

import pytest

from heapseg.geometry import Surface
from heapseg.ptv.cli import main as ptv_main
from heapseg.ptv.pipeline import TrackParams, track
from heapseg.ptv.segregation import measure_segregation
from heapseg.synthetic.video import HeapVideo
from heapseg.synthetic.writers import write_video

from test_ptv_segregation import truth_tracks

N0, N1, SD, D = 300, 3300, 1.0, 10.0


def test_long_tracked_video_recovers_sd(tmp_path):
    video = HeapVideo.fitting(N1, shape=(580, 560), x1=1600.0, diameter_px=D, us_inlet=4.0, delta=80.0,
                              D=0.08, sd=SD, heavy_material="steel", light_material="ceramic", seed=3)
    write_video(video, tmp_path / "video.avi", "avi", start=N0, stop=N1, progress=False)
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
    exact = measure_segregation(*truth_tracks(video, start=N0), n_boot=20, warn=False)
    assert kin["S_D"] == pytest.approx(exact.sd, rel=0.10)
    assert kin["C"] == pytest.approx(kin["S_D"] / (D * math.log(3.04)))
