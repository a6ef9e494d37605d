"""Deposit stills: dense packing, geometry of the truth, realised light fraction vs the request."""

import math

import numpy as np
import pytest
from matplotlib.path import Path as MplPath
from scipy.integrate import trapezoid
from scipy.spatial import cKDTree

from heapseg.errors import InputError
from heapseg.synthetic.deposit import DepositScene, as_profile, logistic_profile, make_deposit
from heapseg.synthetic.packing import pack_discs
from heapseg.synthetic.render import RenderStyle

FAST = RenderStyle(supersample=1)


def test_packing_dense_and_nearly_touching():
    d = 10.0
    p = pack_discs((0, 0, 600, 400), d, 0.10, rng=4)
    assert p.diameter.min() >= 0.9 * d and p.diameter.max() <= 1.1 * d
    # area fraction of random dense disc packings (~0.82-0.84); sparse dots would be << 0.7
    inner = (p.x > 60) & (p.x < 540) & (p.y > 60) & (p.y < 340)
    area = np.sum(np.pi * p.diameter[inner] ** 2 / 4) / (480 * 280)
    assert 0.8 < area < 0.9
    pos = np.c_[p.x, p.y]
    dist, idx = cKDTree(pos).query(pos, k=2)
    clearance = dist[:, 1] - 0.5 * (p.diameter + p.diameter[idx[:, 1]])
    assert abs(np.median(clearance)) < 0.05 * d       # neighbours touch
    assert np.quantile(clearance, 0.01) > -0.15 * d   # residual overlaps small
    again = pack_discs((0, 0, 600, 400), d, 0.10, rng=4)
    assert np.array_equal(p.x, again.x) and np.array_equal(p.diameter, again.diameter)


def _scene(**kw):
    base = dict(shape=(400, 600), surface=(20, 20, 580, 20 + 560 * math.tan(math.radians(20))),
                delta_px=40.0, n_bins=8, style=FAST)
    base.update(kw)
    return DepositScene(**base)


def test_truth_geometry_matches_conventions():
    sc = _scene()
    dep = make_deposit(sc, 0.5)
    t = dep.truth
    box = np.array(t["box"])
    assert t["alpha_deg"] == pytest.approx(20.0)
    assert t["L_px"] == pytest.approx(560 / math.cos(math.radians(20)))
    # UT, DT, DB, UB; vertical sides at the surface ends; top edge parallel to the surface
    assert box[0, 0] == box[3, 0] == 20 and box[1, 0] == box[2, 0] == 580
    assert math.degrees(math.atan2(box[1, 1] - box[0, 1], 560)) == pytest.approx(20.0)
    assert box[3, 1] > box[0, 1] and box[2, 1] > box[1, 1]
    # the box lies below the flowing layer: its top edge is deeper than delta (normal)
    _, zs_top = sc.surf.to_surface(box[0, 0], box[0, 1])
    assert zs_top < -sc.delta_px
    # no bead above the surface: every centre at least half a diameter below it
    _, zs = sc.surf.to_surface(dep.x, dep.y)
    assert zs.max() <= -0.5 * sc.diameter_px + 1e-9
    assert np.all(dep.x <= sc.surface[2])
    # above the surface the image is backdrop
    y_surf = sc.surf.y_at(300)
    assert dep.image[: int(y_surf) - 15, 300].max() < 40
    assert t["bin_centres"] == pytest.approx(list((np.arange(8) + 0.5) / 8))


def test_realised_fraction_counts_the_drawn_beads():
    dep = make_deposit(_scene(seed=2), logistic_profile(0.5, 0.15))
    t = dep.truth
    poly = MplPath(np.array(t["box"]))
    inside = poly.contains_points(np.c_[dep.x, dep.y])
    xn = (dep.x - t["box"][0][0]) / (t["box"][1][0] - t["box"][0][0])
    for k, (a, b) in enumerate(zip(t["bin_edges"][:-1], t["bin_edges"][1:])):
        sel = inside & (xn >= a) & (xn < b)
        assert t["n_particles"][k] == pytest.approx(sel.sum(), abs=1)  # a bead exactly on an edge
        assert t["light_fraction"][k] == pytest.approx(dep.light[sel].mean(), abs=1.0 / max(sel.sum(), 1))
        w = dep.diameter[sel] ** 2
        assert t["light_fraction_area"][k] == pytest.approx((w * dep.light[sel]).sum() / w.sum(), abs=0.05)


def test_realised_fraction_matches_requested_profile_within_sampling_error():
    """Each bead is light with probability p_i = c_l(x_norm): the realised bin fraction is a mean
    of independent Bernoulli(p_i), variance sum p_i (1 - p_i) / n^2.  Check |z| < 4 per bin and
    chi^2 over all bins and seeds below its 99.9 % point."""
    from scipy.stats import chi2

    prof = logistic_profile(0.45, 0.12)
    z_all = []
    for seed in range(3):
        sc = _scene(seed=seed, box_height=100.0, delta_px=30.0, n_bins=6)
        dep = make_deposit(sc, prof)
        t = dep.truth
        box = np.array(t["box"])
        poly = MplPath(box)
        inside = poly.contains_points(np.c_[dep.x, dep.y])
        xn = (dep.x - box[0, 0]) / (box[1, 0] - box[0, 0])
        for k, (a, b) in enumerate(zip(t["bin_edges"][:-1], t["bin_edges"][1:])):
            sel = inside & (xn >= a) & (xn < b)
            p = prof(xn[sel])  # the box spans the surface: x_norm = x / L
            n = sel.sum()
            assert n > 60
            var = np.sum(p * (1 - p)) / n ** 2
            z = (t["light_fraction"][k] - p.mean()) / math.sqrt(var)
            z_all.append(z)
            assert abs(z) < 4
            # against the profile at the bin centre: sampling error plus the profile's change over a bin
            slope = abs(prof(b) - prof(a))
            assert abs(t["light_fraction"][k] - t["target"][k]) < 4 * math.sqrt(var) + slope
            assert t["target"][k] == pytest.approx(prof(0.5 * (a + b)))
    z_all = np.array(z_all)
    assert np.sum(z_all ** 2) < chi2.ppf(0.999, z_all.size)
    # and the profile is actually resolved: heavy-rich upstream, light-rich downstream
    assert t["light_fraction"][0] < 0.2 and t["light_fraction"][-1] > 0.8


def test_flowing_layer_mixed_and_references():
    dep = make_deposit(_scene(seed=1, layer_c=0.5), 1.0)
    # the bed is all light, the layer above it mixed at c0
    assert dep.light[~dep.flowing].all()
    n = dep.flowing.sum()
    assert abs(dep.light[dep.flowing].mean() - 0.5) < 4 * math.sqrt(0.25 / n)
    # references: same beads, pure species -> pure light ref brighter than the heavy one in the bed
    box = np.array(dep.truth["box"]).astype(int)
    sl = (slice(box[1, 1] + 5, box[1, 1] + 25), slice(box[1, 0] - 60, box[1, 0] - 10))  # inside the box
    assert dep.light_ref[sl].mean() > 2 * dep.heavy_ref[sl].mean()
    assert np.array_equal(dep.image[sl], dep.light_ref[sl])  # bed all light, ideal camera: identical


def test_profile_sources(tmp_path):
    import pandas as pd

    class Sol:  # duck-typed model.solve Solution
        x = np.linspace(0, 1, 11)
        deposit = np.linspace(0.2, 0.8, 11)

    assert as_profile(Sol())(0.55) == pytest.approx(0.53)
    pd.DataFrame({"x_norm": [0, 1], "c_light": [0.1, 0.9]}).to_csv(tmp_path / "p.csv", index=False)
    assert as_profile(tmp_path / "p.csv")(0.25) == pytest.approx(0.3)
    assert as_profile(([0, 1], [1, 0]))(np.array([0.0, 2.0])).tolist() == [1.0, 0.0]
    with pytest.raises(InputError, match="c_light"):
        as_profile(([0, 1], [0, 1.5]))
    with pytest.raises(InputError, match="x_norm"):
        pd.DataFrame({"a": [0, 1]}).to_csv(tmp_path / "bad.csv", index=False)
        as_profile(tmp_path / "bad.csv")
    with pytest.raises(InputError, match="outside"):
        _scene(box_height=400.0)


def test_model_profile_deposit():
    """A model.solve deposit becomes the bed: light-poor upstream, light-rich at the wall."""
    from heapseg.synthetic.deposit import model_profile

    prof = model_profile(189, 0.21)
    x = np.linspace(0, 1, 2001)
    c = prof(x)
    assert trapezoid(c, x) == pytest.approx(0.5, abs=0.01)  # mass conservation, §4
    assert c[-1] > 0.95 and c.min() < 0.4


def test_same_seed_same_bytes():
    a = make_deposit(_scene(seed=5, style=RenderStyle.experiment(supersample=1)))
    b = make_deposit(_scene(seed=5, style=RenderStyle.experiment(supersample=1)))
    for k in ("image", "heavy_ref", "light_ref"):
        assert getattr(a, k).tobytes() == getattr(b, k).tobytes()
    assert a.truth == b.truth


def test_stratified_sampling_matches_expected_count_to_a_bead_or_two():
    """Stratified species: each bin's realised light count equals its expected count
    within 2 beads, while independent draws scatter binomially (sd sqrt(n c (1-c)))."""
    import numpy as np

    from heapseg.synthetic.deposit import DepositScene, logistic_profile, make_deposit

    prof = logistic_profile(0.5, 0.15)
    strat = make_deposit(DepositScene(seed=3, sampling="stratified"), prof).truth
    rand = make_deposit(DepositScene(seed=3, sampling="random"), prof).truth
    n = np.array(strat["n_particles"])
    dev_s = (np.array(strat["light_fraction"]) - np.array(strat["light_fraction_expected"])) * n
    assert np.abs(dev_s).max() <= 2.0
    n_r = np.array(rand["n_particles"])
    dev_r = (np.array(rand["light_fraction"]) - np.array(rand["light_fraction_expected"])) * n_r
    assert np.abs(dev_r).max() > 2.0      # the independent draw really is noisier
    assert strat["sampling"] == "stratified"
