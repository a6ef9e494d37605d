"""heap-ptv end to end on a synthetic heap-flow video with exact truth (issue 5 accuracy bounds).

Dense layer (~2800 beads in view), ±10 % sizes, camera noise/blur/uneven light, surface
speed 0.4 d/frame, normal diffusion.  One 80-frame video is rendered and tracked once.
"""

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from heapseg.ptv.cli import main
from heapseg.outputs import MANIFEST  # (heapseg's record of what it wrote: not a temporary)
from heapseg.ptv import read_tracks

# one worker runs this module: its module fixtures render/track once, not once per worker
pytestmark = pytest.mark.xdist_group("ptv_pipeline")

N_FRAMES = 80


@pytest.fixture(scope="module")
def heap(tmp_path_factory):
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    root = tmp_path_factory.mktemp("heap")
    v = HeapVideo(n_frames=N_FRAMES, D=0.05, seed=4, tau=0.0)  # fresh steps; memory: test_ptv_hard_videos
    write_video(v, root / "video.avi", "avi", trajectories=root / "trajectories.csv.gz", progress=False)
    return root, v, v.truth()


@pytest.fixture(scope="module")
def tracked(heap):
    root, v, truth = heap
    out = root / "out"
    assert main(["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
                 "--out", str(out)]) == 0
    return out, json.loads((out / "kinematics.json").read_text())


def _truth_ids(tracks, traj):
    tid = np.full(len(tracks), -1)
    for f, g in tracks.groupby("frame"):
        t = traj[traj.frame == f]
        dd, ii = cKDTree(t[["x", "y"]].to_numpy()).query(g[["x", "y"]].to_numpy())
        tid[g.index] = np.where(dd < 3.0, t["id"].to_numpy()[ii], -1)
    return tid


def test_outputs_and_keys(tracked):
    out, k = tracked
    for name in ("tracks.parquet", "field.csv", "profiles.csv", "kinematics.json", "kinematics.png", "diffusion.png"):
        assert (out / name).is_file(), name
    for key in ("units", "alpha_deg", "delta", "k", "us_inlet", "us_slope", "L", "q", "rise_velocity", "D",
                "n_frames", "n_tracks"):
        assert key in k and k[key] is not None, key
    assert k["units"] == "px,frame" and k["n_frames"] == N_FRAMES
    t = read_tracks(out / "tracks.parquet")
    assert list(t.columns) == ["frame", "particle", "x", "y", "xs", "zs", "species", "species_conf", "p_light"]
    assert [str(t[c].dtype) for c in ("frame", "particle", "x", "species", "species_conf", "p_light")] == \
        ["int64", "int64", "float64", "category", "float32", "float32"]
    # p_light is the probability of the row's label being light: conf or 1 - conf
    np.testing.assert_allclose(t["p_light"], np.where(t["species"] == "light", t["species_conf"],
                                                      1 - t["species_conf"]), atol=1e-6)
    assert t["frame"].is_monotonic_increasing
    f = pd.read_csv(out / "field.csv", nrows=2)
    assert {"x", "z", "u", "w", "n", "u_err", "w_err"} <= set(f.columns)
    assert list(pd.read_csv(out / "profiles.csv", nrows=1).columns)[:2] == ["x", "u_s"]
    assert not [p for p in out.iterdir() if p.name.startswith(".") and p.name != MANIFEST]  # no temporary left


def test_linking_and_species(heap, tracked):
    root, v, truth = heap
    out, _ = tracked
    tracks = read_tracks(out / "tracks.parquet")
    traj = pd.read_csv(root / "trajectories.csv.gz")
    tracks["tid"] = _truth_ids(tracks, traj)
    assert (tracks["tid"] < 0).mean() < 0.005
    s = tracks.sort_values(["particle", "frame"])
    same = s["particle"].to_numpy()[1:] == s["particle"].to_numpy()[:-1]
    ok = (s["tid"].to_numpy()[1:] == s["tid"].to_numpy()[:-1]) & (s["tid"].to_numpy()[1:] >= 0)
    assert same.sum() > 0.9 * (N_FRAMES - 1) * 1200  # ~1300 beads in the band of 14 d under the surface
    assert ok[same].mean() >= 0.99
    # species from appearance against the truth
    sp = traj.set_index(["frame", "id"])["species"]
    m = tracks[tracks["tid"] >= 0]
    true_sp = sp.reindex(pd.MultiIndex.from_arrays([m["frame"], m["tid"]])).to_numpy()
    assert np.mean(true_sp == m["species"].to_numpy()) >= 0.98


def test_kinematics_within_bounds(heap, tracked):
    root, v, truth = heap
    out, k = tracked
    assert abs(k["alpha_deg"] - truth["alpha_deg"]) < 0.1      # measured +0.007 / +0.020 / +0.011 deg
    # u_s(x) against eq. 3.1 on the truth's streamwise axis (the detected surface starts
    # where the particles do, a few px from the truth's upstream point)
    p = pd.read_csv(out / "profiles.csv")
    from heapseg.geometry import Surface

    s_det, s_true = Surface.from_points(k["surface"]), Surface.from_points(truth["surface"])
    x_img, y_img = s_det.to_image(p["x"].to_numpy(), 0 * p["x"].to_numpy())
    x_true, _ = s_true.to_surface(x_img, y_img)
    us_true = truth["us_inlet_px_per_frame"] * (1 - x_true / truth["L_px"])
    # measured (video seeds 4 / 5 / 6): RMS 1.0 / 1.5 / 1.0 % of u_s0; mean relative error where
    # u_s > 0.2 u_s0 +1.8 / +1.6 / +1.1 %.  The RMS alone would let a u_s 5 % low through (its
    # RMS is 1.7-2.1 % of u_s0, u_s falling to 0), the mean relative error does not (-3.3 to -3.9 %).
    assert np.sqrt(np.mean((p["u_s"] - us_true) ** 2)) / truth["us_inlet_px_per_frame"] < 0.025
    fast = us_true > 0.2 * truth["us_inlet_px_per_frame"]
    assert abs(np.mean(p["u_s"][fast] / us_true[fast] - 1)) < 0.025
    # delta -6.4 / -4.1 / -3.0 %, k -6.4 / -3.5 / -2.8 %, rise -6.7 / -4.1 / -6.7 %
    assert k["delta"] == pytest.approx(truth["delta_px"], rel=0.10)
    assert k["k"] == pytest.approx(truth["k"], rel=0.10)
    assert k["rise_velocity"] == pytest.approx(truth["rise_velocity_px_per_frame"], rel=0.10)
    assert k["L"] == pytest.approx(truth["L_px"], rel=0.05)
    assert k["q"] == pytest.approx(truth["q_px2_per_frame"], rel=0.10)


def _plain_normal_D(t, delta, d, lags=(4, 16)):
    """Normal diffusivity of exact trajectories, written here (issue 17: never by ptv): the
    displacement over n frames minus the mean displacement of grains starting in the same
    d/2 slab, for starts in the layer's interior; D = (M(n2) - M(n1)) / (2 (n2 - n1))."""
    t = t.sort_values(["particle", "frame"]).reset_index(drop=True)
    m = {}
    for n in lags:
        later = t.assign(frame=t["frame"] - n)[["particle", "frame", "zs"]]
        j = t.merge(later, on=["particle", "frame"], suffixes=("", "_n"))
        j = j[(j["zs"] < -2 * d) & (j["zs"] > -delta + 2 * d)]
        dz = j["zs_n"] - j["zs"]
        slab = np.floor(j["zs"] / (0.5 * d))
        m[n] = float(np.mean((dz - dz.groupby(slab).transform("mean")) ** 2))
    (n1, n2) = lags
    return (m[n2] - m[n1]) / (2.0 * (n2 - n1))


def test_diffusivity(heap, tracked):
    """D from tracks against the long-lag slope of the exact rendered trajectories.

    The generator starts its flowing rows on a lattice, which the walk and the relaxation
    take ~40 frames to melt (HeapVideo.warmup); over this 80-frame clip from frame 0 the
    grains' spread is caged by it: the exact MSD slope falls from 0.045 (lags 4-16) to
    0.032 px^2/frame (lags 16-64).  The long-time D is the latter; the estimator must read
    it (measured 0.0295, -6.6 %), and say it did not converge (the running slope is still
    falling at the clip's longest lags)."""
    root, v, truth = heap
    out, k = tracked
    traj = pd.read_csv(root / "trajectories.csv.gz")
    s = v.surface_at(0)
    xs, zs = s.to_surface(traj["x"].to_numpy(), traj["y"].to_numpy())
    t = pd.DataFrame({"frame": traj["frame"], "particle": traj["id"], "xs": xs,
                      "zs": zs - truth["rise_velocity_px_per_frame"] * traj["frame"].to_numpy()})
    d_short = _plain_normal_D(t, truth["delta_px"], 10.0, lags=(4, 16))
    d_long = _plain_normal_D(t, truth["delta_px"], 10.0, lags=(16, 64))
    assert d_long < 0.8 * d_short  # the clip's caged start: what makes the test see a short-lag rule
    assert k["D"] == pytest.approx(d_long, rel=0.15)
    assert not k["D_plateau"] and "strain" in k["D_warning"]


def test_fields_recompute_reproduces_streamed_kinematics(tracked, tmp_path):
    """Re-binning tracks.parquet (read by row group) with the same bins gives the same numbers."""
    import shutil

    out, k = tracked
    d = tmp_path / "same"
    shutil.copytree(out, d)
    assert main(["fields", str(d)]) == 0
    k2 = json.loads((d / "kinematics.json").read_text())
    for key in ("us_inlet", "us_slope", "delta", "k", "q", "D", "n_tracks"):
        assert k2[key] == pytest.approx(k[key], rel=1e-4), key


def test_fields_recompute_with_other_bins(tracked, tmp_path):
    import shutil

    out, k = tracked
    d = tmp_path / "copy"
    shutil.copytree(out, d)
    assert main(["fields", str(d), "--bin-x", "10", "--bin-z", "1"]) == 0
    k2 = json.loads((d / "kinematics.json").read_text())
    f = pd.read_csv(d / "field.csv")
    assert np.allclose(np.diff(np.unique(f["z"])), 10.0)
    assert k2["us_inlet"] == pytest.approx(k["us_inlet"], rel=0.05)
    assert k2["rise_velocity"] == k["rise_velocity"] and k2["bins"]["dx_d"] == 10


def test_si_units_given_surface_and_frame_step(heap, tmp_path):
    root, v, truth = heap
    out = tmp_path / "si"
    x0, y0 = truth["surface"][0]
    x1, y1 = truth["surface"][1]
    assert main(["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", f"{x0},{y0},{x1},{y1}",
                 "--fps", str(truth["fps"]), "--px-size", str(truth["px_size"]), "--frames", "0:48:2",
                 "--workers", "0", "--out", str(out)]) == 0
    k = json.loads((out / "kinematics.json").read_text())
    # every second frame: beads move 0.8 d between analysed frames, velocities per second
    assert k["units"] == "m,s" and k["n_frames"] == 24
    assert k["us_inlet"] == pytest.approx(truth["si"]["us_inlet"], rel=0.05)
    assert k["delta"] == pytest.approx(truth["si"]["delta"], rel=0.10)
    assert k["L"] == pytest.approx(truth["si"]["L"], rel=0.05)


@pytest.mark.parametrize("extra, msg", [
    (["--fps", "0", "--px-size", "1e-4"], "must be > 0"),
    (["--fps", "100", "--px-size", "-1"], "must be > 0"),
    (["--fps", "100"], "both --fps and --px-size"),
    (["--surface", "10,75,5000,400"], "outside"),
])
def test_bad_arguments_fail_cleanly(heap, tmp_path, capsys, extra, msg):
    root, v, truth = heap
    out = tmp_path / "bad"
    args = ["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
            "--frames", "0:8", "--out", str(out)] + extra
    if "--surface" in extra:
        args = args[:4] + args[6:]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1
    assert not out.exists() or not any(out.iterdir())


def test_unusable_videos_fail_cleanly(tmp_path, capsys):
    import cv2

    blank = tmp_path / "blank.avi"
    vw = cv2.VideoWriter(str(blank), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (64, 48), isColor=False)
    for _ in range(5):
        vw.write(np.full((48, 64), 20, np.uint8))
    vw.release()
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\0" * 1000)
    for video in (blank, junk):
        out = tmp_path / ("o_" + video.stem)
        assert main(["track", str(video), "--diameter-px", "8", "--surface", "auto", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("heap-ptv: error:") or "error:" in err
        assert len(err.splitlines()) == 1
        assert not out.exists() or not any(out.iterdir())


def test_diameter_that_finds_nothing(heap, tmp_path, capsys):
    root, v, truth = heap
    out = tmp_path / "big"
    rc = main(["track", str(root / "video.avi"), "--diameter-px", "301", "--surface", "auto",
               "--frames", "0:6", "--out", str(out)])
    assert rc == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_fields_on_a_folder_without_tracks(tmp_path, capsys):
    (tmp_path / "kinematics.json").write_text("{}")
    assert main(["fields", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "tracks.parquet" in err and len(err.splitlines()) == 1


def test_too_few_frames(heap, tmp_path, capsys):
    root, v, truth = heap
    assert main(["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
                 "--frames", "0:2", "--out", str(tmp_path / "o")]) == 2
    assert "at least 3 frames" in capsys.readouterr().err


def test_background_subtraction_option(heap, tmp_path, capsys):
    import cv2

    root, v, truth = heap
    h, w = truth["shape"]
    bg = tmp_path / "bg.png"
    cv2.imwrite(str(bg), np.full((h, w), 15, np.uint8))  # the dark empty cell
    out = tmp_path / "bgout"
    assert main(["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
                 "--frames", "0:12", "--background", str(bg), "--workers", "0", "--out", str(out)]) == 0
    k = json.loads((out / "kinematics.json").read_text())
    assert abs(k["alpha_deg"] - truth["alpha_deg"]) < 0.5
    assert k["us_inlet"] == pytest.approx(truth["us_inlet_px_per_frame"], rel=0.1)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10), np.uint8))
    assert main(["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
                 "--frames", "0:12", "--background", str(small), "--out", str(tmp_path / "o2")]) == 2
    assert "--background" in capsys.readouterr().err


def _crop_for(surface, shape, d, depth, above):
    """Bounding box (r0, r1, c0, c1) of the band ``-depth d <= zs <= above d`` (plus a margin)."""
    xs = np.array([-above * d, surface.length + above * d])
    corners = []
    for z in (above * d, -depth * d):
        x, y = surface.to_image(xs, np.array([z, z]))
        corners.append(np.c_[x, y])
    c = np.concatenate(corners)
    m = 2 * d
    r0 = int(max(0, math.floor(c[:, 1].min() - m)))
    r1 = int(min(shape[0], math.ceil(c[:, 1].max() + m)))
    c0 = int(max(0, math.floor(c[:, 0].min() - m)))
    c1 = int(min(shape[1], math.ceil(c[:, 0].max() + m)))
    return (r0, r1, c0, c1)


@pytest.mark.parametrize("polarity", ["bright", "both"])
def test_strips_locate_the_same_features_as_one_window(heap, polarity):
    """Locating in column strips of the band (each cropped to its rows) finds the features
    of one bounding-box window in the band: the same beads, the same centres to a few
    thousandths of a pixel (the frame's dark level is taken over the band's pixels only),
    the same appearance (but where the rounded centre moves a pixel); and each bead once although strips overlap."""
    from heapseg.geometry import Surface
    from heapseg.frames import open_video
    from heapseg.ptv.locate import LocateParams, locate_frame
    from heapseg.ptv.tracker import _strips_for

    root, v, truth = heap
    s = Surface.from_points(truth["surface"])
    d = 10.0
    lp = LocateParams(d, polarity=polarity)
    _, img = next(open_video(root / "video.avi", "20:21").frames())
    crop = _crop_for(s, img.shape, d, 14, 3)
    strips = _strips_for(s, img.shape, d, 14, 3)
    assert len(strips) == 4
    box = (crop[1] - crop[0]) * (crop[3] - crop[2])
    assert sum((r1 - r0) * (c1 - c0) for r0, r1, c0, c1, *_ in strips) < 0.75 * box

    def band(f):
        xs, zs = s.to_surface(f["x"].to_numpy(), f["y"].to_numpy())
        return f[(zs > -14 * d) & (zs < 2 * d) & (xs > -2 * d) & (xs < s.length + 2 * d)].reset_index(drop=True)

    a = band(locate_frame(img, lp, crop=crop))
    b = band(locate_frame(img, lp, strips=strips))
    assert len(a) > 1000
    assert abs(len(a) - len(b)) <= 0.003 * len(a)
    dd, ii = cKDTree(b[["x", "y"]].to_numpy()).query(a[["x", "y"]].to_numpy())
    same = dd < 0.05
    assert same.mean() > 0.995
    assert np.median(dd) < 0.01
    # (the appearance is read at the rounded centre: a shift across a half pixel moves it)
    app = np.isclose(a["appearance"].to_numpy()[same], b["appearance"].to_numpy()[ii[same]], atol=1e-3)
    assert app.mean() > 0.99
    # no bead twice (strips overlap by 2 d): nearest-neighbour distance above the separation
    nn, _ = cKDTree(b[["x", "y"]].to_numpy()).query(b[["x", "y"]].to_numpy(), k=2)
    assert nn[:, 1].min() >= lp.sep


def test_tracks_do_not_depend_on_the_workers_or_their_timing(heap, tmp_path):
    """The band each frame is located in follows the surface estimate as it stood a fixed
    number of frames earlier, not whenever the frame happened to be decoded: two runs with
    two workers and one in a single process write the same tracks."""
    root, _, _ = heap
    texts = []
    for k, workers in enumerate(("2", "2", "0")):
        out = tmp_path / f"o{k}"
        assert main(["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
                     "--frames", "0:40", "--workers", workers, "--out", str(out)]) == 0
        texts.append(read_tracks(out / "tracks.parquet"))
    assert len(texts[0]) > 20_000
    pd.testing.assert_frame_equal(texts[0], texts[1])
    pd.testing.assert_frame_equal(texts[0], texts[2])


def test_track_frames_in_memory_is_what_track_writes(heap, tmp_path):
    """The notebook path (a video in memory, a Tracker fed frame by frame, kinematics in
    memory) gives the rows and numbers the writer puts in the folder."""
    from heapseg.kinematics import compute_kinematics as kinematics
    from heapseg.ptv import Tracker, TrackParams, open_video, track_frames

    root, _, _ = heap
    out = tmp_path / "o"
    assert main(["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
                 "--frames", "0:30", "--out", str(out)]) == 0
    on_disk = read_tracks(out / "tracks.parquet")
    video = open_video(root / "video.avi", "0:30")
    frames = np.stack([img for _, img in video.frames()])
    mem = track_frames(frames, diameter_px=10, surface="auto", workers=0)
    pd.testing.assert_frame_equal(mem, on_disk)
    # a Tracker fed one frame at a time, as a notebook loop would
    tr = Tracker(TrackParams(10.0), frames.shape[1:])
    for i, img in enumerate(frames):
        tr.feed(i, img)
    pd.testing.assert_frame_equal(tr.tracks(), on_disk)
    k = kinematics(mem)
    kf = json.loads((out / "kinematics.json").read_text())
    for key in ("us_inlet", "delta", "k", "q", "D", "L", "rise_velocity", "n_tracks"):
        assert k.summary[key] == pytest.approx(kf[key], rel=1e-9), key
    assert {"x", "z", "u", "w"} <= set(k.field.columns)


def test_gap_closing_is_the_same_through_both_doors(heap, tmp_path):
    """``--close-gaps 2`` on the command line and ``TrackParams(close_gaps=2)`` in memory give
    the same joined tracks, and they are not the tracks as linked."""
    from heapseg.ptv import TrackParams, open_video, track_frames

    root, _, _ = heap
    out = tmp_path / "g"
    assert main(["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
                 "--frames", "0:30", "--close-gaps", "2", "--out", str(out)]) == 0
    on_disk = read_tracks(out / "tracks.parquet")
    frames = np.stack([img for _, img in open_video(root / "video.avi", "0:30").frames()])
    mem = track_frames(frames, 10, params=TrackParams(10.0, workers=0, close_gaps=2))
    pd.testing.assert_frame_equal(mem, on_disk)
    joined = json.loads((out / "kinematics.json").read_text())["close_gaps"]
    assert joined["max_gap"] == 2 and joined["joined"] > 0
    linked = track_frames(frames, 10, params=TrackParams(10.0, workers=0))
    assert linked["particle"].nunique() == mem["particle"].nunique() + joined["joined"]


def test_library_errors_name_the_parameter_and_the_cli_the_flag(heap, capsys):
    """A Python caller reads the parameter it passed (diameter_px), a CLI user the flag."""
    from heapseg.errors import InputError
    from heapseg.ptv import track_frames

    root, _, _ = heap
    with pytest.raises(InputError, match=r"^diameter_px must be > 0") as err:
        track_frames(root / "video.avi", diameter_px=-1)
    assert "--" not in str(err.value)
    with pytest.raises(InputError, match=r"both fps and px_size"):
        track_frames(root / "video.avi", diameter_px=10, fps=400.0)
    assert main(["track", str(root / "video.avi"), "--diameter-px", "-1", "--surface", "auto",
                 "--out", "/nonexistent/x"]) == 2
    assert "--diameter-px must be > 0" in capsys.readouterr().err


def _track_in_daemon(path, q):
    from heapseg.ptv import track_frames

    try:
        q.put(track_frames(path, diameter_px=10, surface="auto", frames="0:30", workers=2))
    except Exception as exc:  # noqa: BLE001 -- reported to the test
        q.put(exc)


def test_tracking_inside_a_daemonic_worker_locates_in_process(heap):
    """A Dask worker (or a multiprocessing pool worker) is daemonic and may not start
    processes: tracking there locates in its own process and gives the same tracks."""
    import multiprocessing as mp

    from heapseg.ptv import track_frames

    root, _, _ = heap
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_track_in_daemon, args=(str(root / "video.avi"), q), daemon=True)
    p.start()
    got = q.get(timeout=300)
    p.join(30)
    assert not isinstance(got, Exception), got
    ref = track_frames(root / "video.avi", diameter_px=10, surface="auto", frames="0:30", workers=0)
    pd.testing.assert_frame_equal(got, ref)
