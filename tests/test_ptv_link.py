"""ptv.locate and ptv.link on small rendered frames with known motion."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from heapseg.geometry import Surface
from ptv.link import LinkParams, link_frames
from ptv.locate import LocateParams, label_species, learn_species, locate_frame

D = 8.0


def _layer(nx=40, nz=10, seed=0):
    """Rows of beads under a horizontal surface at y = 3d, lattice like a dense layer."""
    rng = np.random.default_rng(seed)
    xs, zs = [], []
    for j in range(nz):
        xs.append(np.arange(nx) * 1.05 * D + (j % 2) * D / 2 + rng.normal(0, 0.05 * D, nx))
        zs.append(np.full(nx, -(0.5 + 0.92 * j) * D) + rng.normal(0, 0.03 * D, nx))
    x, z = np.concatenate(xs), np.concatenate(zs)
    diam = D * 0.93 * (1 + 0.1 * rng.uniform(-1, 1, x.size))
    light = rng.random(x.size) < 0.5
    return x, z, diam, light


def _shear_video(n_frames=12, us=0.5, k=2.3, delta_d=7.0, seed=0):
    """Frames of a shear flow u = us d exp(k z/delta) (rows never wrap), with exact positions."""
    from synthetic.render import RenderStyle, render_frame

    x, z, diam, light = _layer(seed=seed)
    top = 3 * D
    shape = (int(top + 10 * D + 2 * D), int(40 * 1.05 * D + n_frames * us * D + 2 * D))
    frames, truth = [], []
    rng = np.random.default_rng(seed + 1)
    for t in range(n_frames):
        X, Y = x.copy(), top - z
        frames.append(render_frame(shape, X, Y, diam, light, style=RenderStyle.experiment(), rng=t))
        truth.append(np.c_[X, Y])
        x = x + us * D * np.exp(k * (z / D) / delta_d) + rng.normal(0, 0.02 * D, x.size)
    return frames, truth, light, Surface(0, top, shape[1] - 1, top)


@pytest.fixture(scope="module")
def shear():
    frames, truth, light, surf = _shear_video()
    feats = []
    for i, img in enumerate(frames):
        f = locate_frame(img, LocateParams(D))
        dd, ii = cKDTree(truth[i]).query(f[["x", "y"]].to_numpy())
        feats.append(f.assign(frame=i, tid=np.where(dd < D / 3, ii, -1)))
    return pd.concat(feats, ignore_index=True), truth, light, surf


def test_locate_finds_dense_beads_and_species(shear):
    feats, truth, light, surf = shear
    f0 = feats[feats.frame == 0]
    assert (f0["tid"] >= 0).all()                       # no false detections
    inner = (truth[0][:, 0] > 1.5 * D)                  # beads cut by the left edge may be missed
    assert np.isin(np.flatnonzero(inner), f0["tid"]).mean() > 0.98
    dd, _ = cKDTree(truth[0]).query(f0[["x", "y"]].to_numpy())
    assert np.sqrt(np.mean(dd ** 2)) < 0.4             # px, at 8 px beads with noise and blur
    model = learn_species(feats["appearance"])
    names, conf = label_species(f0["appearance"], model)
    assert np.mean((names == "light") == light[f0["tid"]]) >= 0.98
    assert np.all((conf >= 0.5) & (conf <= 1))


def test_locate_dark_polarity_on_inverted_image(shear):
    from synthetic.render import RenderStyle, render_frame

    x, z, diam, light = _layer(seed=3)
    img = render_frame((140, 360), x + D, 3 * D - z, diam, light, style=RenderStyle.experiment())
    f = locate_frame(255 - img, LocateParams(D, polarity="dark"))
    dd, _ = cKDTree(np.c_[x + D, 3 * D - z]).query(f[["x", "y"]].to_numpy())
    assert len(f) > 0.9 * np.sum((x + D > D) & (x + D < 360 - D)) and np.median(dd) < 0.5


@pytest.mark.parametrize("engine", ["fast", "trackpy"])
def test_predictive_linking_at_half_a_diameter_per_frame(shear, engine):
    feats, truth, light, surf = shear
    tr = link_frames(feats, LinkParams(D, engine=engine), surf)
    tr = tr.sort_values(["particle", "frame"])
    same = tr["particle"].to_numpy()[1:] == tr["particle"].to_numpy()[:-1]
    tid = tr["tid"].to_numpy()
    ok = (tid[1:] == tid[:-1]) & (tid[1:] >= 0)
    assert same.sum() > 0.9 * (len(feats) - feats.frame.eq(0).sum())
    assert ok[same].mean() >= 0.99
    # stub filter: no track shorter than 3 detections survives
    assert tr.groupby("particle").size().min() >= 3


def test_seed_velocity_recovers_profile_without_linking(shear):
    from ptv.link import _Grid, seed_velocity

    feats, truth, light, surf = shear
    grid = _Grid(surf, D, 8.0, 1.0, -10 * D, D)
    xy = [feats[feats.frame == i][["x", "y"]].to_numpy() for i in range(4)]
    v, n = seed_velocity(xy, grid, D)
    vz = v.reshape(grid.nx, grid.nz, 2)[2]                 # one column of cells
    zc = grid.z0 + grid.hz * (np.arange(grid.nz) + 0.5)
    sel = (zc < -0.5 * D) & (zc > -8 * D)
    expect = 0.5 * D * np.exp(2.3 * (zc[sel] / D) / 7.0)
    assert np.all(np.abs(vz[sel, 0] - expect) < 0.12 * D)   # within a histogram bin or two
    assert np.all(np.abs(vz[sel, 1]) < 0.15 * D)


def test_no_particles_is_an_error():
    from heapseg.errors import InputError

    with pytest.raises(InputError):
        link_frames(pd.DataFrame(columns=["frame", "x", "y"]), LinkParams(D), Surface(0, 0, 10, 1))
    with pytest.raises(InputError):
        LinkParams(D, engine="magic")
