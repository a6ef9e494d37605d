"""``heap-ptv track`` loads only what it uses: not trackpy (its centroid refinement is
ptv._peaks.refine_com; the trackpy Linker is an optional engine), not pims (.cine only), not
pyplot (the figures are made by Agg alone), not the segregation analysis.  A fresh process
tracks a small rendered clip and reports its modules."""

import json
import subprocess
import sys

from heapseg.synthetic.video import HeapVideo
from heapseg.synthetic.writers import write_video

CODE = r"""
import json, sys
from heapseg.ptv.cli import main
rc = main(["track", sys.argv[1], "--diameter-px", "10", "--surface", "auto", "--out", sys.argv[2],
           "--workers", "0"])
mods = sorted(m for m in sys.modules if m.split(".")[0] in ("trackpy", "pims", "matplotlib", "heapseg"))
print(json.dumps({"rc": rc, "modules": mods}))
"""


def test_track_imports_only_what_it_uses(tmp_path):
    clip = tmp_path / "clip"
    write_video(HeapVideo(shape=(240, 480), n_frames=8, seed=2,
                          surface=(10.0, 40.0, 470.0, 40.0 + 460 * 0.364)), clip, "png", progress=False)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-c", CODE, str(clip), str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["rc"] == 0, r.stderr
    mods = set(res["modules"])
    assert (out / "kinematics.png").stat().st_size > 10_000 and (out / "diffusion.png").stat().st_size > 10_000
    assert "matplotlib.figure" in mods  # the figures were drawn here...
    assert not any(m.split(".")[0] in ("trackpy", "pims") for m in mods), sorted(mods)
    assert "matplotlib.pyplot" not in mods  # ...without pyplot
    assert "heapseg.segregation" not in mods
