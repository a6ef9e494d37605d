"""Synthetic heap-flow videos: the truth is self-consistent and the files read back.

Physics checked against the kinematics of the paper's §3 (eqs. 3.1-3.3) as
implemented in ``synthetic.flow``; every tolerance is a sampling error or a
floating-point round-off stated next to it.
"""

import gzip
import math
import tracemalloc

import cv2
import numpy as np
import pandas as pd
import pytest

from heapseg.errors import InputError
from heapseg.synthetic.flow import HeapFlow, normal_velocity, velocity
from heapseg.synthetic.render import RenderStyle
from heapseg.synthetic.video import TRAJECTORY_COLUMNS, HeapVideo, write_trajectories
from heapseg.synthetic.writers import png_name, write_frames, write_video

ALPHA = math.radians(20.0)


def small(**kw) -> HeapVideo:
    """A 160x320 heap (d = 8 px, delta = 40 px) that renders in a few ms."""
    base = dict(shape=(160, 320), n_frames=120, surface=(5.0, 30.0, 315.0, 30.0 + 310.0 * math.tan(ALPHA)),
                diameter_px=8.0, us_inlet=3.0, delta=40.0, seed=5)
    base.update(kw)
    return HeapVideo(**base)


def pairs(video, start, stop):
    """(state_n, state_n+1, index_n, index_n+1) for particles flowing at n."""
    prev = None
    for st in video.states(start, stop):
        if prev is not None:
            _, i0, i1 = np.intersect1d(prev.ids, st.ids, return_indices=True)
            keep = prev.flowing[i0]
            yield prev, st, i0[keep], i1[keep]
        prev = st


def decompose(prev, st, i0, i1):
    """Lab displacement along the frame-n surface tangent and normal."""
    dx, dy = st.x[i1] - prev.x[i0], st.y[i1] - prev.y[i0]
    t, n = prev.surface.tangent, prev.surface.normal
    return dx * t[0] + dy * t[1], dx * n[0] + dy * n[1]


# --- kinematics -------------------------------------------------------------------

def test_displacement_equals_kinematics_exactly():
    """Without noise or relaxation, each frame's displacement is u t + (w + v_r') n (eqs. 3.1, 3.2)."""
    v = HeapVideo(n_frames=60, relax=False, seed=1)
    fp = v.flow_params
    assert fp.q == pytest.approx(fp.us_inlet * fp.delta * (1 - math.exp(-fp.k)) / fp.k)
    assert normal_velocity(fp, -fp.delta) == pytest.approx(-fp.rise_normal)   # w(-delta) = -q/L
    n_checked = 0
    for prev, st, i0, i1 in pairs(v, 20, 60):
        ut, wn = decompose(prev, st, i0, i1)
        xs, zs = prev.xs[i0], prev.zs[i0]
        assert np.abs(ut - velocity(fp, xs, zs)).max() < 1e-9
        assert np.abs(wn - (normal_velocity(fp, zs) + fp.rise_normal)).max() < 1e-9
        # the bed is static in the lab
        _, b0, b1 = np.intersect1d(prev.ids[~prev.flowing], st.ids, return_indices=True)
        bed_ids = prev.ids[~prev.flowing]
        j0 = np.flatnonzero(~prev.flowing)[b0]
        assert np.array_equal(prev.x[j0], st.x[b1]) and np.array_equal(prev.y[j0], st.y[b1])
        assert b0.size == bed_ids.size            # bed particles never disappear
        n_checked += i0.size
    assert n_checked > 20000
    # all flowing particles are inside the layer, below the top of the material
    assert (st.zs[st.flowing] >= -fp.delta).all() and (st.zs[st.flowing] <= fp.z_top + 1e-9).all()


def test_inflow_matches_flux_and_mass_balance():
    """Particles enter at the rate q/(s h) (∫u dz at the packing density) and deposit at the same rate."""
    v = HeapVideo(n_frames=300, relax=False, seed=2)
    fp = v.flow_params
    flow = HeapFlow(fp)
    first_new = flow._next_id
    n_flow = []
    for _ in range(299):
        flow.step()
        n_flow.append(flow.f_x.size)
    entered = flow._next_id - first_new
    expected = 299 * (fp.q * (1 - fp.x_in / fp.L)) / (fp.spacing * fp.diameter * fp.row_spacing)
    # the rows sample ∫u dz with the midpoint rule (relative error ~ (k/n_rows)^2/24 = 0.2 %)
    # and each row's count is within one particle of its flux
    assert entered == pytest.approx(expected, rel=0.01)
    # steady state: the flowing population neither grows nor empties (deposition = inflow)
    assert np.mean(n_flow[-50:]) == pytest.approx(np.mean(n_flow[:50]), rel=0.03)


def test_diffusion_variance_is_2D():
    """With D set and no memory (tau = 0), the non-affine normal displacement per frame
    has variance 2 D Δt (§3d)."""
    D = 0.05
    v = HeapVideo(n_frames=80, relax=False, D=D, tau=0.0, seed=3)
    fp = v.flow_params
    resid = []
    for prev, st, i0, i1 in pairs(v, 0, 80):
        ut, wn = decompose(prev, st, i0, i1)
        xs, zs = prev.xs[i0], prev.zs[i0]
        assert np.abs(ut - velocity(fp, xs, zs)).max() < 1e-9        # streamwise stays exact
        inner = (zs < fp.z_top - 2.0) & (zs > -fp.delta + 2.0)     # away from reflection/deposit
        resid.append((wn - normal_velocity(fp, zs) - fp.rise_normal)[inner])
    r = np.concatenate(resid)
    n = r.size
    assert n > 30000
    assert abs(r.mean()) < 4 * math.sqrt(2 * D / n)
    # sampling error of a variance: sqrt(2/n) relative; 5 of them
    assert r.var() / 2 == pytest.approx(D, rel=5 * math.sqrt(2 / n))


@pytest.mark.parametrize("tau", [10.0, 25.0])
def test_velocity_memory_is_ar1_with_long_time_D(tau):
    """With velocity memory the non-affine normal velocity is AR(1): lag-one
    autocorrelation a = exp(-1/tau), stationary variance 2 D (1 - a)/(1 + a), so the
    long-time D = s^2 (1 + a)/(2 (1 - a)) is the D set; and the mean-square non-affine
    displacement of the beads follows 2 D n [1 - 2a(1 - a^n)/(n(1 - a^2))]
    (computed here from the exact positions, independently of synthetic.flow)."""
    D = 0.05
    v = HeapVideo(n_frames=100, relax=False, D=D, tau=tau, streamwise=1.0, seed=4)
    fp = v.flow_params
    a = math.exp(-1.0 / tau)
    prev_v, vv, cum = {}, [], {}
    pairs_v, start = [], {}
    stream = []
    for prev, st, i0, i1 in pairs(v, 0, 100):
        ut, wn = decompose(prev, st, i0, i1)
        xs, zs = prev.xs[i0], prev.zs[i0]
        stream.append(ut - velocity(fp, xs, zs))
        r = wn - normal_velocity(fp, zs) - fp.rise_normal
        inner = (zs < fp.z_top - 3.0) & (zs > -fp.delta + 3.0)
        for pid, val, ok in zip(prev.ids[i0], r, inner):
            if ok:
                vv.append(val)
                if pid in prev_v:
                    pairs_v.append((prev_v[pid], val))
            prev_v[pid] = val if ok else np.nan
            cum[pid] = cum.get(pid, 0.0) + val
            start.setdefault(pid, prev.frame)
    vv = np.asarray(vv)
    pv = np.asarray([p for p in pairs_v if np.isfinite(p[0])])
    rho = np.corrcoef(pv[:, 0], pv[:, 1])[0, 1]
    n = len(pv)
    assert rho == pytest.approx(a, abs=5 / math.sqrt(n))
    s2 = 2 * D * (1 - a) / (1 + a)
    assert vv.var() == pytest.approx(s2, rel=0.1)
    assert vv.var() * (1 + a) / (2 * (1 - a)) == pytest.approx(D, rel=0.1)
    # the streamwise fluctuation has the same variance (streamwise = 1)
    st_all = np.concatenate(stream)
    assert st_all.var() == pytest.approx(s2, rel=0.15)


def _segregation_slopes(v, start, stop, z_exclude_top):
    """Fit non-affine normal velocity against gamma (1 - c_i) through 0, per species.

    c_light is counted here from the flowing particles of each frame on our own
    grid (100 px x delta/8), independent of the generator's estimate, without the
    particle itself (its own species would bias c_i towards it by (1 - c_i)/n).
    """
    fp = v.flow_params
    nz = 8
    rows = []
    for prev, st, i0, i1 in pairs(v, start, stop):
        _, wn = decompose(prev, st, i0, i1)
        xs, zs = prev.xs[i0], prev.zs[i0]
        fl = prev.flowing
        def cell(a, b):
            return np.clip((a // 100).astype(int), 0, 20) * nz + np.clip((-b / fp.delta * nz).astype(int), 0, nz - 1)
        cnt = np.bincount(cell(prev.xs[fl], prev.zs[fl]), minlength=21 * nz)
        cl = np.bincount(cell(prev.xs[fl], prev.zs[fl]), weights=prev.light[fl], minlength=21 * nz)
        me, lt = cell(xs, zs), prev.light[i0].astype(float)
        c = np.where(cnt[me] > 1, (cl[me] - lt) / np.maximum(cnt[me] - 1, 1), 0.5)   # the others' fraction
        gamma = fp.k / fp.delta * velocity(fp, xs, zs)              # gamma = du/dz = (k/delta) u
        ws = wn - normal_velocity(fp, zs) - fp.rise_normal
        keep = (xs > 0) & (xs < 0.7 * fp.L) & (zs < fp.z_top - z_exclude_top)
        rows.append(np.column_stack([ws, gamma, c, prev.light[i0]])[keep])
    ws, gamma, c, light = np.concatenate(rows).T
    out = {}
    for name, m, x in (("light", light == 1, gamma * (1 - c)), ("heavy", light == 0, gamma * c)):
        out[name] = np.sum(x[m] * ws[m]) / np.sum(x[m] ** 2)
    return out


def test_segregation_drift_matches_sd_gamma_one_minus_c():
    """Mean species drift is +S_D gamma (1 - c_l) for light, -S_D gamma (1 - c_h) for heavy (eq. 3.3)."""
    sd = 1.0
    v = HeapVideo(n_frames=250, relax=False, sd=sd, seed=4)
    s = _segregation_slopes(v, 50, 250, z_exclude_top=3.0)   # the top row is held at z_top
    # our c grid differs from the generator's (coarser in x, other edges): a few % scatter
    assert s["light"] == pytest.approx(sd, rel=0.06)
    assert s["heavy"] == pytest.approx(-sd, rel=0.06)
    # and a video without segregation shows none
    s0 = _segregation_slopes(HeapVideo(n_frames=120, relax=False, seed=4), 20, 120, 3.0)
    assert abs(s0["light"]) < 1e-9 and abs(s0["heavy"]) < 1e-9


def test_relaxation_keeps_mean_flow_and_limits_overlaps():
    """With relaxation (default) the binned mean velocity stays eq. 3.1 and neighbours barely overlap."""
    from scipy.spatial import cKDTree

    v = HeapVideo(n_frames=150, D=0.056, seed=3)
    fp = v.flow_params
    ut_all, uk_all, z_all = [], [], []
    for prev, st, i0, i1 in pairs(v, 50, 150):
        ut, _ = decompose(prev, st, i0, i1)
        xs, zs = prev.xs[i0], prev.zs[i0]
        m = (xs > 0) & (xs < 0.7 * fp.L)
        ut_all.append(ut[m]); uk_all.append(velocity(fp, xs, zs)[m]); z_all.append(zs[m])
    ut, uk, z = map(np.concatenate, (ut_all, uk_all, z_all))
    inner = (z > -fp.delta + fp.diameter) & (z < fp.z_top - 1)
    # interior: mean streamwise velocity within 1 % of eq. 3.1 (5e4 samples; the relaxation
    # is mean-free per grid cell and species), and within 2 % in each delta/8 depth bin
    assert np.sum(ut[inner]) / np.sum(uk[inner]) == pytest.approx(1.0, abs=0.01)
    for a in np.arange(-fp.delta, 0, fp.delta / 8):
        m = (z >= a) & (z < a + fp.delta / 8)
        assert np.sum(ut[m]) / np.sum(uk[m]) == pytest.approx(1.0, abs=0.02), a
    # overlaps between flowing beads: 99 % of neighbour pairs closer than 0.8 (d_i + d_j)/2 are absent
    P = np.column_stack([st.x, st.y])
    pr = cKDTree(P[st.flowing]).query_pairs(1.2 * fp.diameter, output_type="ndarray")
    dd = np.hypot(*(P[st.flowing][pr[:, 0]] - P[st.flowing][pr[:, 1]]).T)
    mean_d = 0.5 * (st.d[st.flowing][pr[:, 0]] + st.d[st.flowing][pr[:, 1]])
    assert np.quantile(dd / mean_d, 0.01) > 0.8
    # without relaxation the same flow squeezes neighbours together (the reason relaxation exists)
    *_, last = v.__class__(**{**v.__dict__, "relax": False}).states(149, 150)
    P2 = np.column_stack([last.x, last.y])[last.flowing]
    pr2 = cKDTree(P2).query_pairs(1.2 * fp.diameter, output_type="ndarray")
    dd2 = np.hypot(*(P2[pr2[:, 0]] - P2[pr2[:, 1]]).T)
    md2 = 0.5 * (last.d[last.flowing][pr2[:, 0]] + last.d[last.flowing][pr2[:, 1]])
    assert np.quantile(dd2 / md2, 0.01) < 0.7


# --- the image agrees with the truth --------------------------------------------------

def _top_edge(img, background):
    """Per column, the first row (from the top) brighter than the background by a margin."""
    bright = img.astype(float) > background + 25
    has = bright.any(axis=0)
    return np.where(has, bright.argmax(axis=0), -1)


def test_surface_in_frame_is_where_truth_says():
    v = HeapVideo(n_frames=301, style=RenderStyle(), light_material="ceramic", heavy_material="ceramic", seed=6)
    bg = 255 * RenderStyle().background
    fp = v.flow_params
    cols = np.arange(60, 900)
    tops = {}
    for n in (60, 300):
        *_, st = v.states(n, n + 1)
        img = v.render(st)
        top = _top_edge(img, bg)[cols]
        surf = v.surface_at(n)
        # the top of the material: bead tops at zs ~ 0 (centres at z_top = -h/2);
        # the envelope of round beads dips between them and the top row has
        # gaps, so the median top edge lies ~0.2 d lower
        tops[n] = top
        offset = np.median(top - surf.y_at(cols))
        assert -0.1 * v.diameter_px < offset < 0.35 * v.diameter_px, (n, offset)
    # between frames 60 and 300 it rose by 240 v_r (30.7 px), the truth's vertical rise
    rise = np.median(tops[60] - tops[300])
    assert rise == pytest.approx(240 * fp.rise_vertical, abs=1.5)
    assert v.truth()["vertical_rise_px_per_frame"] == pytest.approx(fp.rise_vertical)


# --- determinism, laziness, memory --------------------------------------------------

def test_same_seed_same_bytes_and_start_equals_full_run():
    a = list(small(seed=7).frames(0, 6))
    b = list(small(seed=7).frames(0, 6))
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a, b))
    assert a[5].tobytes() != list(small(seed=8).frames(5, 6))[0].tobytes()
    # frames(start=k) is the k-th frame of the full run
    assert list(small(seed=7).frames(4, 5))[0].tobytes() == a[4].tobytes()
    assert a[0].dtype == np.uint8 and a[0].shape == (160, 320)


def test_streaming_memory_is_flat():
    """Memory in use while streaming does not grow with the frames generated."""
    v = small(n_frames=150)
    tracemalloc.start()
    try:
        used = {}
        for i, img in enumerate(v.frames()):
            if i in (20, 149):
                used[i] = tracemalloc.get_traced_memory()[0]
            del img
    finally:
        tracemalloc.stop()
    # keeping the 129 frames in between would take 129 * 51 kB = 6.6 MB; the state
    # itself grows only by the ~1 particle per frame deposited on the bed
    assert used[149] - used[20] < 0.5e6


# --- files -------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["avi", "tiff", "png"])
def test_written_video_reads_back_losslessly(tmp_path, fmt):
    v = small(n_frames=5)
    ref = list(v.frames())
    out = tmp_path / ("v.avi" if fmt == "avi" else "v.tif" if fmt == "tiff" else "frames")
    write_video(v, out, fmt, trajectories=tmp_path / "traj.csv.gz", progress=False)
    if fmt == "avi":
        cap = cv2.VideoCapture(str(out))
        got = []
        while True:
            ok, f = cap.read()
            if not ok:
                break
            got.append(f[..., 0] if f.ndim == 3 else f)
        cap.release()
    elif fmt == "tiff":
        ok, got = cv2.imreadmulti(str(out), flags=cv2.IMREAD_UNCHANGED)
        assert ok
    else:
        got = [cv2.imread(str(out / png_name(i)), cv2.IMREAD_UNCHANGED) for i in range(5)]
    assert len(got) == 5
    assert all(np.array_equal(g, r) for g, r in zip(got, ref))       # FFV1, TIFF, PNG: lossless
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no temp files left
    df = pd.read_csv(tmp_path / "traj.csv.gz")
    assert list(df.columns) == TRAJECTORY_COLUMNS and sorted(df.frame.unique()) == list(range(5))


def test_sixteen_bit_and_atomic_failure(tmp_path):
    rng = np.random.default_rng(0)
    frames16 = [rng.integers(0, 65535, (40, 60), dtype=np.uint16) for _ in range(3)]
    write_frames(iter(frames16), tmp_path / "s.tif", "tiff", progress=False)
    ok, got = cv2.imreadmulti(str(tmp_path / "s.tif"), flags=cv2.IMREAD_UNCHANGED)
    assert ok and all(np.array_equal(a, b) for a, b in zip(got, frames16))
    write_frames(iter(frames16), tmp_path / "p", "png", progress=False)
    assert np.array_equal(cv2.imread(str(tmp_path / "p" / png_name(2)), cv2.IMREAD_UNCHANGED), frames16[2])
    with pytest.raises(InputError, match="8-bit"):
        write_frames(iter(frames16), tmp_path / "s.avi", "avi", progress=False)

    def broken():
        yield frames16[0]
        raise RuntimeError("renderer died")
    with pytest.raises(RuntimeError):
        write_frames(broken(), tmp_path / "b.tif", "tiff", progress=False)
    assert not (tmp_path / "b.tif").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p", "s.tif"]
    with pytest.raises(InputError, match="format"):
        write_frames(iter(frames16), tmp_path / "x.mp4", "mp4", progress=False)


def test_truth_keys_units_and_trajectories(tmp_path):
    v = small(n_frames=8, D=0.04, sd=0.3)
    t = v.truth()
    required = {"n_frames", "fps", "px_size", "diameter_px", "surface", "alpha_deg", "L_px", "delta_px", "k",
                "us_inlet_px_per_frame", "rise_velocity_px_per_frame", "vertical_rise_px_per_frame",
                "D_px2_per_frame", "S_D_px", "si", "trajectories"}
    assert required <= set(t)
    assert {"us_inlet", "delta", "L", "rise_velocity", "D", "S_D", "q"} <= set(t["si"])
    assert t["alpha_deg"] == pytest.approx(20.0)
    assert t["surface"] == [[5.0, 30.0], [315.0, 30.0 + 310.0 * math.tan(ALPHA)]]
    # v_r' = q / L and v_r = v_r' / cos(alpha)
    assert t["rise_velocity_px_per_frame"] == pytest.approx(t["q_px2_per_frame"] / t["L_px"])
    assert t["vertical_rise_px_per_frame"] * math.cos(ALPHA) == pytest.approx(t["rise_velocity_px_per_frame"])
    px, fps = v.px_size, v.fps
    assert t["si"]["us_inlet"] == pytest.approx(3.0 * px * fps)
    assert t["si"]["D"] == pytest.approx(0.04 * px ** 2 * fps)
    assert t["si"]["q"] == pytest.approx(t["q_px2_per_frame"] * px ** 2 * fps)
    assert t["si"]["S_D"] == pytest.approx(0.3 * px)
    # trajectories: the exact positions of the states, surface coordinates of that frame
    write_trajectories(v, tmp_path / "t.csv.gz", progress=False)
    df = pd.read_csv(tmp_path / "t.csv.gz")
    st = list(v.states(3, 4))[0]
    f3 = df[df.frame == 3].set_index("id")
    order = np.argsort(st.ids)
    idx = order[np.searchsorted(st.ids, f3.index.values, sorter=order)]
    assert np.array_equal(st.ids[idx], f3.index.values)
    assert np.abs(f3.x.values - st.x[idx]).max() < 1e-5 and np.abs(f3.zs.values - st.zs[idx]).max() < 1e-5
    assert np.array_equal(f3.flowing.values == 1, st.flowing[idx])
    assert set(df.species) == {"light", "heavy"} and set(df.flowing) == {0, 1}
    xs, zs = v.surface_at(3).to_surface(f3.x.values, f3.y.values)
    assert np.abs(zs - f3.zs.values).max() < 1e-4
    # bed listed once: each bed id appears in one row only
    write_trajectories(v, tmp_path / "once.csv.gz", bed="once", progress=False)
    once = pd.read_csv(tmp_path / "once.csv.gz")
    assert not once[once.flowing == 0].id.duplicated().any()
    assert len(once) < len(df)
    with gzip.open(tmp_path / "t.csv.gz", "rt") as fh:
        assert fh.readline().strip() == ",".join(TRAJECTORY_COLUMNS)


def test_bad_parameters_are_one_line_input_errors():
    with pytest.raises(InputError, match="n_frames"):
        HeapVideo(n_frames=5000)                      # the surface would rise out of the image
    with pytest.raises(InputError, match="delta"):
        HeapVideo(delta=5.0)
    with pytest.raises(InputError, match="surface"):
        HeapVideo(surface=(900, 100, 100, 400))       # downstream point left of upstream
    with pytest.raises(InputError, match="frame range"):
        next(small().frames(10, 5))
    with pytest.raises(InputError, match="us_inlet"):
        HeapVideo(us_inlet=-1)


def test_realised_kinematics_recovers_imposed_d_and_sd_without_relaxation():
    """The truth-side estimator returns D and ±S_D when the motion is exactly the imposed one."""
    from heapseg.synthetic.video import realised_kinematics

    v = small(n_frames=120, relax=False, D=0.05, sd=0.5, tau=0.0, seed=9)
    r = realised_kinematics(v, lag=5)
    # D: ~1e4 lagged samples, relative sampling error ~1.5 %; depth-bin means remove the segregation drift
    assert r["D_px2_per_frame"] == pytest.approx(0.05, rel=0.08)
    assert r["u_ratio"] == pytest.approx(1.0, abs=1e-12)
    # S_D without the random walk (whose noise needs far longer videos than this one):
    # w_i - w against gamma (1 - c_i), both signs, to the grid's discreteness
    r = realised_kinematics(small(n_frames=120, relax=False, sd=1.0, seed=9), lag=5)
    assert r["S_D_light_px"] == pytest.approx(1.0, rel=0.05)
    assert r["S_D_heavy_px"] == pytest.approx(-1.0, rel=0.05)
    assert r["D_px2_per_frame"] < 0.002


def test_path_d_is_the_imposed_d_without_relaxation_and_caged_with_it():
    """The exact non-affine path (steps minus the imposed kinematics and segregation drift):
    without relaxation its diffusive slope is the AR(1) parameter D (the walk is all there
    is), with relaxation and memory the persistent walk is caged and it is well below D --
    which is why the D tests compare with what the grains did, not with the parameter."""
    from heapseg.synthetic.video import realised_kinematics

    import dataclasses

    import hardvideos as hv

    v = hv.make_video(25.0)          # tau = 25 frames, D = 0.05, the rendered hard video's flow
    # one realisation scatters by 9 % (seeds 0-5: 0.043-0.055), so the mean of four seeds
    # (measured 0.0513): the AR(1) slope at 80-160 frames is 1 - e^-3.2 = 96 % of D, and the
    # reflecting top and the depositing bottom trim the longest excursions
    free = np.mean([realised_kinematics(dataclasses.replace(v, relax=False, seed=s), hv.N0, hv.N1,
                                        lag=160)["D_path_px2_per_frame"] for s in (1, 2, 3, 4)])
    assert free == pytest.approx(0.05, rel=0.10)
    caged = realised_kinematics(v, hv.N0, hv.N1, lag=160)
    # measured 0.0302, -41 % of the free walks' mean
    assert caged["D_path_px2_per_frame"] < 0.85 * free


def test_relaxed_video_realises_imposed_d_and_sd():
    """With relaxation on (the default) the exact trajectories still show D and ±S_D (§3d, eq. 3.3)."""
    from heapseg.synthetic.video import realised_kinematics

    v = HeapVideo(n_frames=300, D=0.056, sd=0.5, tau=0.0, seed=1)
    r = realised_kinematics(v, lag=10)
    # ~1.3e5 lagged samples: sampling error ~1-2 %; the walk is adapted to the 10-frame MSD (flow.py)
    assert r["D_px2_per_frame"] == pytest.approx(0.056, rel=0.05)
    # S_D: the relative light-heavy velocity is noisy (random walk 0.33 px/frame against
    # gamma (1 - c) ~ 0.03 px/frame, and relaxation pushes persist over several frames):
    # over 300 frames the realised S_D scatters by ~0.1 px between seeds (measured, seeds 1-3:
    # 0.46, 0.43, 0.62); without mean-free relaxation it came out 0.25 or 0.8
    assert r["S_D_light_px"] == pytest.approx(0.5, abs=0.2)
    assert r["S_D_heavy_px"] == pytest.approx(-0.5, abs=0.2)
    assert 0.5 * (r["S_D_light_px"] - r["S_D_heavy_px"]) == pytest.approx(0.5, abs=0.15)
    assert r["u_ratio"] == pytest.approx(1.0, abs=0.01)
    # without segregation, none appears (within the same scatter)
    r0 = realised_kinematics(HeapVideo(n_frames=300, D=0.056, tau=0.0, seed=2), lag=10)
    assert abs(0.5 * (r0["S_D_light_px"] - r0["S_D_heavy_px"])) < 0.15


def test_beads_keep_their_brightness_between_frames():
    """Bead-to-bead brightness jitter is a property of the bead, not redrawn every frame."""
    import numpy as np

    from heapseg.synthetic.render import RenderStyle, render_particles

    x, y = np.array([20.0, 60.0]), np.array([20.0, 20.0])
    style = RenderStyle(albedo_jitter=0.2)
    a = render_particles((40, 80), x, y, 12.0, True, style=style, rng=1, ids=[5, 9])
    b = render_particles((40, 80), x + 0.0, y, 12.0, True, style=style, rng=2, ids=[5, 9])
    np.testing.assert_array_equal(a, b)            # same ids: same brightness whatever the rng
    c = render_particles((40, 80), x, y, 12.0, True, style=style, rng=1, ids=[9, 5])
    assert not np.array_equal(a, c)                # swapping ids swaps the brightness
    np.testing.assert_allclose(a[:, :40], c[:, 40:], atol=1e-6)


def test_cli_velocity_memory_options(tmp_path):
    """heap-synth video --tau / --tau-s / --tau-strain reach the truth (frames; seconds times --fps)."""
    import json

    from heapseg.synthetic.cli import main

    for opt, want in ((["--tau", "10"], 10.0), (["--tau-s", "0.05", "--fps", "400"], 20.0)):
        out = tmp_path / f"v{want:g}"
        assert main(["video", "--out", str(out), "--frames", "2", "--width", "320", "--height", "200",
                     "--diameter-px", "8", "--delta", "40", "--us-inlet", "3", "--D", "0.05", *opt]) == 0
        t = json.loads((out / "truth.json").read_text())["video"]
        assert t["tau_frames"] == pytest.approx(want) and t["tau_strain"] is None
    out = tmp_path / "strain"
    assert main(["video", "--out", str(out), "--frames", "2", "--width", "320", "--height", "200",
                 "--diameter-px", "8", "--delta", "40", "--us-inlet", "3", "--D", "0.05", "--tau-strain", "1.0"]) == 0
    t = json.loads((out / "truth.json").read_text())["video"]
    assert t["tau_frames"] is None and t["tau_strain"] == 1.0
    # tau at the inlet surface = strain / gamma_dot, gamma_dot = k u / delta at the top centres
    g = t["k"] / t["delta_px"] * t["us_inlet_px_per_frame"] * math.exp(t["k"] * t["z_top_px"] / t["delta_px"])
    assert t["tau_inlet_surface_frames"] == pytest.approx(1.0 / g)
    assert main(["video", "--out", str(tmp_path / "bad"), "--tau", "1", "--tau-strain", "1"]) == 2


def test_warmup_films_the_melted_flow_with_the_same_first_surface():
    """The flow starts its rows on a lattice; over the first ~40 frames the grains' spread is
    caged by it (exact path: <dZ^2>/(2n) falls from 0.050 at n = 10 to 0.036 at n = 64 on
    frames 0-80).  ``warmup=60`` films frames 60-140 of the flow: the same ratio stays within
    10 % of its short-lag value, and frame 0's surface is still the one asked for."""
    from heapseg.synthetic.video import realised_kinematics

    def fall(w):
        v = HeapVideo(n_frames=80, D=0.05, seed=4, tau=0.0, warmup=w)
        m = {int(n): v2 / (2 * n) for n, v2, _ in realised_kinematics(v, lag=64)["msd_path"]}
        return m[64] / m[10], v

    cold, v0 = fall(0)
    warm, v60 = fall(60)
    assert cold < 0.85 and warm > 0.9, (cold, warm)
    assert np.ravel(v60.surface_at(0).points) == pytest.approx(np.ravel(v0.surface_at(0).points))
    st = next(v60.states(0, 1))
    assert st.frame == 0
    with pytest.raises(InputError, match="warmup"):
        HeapVideo(n_frames=8, warmup=-1)
