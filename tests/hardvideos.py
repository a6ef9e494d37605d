"""Rendered synthetic heap videos that violate the old PTV assumptions (issue 11), made once.

Grains with velocity memory (AR(1) fluctuation velocity, correlation time ``tau``
frames, normal and streamwise), oblique light (species-dependent centroid offsets),
+-10 % sizes, camera noise, 300 tracked frames, steel/ceramic, segregating.  Each
video is rendered and tracked once per machine and test session: the result folder
is cached under pytest's shared base temp (a lock file serialises xdist workers).

The truth of every test comes from :func:`exact_tracks` -- the generator's exact
trajectories in the exact rising frame -- through short plain estimators written in
the tests, never from ``heapseg.ptv``.
"""

from __future__ import annotations

import fcntl
from pathlib import Path

import numpy as np
import pandas as pd

D_PX = 8.0          # bead diameter
N0, N1 = 150, 450    # start-up frames (not tracked), last frame
SD = 1.6            # S_D = 0.2 d (twice glass-steel, so 300 frames give a significant fit)
DIFF = 0.05         # long-time D, px^2/frame


def make_video(tau: float, n1: int = N1, **kw):
    from heapseg.synthetic.render import RenderStyle, light_direction
    from heapseg.synthetic.video import HeapVideo

    # light from the upper left, 45 degrees above the image plane: steel centroids move
    # ~1.3 px, ceramic ~0.6 px towards it (synthetic.render.centroid_offset)
    style = RenderStyle.experiment(light_dir=light_direction(240.0, 45.0))
    # the wall lies beyond the image (L ~ 1150 px): the surface rises slowly (v_r' ~ 0.07
    # px/frame, as in the experiment at 400 frames/s) and u_s falls by a third across the view
    return HeapVideo.fitting(n1, shape=kw.pop("shape", (290, 440)), x0=8.0, x1=1090.0, diameter_px=D_PX, size_spread=0.10,
                             us_inlet=3.2, delta=64.0, D=DIFF, sd=kw.pop("sd", SD), tau=float(tau), streamwise=1.0,
                             heavy_material="steel", light_material="ceramic", style=style, seed=11)


def _locked(base: Path, name: str, build):
    base.mkdir(parents=True, exist_ok=True)
    out = base / name
    with open(base / f".{name}.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        if not (out / "done").exists():
            build(out)
            (out / "done").write_text("ok")
    return out


def tracked(base: Path, tau: float) -> Path:
    """Folder with ``video.avi``, ``trajectories.csv.gz`` and the ``trk`` output of ptv.track."""
    from heapseg.ptv import TrackParams, track
    from heapseg.synthetic.writers import write_video

    def build(out):
        out.mkdir(parents=True, exist_ok=True)
        v = make_video(tau)
        write_video(v, out / "video.avi", "avi", trajectories=out / "traj.csv.gz", start=N0, stop=N1,
                    bed="none", progress=False)
        track(out / "video.avi", D_PX, out / "trk", surface=view_surface(v).points,
              params=TrackParams(D_PX, polarity="both"), progress=False)

    return _locked(base, f"hard_tau{tau:g}", build)


def view_surface(video, frame=N0):
    """The exact surface at ``frame``, cut at 10 px from the image's right edge (the view)."""
    from heapseg.geometry import Surface

    s0 = video.surface_at(frame)
    x_end = video.shape[1] - 10.0
    return Surface(s0.x0, s0.y0, x_end, float(s0.y_at(x_end)))


def exact_tracks(video, start=N0, stop=N1, zmin_d=2.0):
    """Exact trajectories in the exact rising frame (xs from the current feed-zone edge)."""
    parts = []
    zmin = -video.delta - zmin_d * video.diameter_px
    for st in video.states(start, stop):
        m = st.flowing | (st.zs > zmin)
        parts.append(pd.DataFrame({"frame": st.frame - start, "particle": st.ids[m], "xs": st.xs[m],
                                   "zs": st.zs[m], "flowing": st.flowing[m],
                                   "species": np.where(st.light[m], "light", "heavy")}))
    df = pd.concat(parts, ignore_index=True)
    df["species_conf"] = 1.0
    return df
