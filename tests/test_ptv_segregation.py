"""Segregation velocity and S_D from species-resolved tracks (segregation, issue 6).

The estimator is tested on tracks simulated here with the paper's kinematics
(eq. 3.1, 3.2 in the rising frame), a known segregation velocity
w_s,i = +-S_D gamma_dot (1 - c_i) (eq. 3.3) with c the running mean concentration
of the simulated particles, and Brownian diffusion: the truth is exact, the
estimator sees only the tracks.  Units are px and frames with delta = 64 px
(8 diameters of 8 px), u_s = 3.2 px/frame = 0.4 d/frame at the inlet, D = 0.04
px^2/frame; S_D = 0.4 px = 0.05 d is the paper's ceramic-steel value
(0.15 mm for d = 3 mm).
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pandas as pd
import pytest

from heapseg.errors import InputError
from heapseg.segregation import SegregationWarning, asymmetry_curve, density_constant, detection_probability, measure_segregation, run_segregation, summary_line


def simulate_tracks(n_frames=3000, sd=0.4, delta=64.0, k=2.3, L=512.0, u0=3.2, D=0.04,
                    c0=0.5, density=1 / 64, p_detect=(1.0, 1.0), loc_noise=0.0, tau=50.0, seed=0,
                    tau_v=0.0):
    """Particles in the flowing layer of the rising frame, tracks in the ptv contract.

    ``sd`` may be a callable of the local light concentration c (S_D(c)).
    Particles leaving through the bottom (deposited) or the end wall re-enter at
    the inlet with u-weighted depth and the feed concentration ``c0`` (new track).
    ``p_detect`` is the per-frame detection probability (light, heavy): a missed
    frame leaves a gap in the track, as trackpy's ``memory`` does.  ``tau_v``: correlation
    time (frames) of the normal fluctuation velocity, an AR(1) process with long-time
    diffusivity D (0: fresh steps).  The concentration driving eq. 3.3 is a running mean on
    the generator's own 11 x 6 grid (not the estimator's default 8 x 8 bins).
    """
    rng = np.random.default_rng(seed)
    N = int(density * L * delta)
    x = rng.uniform(0, L, N)
    z = rng.uniform(-delta, 0, N)
    light = rng.random(N) < c0
    pid = np.arange(N)
    next_id = N
    nbx, nbz = 11, 6
    xe = np.linspace(0, L, nbx + 1)
    ze = np.linspace(-delta, 0, nbz + 1)
    wcoef = u0 * delta / (k * L)  # eq. 3.2 with q = u0 delta (1 - e^-k)/k
    s2d = math.sqrt(2 * D)
    a_v = math.exp(-1 / tau_v) if tau_v > 0 else 0.0
    s_v = math.sqrt(2 * D * (1 - a_v) / (1 + a_v))     # long-time D = s_v^2 (1+a)/(2(1-a))
    v = s_v * rng.standard_normal(N)
    rows = []
    HL = HA = None
    for f in range(n_frames):
        det = rng.random(N) < np.where(light, p_detect[0], p_detect[1])
        nd = int(det.sum())
        rows.append(np.stack([np.full(nd, f), pid[det], x[det] + loc_noise * rng.standard_normal(nd),
                              z[det] + loc_noise * rng.standard_normal(nd), light[det]], axis=1))
        hl, _, _ = np.histogram2d(x[light], z[light], [xe, ze])
        ha, _, _ = np.histogram2d(x, z, [xe, ze])
        if HL is None:
            HL, HA = hl + 0.5, ha + 1.0
        else:  # running mean: the mean concentration field, not the particle itself
            HL += (hl - HL) / tau
            HA += (ha - HA) / tau
        ix = np.clip(np.searchsorted(xe, x) - 1, 0, nbx - 1)
        iz = np.clip(np.searchsorted(ze, z) - 1, 0, nbz - 1)
        c = (HL / HA)[ix, iz]
        u = u0 * np.clip(1 - x / L, 0, None) * np.exp(k * z / delta)
        gam = k / delta * u
        s_c = sd(c) if callable(sd) else sd
        ws = np.where(light, s_c * gam * (1 - c), -s_c * gam * c)
        w = wcoef * (np.exp(k * z / delta) - 1)
        x = np.abs(x + u + s2d * rng.standard_normal(N))
        if tau_v > 0:
            z = z + w + ws + v
            v = a_v * v + math.sqrt(1 - a_v * a_v) * s_v * rng.standard_normal(N)
        else:
            z = z + w + ws + s2d * rng.standard_normal(N)
        z = np.where(z > 0, -z, z)
        out = (z < -delta) | (x > L)
        m = int(out.sum())
        if m:
            zz = delta / k * np.log(1 - rng.random(m) * (1 - math.exp(-k)))
            z[out] = zz
            x[out] = rng.random(m) * u0 * np.exp(k * zz / delta)
            light[out] = rng.random(m) < c0
            pid[out] = np.arange(next_id, next_id + m)
            v[out] = s_v * rng.standard_normal(m)
            next_id += m
    a = np.concatenate(rows)
    df = pd.DataFrame({"frame": a[:, 0].astype(int), "particle": a[:, 1].astype(int),
                       "xs": a[:, 2], "zs": a[:, 3]})
    df["species"] = np.where(a[:, 4] > 0, "light", "heavy")
    df["species_conf"] = 1.0
    kin = {"units": "px,frame", "delta": delta, "k": k, "us_inlet": u0, "us_slope": -u0 / L, "L": L,
           "rise_velocity": u0 * delta * (1 - math.exp(-k)) / (k * L)}
    return df, kin


@pytest.fixture(scope="module")
def segregating():
    return simulate_tracks(3000, sd=0.4, seed=1)


def test_recovers_sd_and_signs(segregating):
    df, kin = segregating
    with warnings.catch_warnings():
        warnings.simplefilter("error", SegregationWarning)  # must be significant
        r = measure_segregation(df, kin, n_boot=200)
    assert r.sd_light > 0 and r.sd_heavy < 0
    assert r.sd == pytest.approx(0.4, rel=0.10)
    assert r.sd_ci[0] > 0 and r.sd_ci[0] < r.sd < r.sd_ci[1]
    assert r.sd_ci[1] - r.sd_ci[0] < 0.25 * r.sd
    assert r.significant and r.warning is None
    b = r.bins[r.bins.used]
    assert {"x", "z", "species", "n", "c_light", "gamma_dot", "w_s", "w_s_se", "X"} <= set(b.columns)
    # shear rate is (k/delta) u of the fitted profile: positive, largest at the surface
    assert (b.gamma_dot > 0).all()
    assert b.loc[b.z.idxmax(), "gamma_dot"] > b.loc[b.z.idxmin(), "gamma_dot"]
    # the shear rate from du/dz of the binned velocity gives the same S_D here
    rb = measure_segregation(df, kin, n_boot=50, shear="binned", warn=False)
    assert rb.sd == pytest.approx(0.4, rel=0.10)
    assert rb.sd == pytest.approx(r.sd, rel=0.05)


def test_labels_without_references_are_said_to_be_outside_the_interval(segregating):
    """Threshold or unsupervised labels: the interval holds the sampling error only (rendered
    videos read S_D -3 to -40 % low without references, the interval covering 1 in 4), so the
    result says so; with references, or with no record of the labels, it does not."""
    df, kin = segregating
    for kind in ("threshold", "unsupervised"):
        with pytest.warns(SegregationWarning, match=r"labels without references \(" + kind):
            r = measure_segregation(df, {**kin, "species_model": {"kind": kind}}, n_boot=20)
        assert "--heavy-ref/--light-ref" in r.warning and r.significant
    for sm in ({"kind": "references"}, None):
        r = measure_segregation(df, {**kin, "species_model": sm}, n_boot=20, warn=False)
        assert r.warning is None


def test_no_segregation_interval_contains_zero():
    df, kin = simulate_tracks(3000, sd=0.0, seed=2)
    with pytest.warns(SegregationWarning, match="not significant"):
        r = measure_segregation(df, kin, n_boot=200)
    assert r.sd_ci[0] < 0 < r.sd_ci[1]
    assert not r.significant
    assert abs(r.sd) < 0.1  # a quarter of the ceramic-steel value


def test_short_video_warns_and_reports_interval():
    """40 frames: the interval is wide.  "Not significant" only when it contains 0; a wide
    interval that excludes 0 is said to be poorly determined, with its relative half-width."""
    df, kin = simulate_tracks(40, sd=0.4, seed=3)
    with pytest.warns(SegregationWarning, match="interval") as rec:
        r = measure_segregation(df, kin, n_boot=100)
    lo, hi = r.sd_ci
    assert lo < hi and (hi - lo) / 2 > 0.5 * abs(r.sd) and not r.precise
    msg = str(rec[0].message)
    if lo > 0 or hi < 0:
        assert r.significant and "poorly determined" in msg and "not significant" not in msg
        assert f"±{50 * (hi - lo) / abs(r.sd):.0f} %" in msg
    else:
        assert not r.significant and "not significant" in msg


def test_detection_efficiency_correction():
    # light found in 90 % of frames, heavy in 60 %: raw counts say c_l = 0.6
    df, kin = simulate_tracks(1500, sd=0.0, p_detect=(0.9, 0.6), seed=4)
    p = detection_probability(df)
    assert p["light"] == pytest.approx(0.9, abs=0.01)
    assert p["heavy"] == pytest.approx(0.6, abs=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SegregationWarning)
        r = measure_segregation(df, kin, n_boot=20)
        b = r.bins[(r.bins.species == "light") & (r.bins.n > 200)]
        assert np.average(b.c_light, weights=b.n) == pytest.approx(0.5, abs=0.02)
        raw = measure_segregation(df, kin, n_boot=20, efficiency={"light": 1, "heavy": 1}).bins
        b = raw[(raw.species == "light") & (raw.n > 200)]
        assert np.average(b.c_light, weights=b.n) == pytest.approx(0.6, abs=0.02)
        # the feed-concentration calibration on the inlet column gives the same
        fed = measure_segregation(df, kin, n_boot=20, efficiency=None, c_feed=0.5)
        b = fed.bins[(fed.bins.species == "light") & (fed.bins.n > 200)]
        assert np.average(b.c_light, weights=b.n) == pytest.approx(0.5, abs=0.03)


def test_concentration_dependent_sd():
    # exaggerated asymmetry S_D(c) = 1.0 + 1.6 (c - 1/2) px (heavy among light faster, §4c)
    df, kin = simulate_tracks(3000, sd=lambda c: 1.0 + 1.6 * (c - 0.5), seed=5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SegregationWarning)
        r = measure_segregation(df, kin, n_boot=100)
    s0, s1 = r.sd_c_coef
    assert s0 == pytest.approx(1.0, rel=0.10)
    assert r.sd_c_ci[1][0] > 0  # the slope in c is resolved and positive
    assert 0.5 < s1 < 2.2
    assert r.sd_of_c(0.8) > r.sd_of_c(0.2)
    a = asymmetry_curve(r)
    hv = a[(a.species == "heavy") & (a.n_bins >= 2)].sort_values("one_minus_c")
    assert hv.slope.iloc[-1] < hv.slope.iloc[0] < 0  # heavy slope steeper among many light
    # the model accepts Lambda(c) = S_D(c) L / delta^2 (eq. 4.2) as a callable of c
    from heapseg.model import solve

    sol = solve(pe=100.0, lam=r.lam_of_c)
    assert sol.deposit_mean() == pytest.approx(0.5, abs=5e-3)  # steady deposit conserves the feed
    assert r.lam_of_c(0.8) / r.lam_of_c(0.2) == pytest.approx(r.sd_of_c(0.8) / r.sd_of_c(0.2))


def test_run_segregation_folder_si_units(tmp_path, capsys):
    # a shorter video with exaggerated S_D = 1 px keeps the gzip round trip fast
    df, kin = simulate_tracks(800, sd=1.0, seed=6)
    px, fps = 1e-4, 400.0  # m/px, frames/s
    t = df.copy()
    t["xs"] *= px
    t["zs"] *= px
    t["x"], t["y"] = t["xs"] / px, -t["zs"] / px
    t.to_csv(tmp_path / "tracks.csv.gz", index=False, compression={"method": "gzip", "compresslevel": 1})
    k_si = {"units": "m,s", "fps": fps, "alpha_deg": 20.0, "delta": kin["delta"] * px, "k": kin["k"],
            "us_inlet": kin["us_inlet"] * px * fps, "us_slope": kin["us_slope"] * fps, "L": kin["L"] * px,
            "q": None, "rise_velocity": kin["rise_velocity"] * px * fps, "D": None,
            "n_frames": 800, "n_tracks": int(df.particle.nunique())}
    (tmp_path / "kinematics.json").write_text(json.dumps(k_si))
    r = run_segregation(tmp_path, density_ratio=1.88, diameter=8 * px, n_boot=100)
    out = json.loads((tmp_path / "kinematics.json").read_text())
    assert out["S_D"] == pytest.approx(1.0 * px, rel=0.10)
    assert out["S_D_light"] > 0 > out["S_D_heavy"]
    lo, hi = out["S_D_ci"]
    assert lo < out["S_D"] < hi
    # C of eq. 3.4 against the truth's (S_D = 1 px, d = 8 px, R_D = 1.88), at S_D's bound
    assert out["C"] == pytest.approx(1.0 / (8 * math.log(1.88)), rel=0.10)
    assert out["delta"] == k_si["delta"] and out["fps"] == fps  # the rest kept
    bins = pd.read_csv(tmp_path / "segregation.csv")
    assert {"x", "z", "species", "w_s", "X", "used"} <= set(bins.columns)
    assert bins.x.max() < k_si["L"]  # lengths in metres
    assert (tmp_path / "segregation.png").stat().st_size > 10_000
    assert pd.read_csv(tmp_path / "segregation_asymmetry.csv").shape[0] >= 2
    assert r.sd == pytest.approx(out["S_D"])
    line = summary_line(r, "m,s", out["C"])
    assert "mm" in line and "C = " in line and "NOT" not in line
    assert not list(tmp_path.glob(".heapseg-tmp-*"))
    # the command line: same numbers, one line; bad input -> one-line error, exit 2
    from heapseg.ptv.cli import main

    capsys.readouterr()
    assert main(["segregation", str(tmp_path), "--density-ratio", "1.88", "--diameter", str(8 * px)]) == 0
    printed = capsys.readouterr().out
    assert f"S_D = {out['S_D'] * 1e3:.4g} mm" in printed and "C = " in printed
    assert main(["segregation", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert "error" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    # --drift reaches the estimator and is recorded (no D here: "auto" is "lag"; these fresh
    # steps give the same S_D from one-frame displacements, within 10 %)
    assert main(["segregation", str(tmp_path), "--drift", "flux"]) == 0
    flux = json.loads((tmp_path / "kinematics.json").read_text())
    assert out["segregation"]["S_D_drift"] == "lag" and flux["segregation"]["S_D_drift"] == "flux"
    assert flux["S_D"] == pytest.approx(1.0 * px, rel=0.10)
    capsys.readouterr()
    assert main(["segregation", str(tmp_path), "--drift", "sideways"]) == 2
    assert "--drift" in capsys.readouterr().err
    # the command's choices are the estimator's (the CLI does not load the estimator to build them)
    from heapseg.ptv.cli import build_parser
    from heapseg.segregation.estimate import DRIFTS

    seg = build_parser()._subparsers._group_actions[0].choices["segregation"]
    assert tuple(next(a for a in seg._actions if a.dest == "drift").choices) == DRIFTS


def test_density_constant_paper_value():
    # ceramic-steel: S_D = 0.150 mm, d = 3 mm, R_D = 1.88 -> C close to 0.081 (eq. 3.4)
    assert density_constant(0.15e-3, 3e-3, 1.88) == pytest.approx(0.0791, abs=5e-4)
    with pytest.raises(InputError):
        density_constant(1.0, 1.0, 1.0)


def test_bad_input(tmp_path, segregating):
    df, kin = segregating
    with pytest.raises(InputError, match="tracks file"):
        run_segregation(tmp_path)
    with pytest.raises(InputError, match="species"):
        measure_segregation(df.drop(columns="species"), kin)
    with pytest.raises(InputError, match="both species"):
        measure_segregation(df.assign(species="light"), kin)
    with pytest.raises(InputError, match="delta"):
        measure_segregation(df, {**kin, "delta": None})
    (tmp_path / "tracks.csv.gz").write_bytes(b"not gzip")
    (tmp_path / "kinematics.json").write_text(json.dumps(kin))
    with pytest.raises(InputError, match="tracks.csv.gz"):
        run_segregation(tmp_path)
    assert not (tmp_path / "segregation.csv").exists()


# --------------------------------------------------------------------------- synthetic videos

def _heap_video(n_frames, sd, **kw):
    """A small streamed HeapVideo: d = 6 px, delta = 8 d, u_s = 0.4 d/frame, L = 400 px."""
    from heapseg.synthetic.video import HeapVideo

    a = math.radians(20.0)
    L = 400.0
    x0 = 10.0
    y0 = 40.0 + 0.13 * n_frames  # the surface rises ~0.12 px/frame: start low enough
    surface = (x0, y0, x0 + L * math.cos(a), y0 + L * math.sin(a))
    shape = (int(surface[3] + 60), int(surface[2] + 20))
    return HeapVideo(shape=shape, n_frames=n_frames, surface=surface, diameter_px=6.0, us_inlet=2.4,
                     delta=48.0, sd=sd, **kw)


def truth_tracks(video, start=0):
    """Exact trajectories of a HeapVideo in the tracks contract (rising surface frame, px)."""
    parts = []
    zmin = -video.delta - 2 * video.diameter_px  # the bed just below the layer, as a tracker sees it
    for st in video.states(0, video.n_frames):
        if st.frame < start:
            continue
        m = st.flowing | (st.zs > zmin)
        parts.append(pd.DataFrame({"frame": st.frame, "particle": st.ids[m], "x": st.x[m], "y": st.y[m],
                                   "xs": st.xs[m], "zs": st.zs[m],
                                   "species": np.where(st.light[m], "light", "heavy")}))
    df = pd.concat(parts, ignore_index=True)
    df["species_conf"] = 1.0
    tr = video.truth()
    kin = {"units": "px,frame", "delta": tr["delta_px"], "k": tr["k"], "us_inlet": tr["us_inlet_px_per_frame"],
           "us_slope": tr["us_slope_px_per_frame_per_px"], "L": tr["L_px"],
           "rise_velocity": tr["rise_velocity_px_per_frame"],
           "D": tr["D_px2_per_frame"]}  # the imposed long-time D (relax=False: the realised one)
    return df, kin


# relax=False: the synthetic generator's optional overlap relaxation is a non-affine
# displacement outside eqs. 3.1-3.3 that pushes apart the neighbours segregation brings
# together (measured on exact trajectories, sd = 0.6 px: 0.55 px realised with it, 0.58
# without; an earlier version of it realised only 0.35); without it the trajectories
# follow eqs. 3.1-3.3 exactly and the nominal S_D is the one realised.
# S_D = 0.6 px = 0.1 d is the paper's glass-steel ratio (0.29 mm for d = 3 mm);
# the first 600 frames (~1.5 residence times) are the start-up and are dropped.

def test_synthetic_truth_trajectories_recover_sd():
    # fresh steps (tau = 0); with the generator's physical velocity memory see below
    video = _heap_video(3000, sd=0.6, D=0.03, relax=False, seed=1, tau=0.0)
    df, kin = truth_tracks(video, start=600)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SegregationWarning)
        r = measure_segregation(df, kin, n_boot=200)
    assert r.sd_light > 0 and r.sd_heavy < 0
    assert r.sd == pytest.approx(0.6, rel=0.15)
    assert r.sd_ci[0] > 0.6 * 0.75 and r.sd_ci[1] < 0.6 * 1.25


@pytest.mark.slow
def test_synthetic_truth_trajectories_with_velocity_memory():
    """The generator's physical velocity memory (correlation strain 0.5, tau up to 100
    frames deep in the layer), the imposed D given: measured S_D 0.541 of 0.6 (-10 %) with the
    Fick drift (the default), 0.507 with the one-frame flux, 0.471 with drift="lag" (51
    frames); bound 20 % (the issue asks 20 %)."""
    video = _heap_video(3000, sd=0.6, D=0.03, relax=False, seed=1)
    df, kin = truth_tracks(video, start=600)
    r = measure_segregation(df, kin, n_boot=0, warn=False)
    assert r.sd_light > 0 and r.sd_heavy < 0
    assert r.sd == pytest.approx(0.6, rel=0.20)


def test_synthetic_truth_trajectories_no_segregation():
    video = _heap_video(3000, sd=0.0, D=0.03, relax=False, seed=2, tau=0.0)
    df, kin = truth_tracks(video, start=600)
    with pytest.warns(SegregationWarning):
        r = measure_segregation(df, kin, n_boot=200)
    assert r.sd_ci[0] < 0 < r.sd_ci[1]
    assert abs(r.sd) < 0.15  # a quarter of the value above


def test_species_labels_steel_against_ceramic(tmp_path):
    """ptv's species labels agree with the truth on >= 98 % of the tracks (issue 6)."""
    from scipy.spatial import cKDTree

    from heapseg.ptv import TrackParams, track
    from heapseg.species import track_label as _track_species
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    d = 10.0
    a = math.tan(math.radians(20.0))
    # 40 frames of the steady flow after 300 frames of start-up, with empty background
    # above the surface (as a camera framing a filling heap sees it)
    y0 = 60 + 150 + 0.3 * 300
    video = HeapVideo(shape=(540, 520), n_frames=340, surface=(10, y0, 510, y0 + 500 * a), diameter_px=d,
                      us_inlet=4.0, delta=80.0, D=0.05, heavy_material="steel", light_material="ceramic", seed=2)
    write_video(video, tmp_path / "video.tif", "tiff", trajectories=tmp_path / "traj.csv.gz", start=300,
                stop=340, bed="none", progress=False)
    track(tmp_path / "video.tif", d, tmp_path / "trk", surface=video.surface_at(300).points,
          params=TrackParams(d, polarity="both"), progress=False)
    tr = pd.read_parquet(tmp_path / "trk" / "tracks.parquet")
    tj = pd.read_csv(tmp_path / "traj.csv.gz")
    tj["frame"] -= 300  # the video file starts at frame 300
    true_sp = np.full(len(tr), None, dtype=object)
    for f, g in tr.groupby("frame"):
        tg = tj[tj.frame == f]
        dist, j = cKDTree(tg[["x", "y"]].to_numpy()).query(g[["x", "y"]].to_numpy())
        true_sp[g.index.to_numpy()] = np.where(dist < 0.3 * d, tg.species.to_numpy()[j], None)
    tr["true_species"] = true_sp
    matched = tr.groupby("particle")["true_species"].agg(lambda s: s.notna().mean())
    real = matched.index[matched >= 0.8]  # tracks of flowing beads (>= 80 % of detections on a true centre)
    assert len(real) > 400
    truth = tr[tr.particle.isin(real)].groupby("particle")["true_species"].agg(
        lambda s: s.dropna().value_counts().index[0])
    label = _track_species(tr)[truth.index]
    agree = float((label == truth).mean())
    assert agree >= 0.98, f"species labels agree on {agree:.1%} of {len(truth)} tracks"
    for s in ("light", "heavy"):
        assert (truth == s).sum() > 100


def test_frame_step_folder(tmp_path):
    # tracked with --frames A:B:2: frames are file indices two apart; S_D (a length) is unchanged
    df, kin = simulate_tracks(1200, sd=1.0, seed=7)
    t = df[df.frame % 2 == 0]
    t.to_csv(tmp_path / "tracks.csv.gz", index=False, compression={"method": "gzip", "compresslevel": 1})
    (tmp_path / "kinematics.json").write_text(json.dumps({**kin, "frame_step": 2}))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SegregationWarning)
        r = run_segregation(tmp_path, n_boot=50)
    assert r.sd == pytest.approx(1.0, rel=0.15)
    out = json.loads((tmp_path / "kinematics.json").read_text())
    assert out["C"] is None and out["frame_step"] == 2


def test_tracked_synthetic_video_end_to_end(tmp_path):
    """Render -> ptv.track -> run_segregation recovers S_D (issue 6), against the exact trajectories.

    450 frames of steady flow (after 300 frames of start-up) at d = 10 px, steel/ceramic,
    the generator's default relaxation on.  S_D = 2 px = 0.2 d is exaggerated (twice
    glass-steel) so that a video short enough for the test budget gives a significant fit
    (the interval shrinks as 1/(S_D sqrt(duration)), docs/segregation.md).  Measured:
    tracked 1.74 px [1.51, 2.03], exact trajectories 1.74 [1.52, 1.98] (earlier version; the
    truth is now the plain w_i - w estimator of plain_truth on the trajectories written with
    the video, one simulation).
    """
    from heapseg.ptv import TrackParams, track
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    n0, n1, sd, d = 300, 750, 2.0, 10.0
    a = math.radians(20.0)
    y0 = 40 + 0.3 * n1
    surf = (10.0, y0, 10.0 + 400 * math.cos(a), y0 + 400 * math.sin(a))
    video = HeapVideo(shape=(int(surf[3] + 90), int(surf[2] + 20)), n_frames=n1, surface=surf, diameter_px=d,
                      us_inlet=4.0, delta=80.0, D=0.08, sd=sd, heavy_material="steel", light_material="ceramic",
                      seed=3, tau=0.0)
    write_video(video, tmp_path / "video.avi", "avi", start=n0, stop=n1, trajectories=tmp_path / "traj.csv.gz",
                bed="none", progress=False)
    track(tmp_path / "video.avi", d, tmp_path / "trk", surface=video.surface_at(n0).points,
          params=TrackParams(d, polarity="both"), progress=False)
    with warnings.catch_warnings(record=True) as log:
        warnings.simplefilter("always", SegregationWarning)
        r = run_segregation(tmp_path / "trk", density_ratio=3.04, diameter=d, n_boot=200)
    # significant and precise: the one warning is that the labels came without references
    said = [str(w.message) for w in log if issubclass(w.category, SegregationWarning)]
    assert len(said) == 1 and said[0].startswith(f"S_D {r.sd:.3g}: labels without references (threshold)")
    from plain_truth import plain_sd

    tr = video.truth()
    tj = pd.read_csv(tmp_path / "traj.csv.gz").rename(columns={"id": "particle"})
    exact, _, _ = plain_sd(tj, {"delta": tr["delta_px"], "k": tr["k"], "us_inlet": tr["us_inlet_px_per_frame"],
                                "us_slope": tr["us_slope_px_per_frame_per_px"], "L": tr["L_px"]})
    assert r.sd_light > 0 > r.sd_heavy
    assert r.sd == pytest.approx(sd, rel=0.25)
    assert r.sd == pytest.approx(exact, rel=0.20)
    # the kinematics on this video (formerly ~20 % low, docs/segregation.md): the moving
    # frame with the feed edge's slide (13 % of L here) and z = 0 from the tracked grains
    k = json.loads((tmp_path / "trk" / "kinematics.json").read_text())
    assert k["us_inlet"] == pytest.approx(tr["us_inlet_px_per_frame"], rel=0.03)
    assert k["L"] == pytest.approx(tr["L_px"], rel=0.10)
    assert k["rise_velocity"] == pytest.approx(tr["rise_velocity_px_per_frame"], rel=0.10)
    assert k["delta"] == pytest.approx(tr["delta_px"], rel=0.10)
    assert k["k"] == pytest.approx(tr["k"], rel=0.10)
    out = json.loads((tmp_path / "trk" / "kinematics.json").read_text())
    assert out["S_D"] == pytest.approx(r.sd) and out["S_D_ci"][0] < r.sd < out["S_D_ci"][1]
    assert out["C"] == pytest.approx(exact / (d * math.log(3.04)), rel=0.20)   # the truth's C, at S_D's bound


@pytest.mark.parametrize("tau_v", [0.0, 25.0])
def test_sd_unbiased_with_correlated_steps(tau_v):
    """w_s,i = w_i - w bin-averaged stays unbiased when steps are correlated (issue 11):
    tracks whose normal fluctuation velocity is AR(1) with tau = 0 and 25 frames, location
    noise 0.05 d (0.4 px).  The truth is the S_D the generator imposes (eq. 3.3 on its own
    11 x 6 grid); bound 20 %.  Measured: 0.82 (tau 0) and 0.73 (tau 25) for 0.8 with the
    default bin lag of one frame, the same with bin_lag="auto" (the correlation time found
    on the tracks: 0 and 20.7 frames)."""
    df, kin = simulate_tracks(1500, sd=0.8, D=0.04, loc_noise=0.4, tau_v=tau_v, seed=11)
    r = measure_segregation(df, kin, n_boot=30, drift="flux", warn=False)
    assert r.sd == pytest.approx(0.8, rel=0.20)
    assert r.sd_light > 0 > r.sd_heavy and r.bin_lag == 1
    ra = measure_segregation(df, kin, n_boot=0, drift="flux", bin_lag="auto", warn=False)
    assert ra.sd == pytest.approx(0.8, rel=0.20)
    if tau_v > 0:
        # the correlation time is found on the tracks, and the bin lag follows it
        assert ra.tau == pytest.approx(tau_v, rel=0.5)
        assert ra.bin_lag >= 2 * ra.tau
    else:
        assert ra.tau < 1.0 and ra.bin_lag == 1


def test_interval_words_say_what_the_interval_says():
    """'not significant' only when the interval contains zero; a wide interval that excludes
    zero is 'poorly determined'; a bound beyond the heap's length is shown as 'unbounded'."""
    from heapseg.segregation.estimate import _bound, summary_line

    assert _bound(0.5, 1.0) == "0.5" and _bound(14.4, 0.31) == "unbounded" and _bound(float("nan"), 1.0) == "unbounded"

    class R:  # the fields summary_line reads
        sd, sd_light, sd_heavy, conf, lam, L, n_tracks, n_samples, significant = (
            1e-4, 1e-4, -1e-4, 0.95, 0.1, 0.31, 100, 1000, False)
        sd_ci = (-1.2e-4, 14.4)

    line = summary_line(R(), "m,s")
    assert "unbounded" in line and "14.4" not in line and "NOT SIGNIFICANT" in line
    wide = R()
    wide.sd_ci = (2e-5, 3e-4)  # excludes zero, but wide: significant, not precise
    wide.significant, wide.precise = True, False
    assert "IMPRECISE" in summary_line(wide, "m,s") and "NOT SIGNIFICANT" not in summary_line(wide, "m,s")


@pytest.mark.parametrize("tau", [5.0, 15.0])
def test_correlation_time_of_an_ar1_velocity_with_missed_frames(tau):
    """``correlation_time`` reads the memory time of an AR(1) normal velocity (the generator's
    parameter) within 15 %, with 10 % of the rows missing at random (pairs are taken only
    m frames apart on one track) and with location noise (it enters lags 0 and 1 only).
    Measured 4.96 and 15.4 frames."""
    from heapseg.segregation import correlation_time

    rng = np.random.default_rng(7)
    n_tr, n_fr = 600, 200
    a = math.exp(-1.0 / tau)
    v = np.zeros((n_tr, n_fr))
    v[:, 0] = rng.normal(0, 1, n_tr)
    for f in range(1, n_fr):
        v[:, f] = a * v[:, f - 1] + math.sqrt(1 - a * a) * rng.normal(0, 1, n_tr)
    z = np.cumsum(0.1 * v, axis=1) - 20.0 + rng.normal(0, 0.02, (n_tr, n_fr))
    t = pd.DataFrame({"particle": np.repeat(np.arange(n_tr), n_fr), "frame": np.tile(np.arange(n_fr), n_tr) + 7,
                      "zs": z.ravel()})
    t = t[rng.random(len(t)) > 0.10]
    assert correlation_time(t) == pytest.approx(tau, rel=0.15)
