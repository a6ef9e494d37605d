"""ptv.locate and ptv.link on small rendered frames with known motion."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from heapseg.geometry import Surface
from heapseg.ptv.link import LinkParams, link_frames
from heapseg.ptv.locate import LocateParams, locate_frame
from heapseg.species import label_species, learn_species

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
    from heapseg.synthetic.render import RenderStyle, render_frame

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
    from heapseg.synthetic.render import RenderStyle, render_frame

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
    from heapseg.ptv.predict import _Grid
    from heapseg.ptv import seed_velocity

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


def _assign_brute(pred, new, r):
    """The assignment rule of PredictiveLinker, written out on the full distance matrix."""
    src = np.full(len(new), -1)
    if len(pred) == 0 or len(new) == 0:
        return src
    d2 = ((pred[:, None, :] - new[None, :, :]) ** 2).sum(-1)
    near = np.where(d2 < r * r, d2, np.inf)
    j1 = np.where(np.isfinite(near.min(1)), near.argmin(1), -1)
    i1 = np.where(np.isfinite(near.min(0)), near.argmin(0), -1)
    used = np.zeros(len(pred), bool)
    for s, j in enumerate(j1):
        if j >= 0 and i1[j] == s:
            src[j], used[s] = s, True
    pairs = sorted((d2[s, j], s, j) for s in range(len(pred)) for j in range(len(new))
                   if not used[s] and src[j] < 0 and d2[s, j] <= r * r)
    for _, s, j in pairs:
        if not used[s] and src[j] < 0:
            src[j], used[s] = s, True
    return src


@pytest.mark.parametrize("seed", range(6))
def test_compiled_assignment_follows_the_rule(seed):
    from heapseg.ptv.link import _assign

    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 300))
    # dense: many predictions compete for the same features (the greedy stage matters)
    pred = rng.uniform(0, 60, (n, 2))
    new = np.concatenate([pred + rng.normal(0, 1.5, (n, 2)), rng.uniform(0, 60, (n // 5, 2))])
    new = new[rng.permutation(len(new))][: int(rng.integers(len(new) // 2, len(new) + 1))]
    if seed == 5:  # a few points spread over a huge area (coarse cells)
        pred = np.concatenate([pred, [[1e6, -1e6], [3e6, 2e6]]])
        new = np.concatenate([new, [[1e6 + 1, -1e6], [3e6, 2e6 + 50]]])
    got = _assign(np.ascontiguousarray(pred), np.ascontiguousarray(new), 3.0)
    want = _assign_brute(pred, new, 3.0)
    np.testing.assert_array_equal(got, want)
    assert len(got) == len(new)
    assert (np.bincount(got[got >= 0], minlength=1) <= 1).all()   # a prediction links at most once
    assert len(_assign(pred, np.zeros((0, 2)), 3.0)) == 0
    assert (_assign(np.zeros((0, 2)), new, 3.0) == -1).all()


@pytest.mark.parametrize("engine", ["fast", "trackpy"])
def test_feed_array_gives_the_dataframe_links(shear, engine):
    from heapseg.ptv.link import StreamLinker

    feats, truth, light, surf = shear
    p = LinkParams(D, engine=engine)
    ref = link_frames(feats, p, surf)
    _, zs = surf.to_surface(feats["x"].to_numpy(), feats["y"].to_numpy())
    sl = StreamLinker(p, surf, float(zs.min()), float(zs.max()) + 1)
    parts, released = [], []
    bxy, bdata = np.empty((len(feats), 2)), np.empty((len(feats), 2))   # buffers reused every frame
    for fr, f in feats.groupby("frame", sort=True):
        n = len(f)
        bxy[:n], bdata[:n] = f[["x", "y"]].to_numpy(), f[["mass", "tid"]].to_numpy(float)
        out = sl.feed_array(int(fr), bxy[:n], bdata[:n])
        released.append(len(out))
        parts.extend(out)
    parts.extend(sl.close_array())
    got = np.concatenate(parts)
    assert got.shape == (len(ref), 6)
    assert np.all(np.diff(got[:, 0]) >= 0)                       # frame order
    np.testing.assert_array_equal(got[:, :4], ref[["frame", "particle", "x", "y"]].to_numpy(float))
    np.testing.assert_array_equal(got[:, 4:], ref[["mass", "tid"]].to_numpy(float))
    # rows come out min_length frames late (the predictor's seed frames first)
    assert sum(released) == feats.frame.nunique() - (p.min_length - 1)
    # against the truth: consecutive detections of a track are the same bead
    o = np.lexsort((got[:, 0], got[:, 1]))
    g = got[o]
    same = g[1:, 1] == g[:-1, 1]
    assert same.sum() > 0.9 * (len(feats) - feats.frame.eq(0).sum())
    assert ((g[1:, 5] == g[:-1, 5]) & (g[1:, 5] >= 0))[same].mean() >= 0.99
    assert np.bincount(g[:, 1].astype(int))[np.unique(g[:, 1].astype(int))].min() >= 3


def test_feed_array_bad_input():
    from heapseg.errors import InputError
    from heapseg.ptv.link import StreamLinker

    surf = Surface(0, 0, 100, 0)
    sl = StreamLinker(LinkParams(D), surf, -50, 10)
    with pytest.raises(InputError):
        sl.feed_array(0, np.zeros((3, 3)), np.zeros((3, 1)))
    with pytest.raises(InputError):
        sl.feed_array(0, np.zeros((3, 2)), np.zeros((2, 1)))
    with pytest.raises(InputError):
        sl.feed_array(0, np.full((3, 2), np.nan), np.zeros((3, 1)))
    sl.feed_array(0, np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(InputError):
        sl.feed_array(1, np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(InputError):
        sl.feed(1, pd.DataFrame({"x": [0.0], "y": [0.0]}))


def test_predictor_gap_filling_is_interpolation_along_zs_then_xs():
    from heapseg.ptv.predict import _fill_gaps

    rng = np.random.default_rng(4)
    for _ in range(50):
        nx, nz = rng.integers(2, 15, 2)
        v = rng.normal(0, 3, (nx, nz, 2))
        okg = rng.random((nx, nz)) < rng.uniform(0.05, 0.9)
        okg[rng.integers(nx), rng.integers(nz)] = True
        want = v.copy()
        for i in range(nx):                       # along zs within a column with data
            js = np.flatnonzero(okg[i])
            for k in range(2):
                if js.size:
                    want[i, :, k] = np.interp(np.arange(nz), js, want[i, js, k])
        ii = np.flatnonzero(okg.any(axis=1))      # then along xs between those columns
        for j in range(nz):
            for k in range(2):
                want[:, j, k] = np.interp(np.arange(nx), ii, want[ii, j, k])
        got = v.copy()
        _fill_gaps(got, okg)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got[okg], v[okg])   # cells with data keep their value


def test_seed_pairs_are_those_of_a_kd_tree():
    """ptv.link._pairs_within (the seed histogram's candidate displacements, compiled in place of
    scipy.spatial) finds exactly cKDTree.sparse_distance_matrix's pairs: dense jittered copies,
    strays outside the other set's extent, duplicates, a single point, a line of points."""
    from scipy.spatial import cKDTree

    from heapseg.ptv.predict import _pairs_within

    rng = np.random.default_rng(3)
    a0 = rng.uniform(0, 600, (3000, 2))
    cases = [(a0, np.r_[a0 + rng.normal(0, 4, a0.shape), rng.uniform(-80, 700, (500, 2))]),
             (np.r_[a0[:50], a0[:50]], a0[:80]),                  # duplicates
             (np.array([[5.0, 5.0]]), np.array([[9.0, 1.0]])),    # one pair at distance 5.66
             (np.c_[np.arange(40.0), np.zeros(40)], np.c_[np.arange(40.0) + 0.5, np.zeros(40)]),  # a line
             (np.array([[-500.0, -500.0], [5e3, 10.0]]), a0[:10])]  # far outside
    for a, b in cases:
        p = cKDTree(a).sparse_distance_matrix(cKDTree(b), 9.0, output_type="ndarray")
        ia, ib = _pairs_within(np.ascontiguousarray(a), np.ascontiguousarray(b), 9.0)
        assert len(ia) == len(p)
        assert set(zip(ia.tolist(), ib.tolist())) == set(zip(p["i"].tolist(), p["j"].tolist()))


def test_link_memory_keeps_a_bead_through_missed_frames(shear):
    """A bead missed for two frames keeps its track with memory 2 (trackpy's memory, around
    the same predictions) and is cut without it; the links stay right."""
    from heapseg.ptv.tracker import TrackParams
    from heapseg.errors import InputError

    feats, truth, light, surf = shear
    rng = np.random.default_rng(3)
    missed = set(rng.choice(np.unique(feats["tid"][feats["tid"] >= 0]), 60, replace=False).tolist())
    drop = feats["tid"].isin(missed) & feats["frame"].isin([5, 6])
    f = feats[~drop]
    runs = {}
    for mem in (0, 2):
        tr = link_frames(f, LinkParams(D, memory=mem), surf)
        per_bead = tr[tr["tid"].isin(missed)].groupby("tid")["particle"].nunique()
        runs[mem] = (per_bead, tr)
    assert (runs[0][0] >= 2).mean() > 0.9            # cut at the gap
    assert (runs[2][0] == 1).mean() > 0.9            # one track through it
    tr = runs[2][1].sort_values(["particle", "frame"])
    same = tr["particle"].to_numpy()[1:] == tr["particle"].to_numpy()[:-1]
    tid = tr["tid"].to_numpy()
    assert ((tid[1:] == tid[:-1]) & (tid[1:] >= 0))[same].mean() >= 0.99
    assert TrackParams(D, memory=2).memory == 2
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError, match="memory must be a whole number"):
            TrackParams(D, memory=bad)
    from heapseg.errors import to_flags
    from heapseg.ptv.cli import FLAGS
    assert to_flags("memory must be a whole number of frames >= 0, got -1", FLAGS).startswith("--link-memory must")


def test_gap_closing_joins_a_bead_missed_for_two_frames(shear):
    """After linking without memory, a bead missed for two frames is cut; ``ptv.gaps`` joins
    the two tracks (its end moved on by its velocity meets the start moved back by its own),
    the joins are right (the lattice's own ids), and a gap longer than ``max_gap`` stays cut."""
    from heapseg.errors import InputError, to_flags
    from heapseg.ptv.cli import FLAGS
    from heapseg.ptv.gaps import RADIUS_D, TrackEnds, join_map, relabel
    from heapseg.ptv.tracker import TrackParams

    feats, truth, light, surf = shear
    rng = np.random.default_rng(3)
    beads = np.unique(feats["tid"][feats["tid"] >= 0])
    missed = set(rng.choice(beads, 60, replace=False).tolist())
    drop = feats["tid"].isin(missed) & feats["frame"].isin([5, 6])
    tr = link_frames(feats[~drop], LinkParams(D), surf)
    raw = tr[["frame", "particle", "x", "y"]].to_numpy(float)
    for max_gap, one_track in ((2, True), (1, False)):
        ends = TrackEnds()
        for block in np.array_split(raw, 7):          # block by block, as the stream releases them
            ends.add(block)
        mapping, n = join_map(ends, max_gap, RADIUS_D * D)
        j = tr.assign(particle=relabel(raw, mapping)[:, 1])
        per_bead = j[j["tid"].isin(missed)].groupby("tid")["particle"].nunique()
        if one_track:
            assert (per_bead == 1).mean() > 0.9, per_bead.value_counts()
            s = j.sort_values(["particle", "frame"])
            same = s["particle"].to_numpy()[1:] == s["particle"].to_numpy()[:-1]
            tid = s["tid"].to_numpy()
            assert ((tid[1:] == tid[:-1]) & (tid[1:] >= 0))[same].mean() >= 0.99
        else:
            assert (per_bead >= 2).mean() > 0.9        # two missed frames are beyond max_gap 1
    assert TrackParams(D, close_gaps=2).close_gaps == 2
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError, match="close_gaps must be a whole number"):
            TrackParams(D, close_gaps=bad)
    assert to_flags("close_gaps must be a whole number of frames >= 0, got -1", FLAGS).startswith("--close-gaps must")
