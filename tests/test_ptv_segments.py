"""Long videos in parallel segments (ptv.parallel): the stitched run equals the sequential one,
and a run killed with SIGKILL resumes to the same outputs (issue 14, items 2 and 3).

One 120-frame synthetic heap video (rising surface, diffusion, fresh random steps) is tracked
sequentially (one process, one stream) and in 3 segments of 40 frames by 2 workers.  The
segments are short on purpose: every segment starts with a 20-frame warm-up, and its surface
estimate is fitted on fewer frames than the sequential one's, so the band's edges differ by a
fraction of a pixel: the few links that change are those of beads lying on the band's edge.
"""

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from heapseg.ptv import parallel as sg
from heapseg.ptv.cli import main
from heapseg.outputs import MANIFEST  # (heapseg's record of what it wrote: not a temporary)
from heapseg.ptv import TrackParams, read_tracks

# one worker runs this module: its module fixtures render/track once, not once per worker
pytestmark = pytest.mark.xdist_group("ptv_segments")

N, SEG = 120, 40
KEYS = ("alpha_deg", "us_inlet", "us_slope", "L", "delta", "k", "q", "rise_velocity", "D")


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    root = tmp_path_factory.mktemp("seg")
    y0 = 60.0
    v = HeapVideo(shape=(300, 600), n_frames=N, surface=(10.0, y0, 590.0, y0 + 580 * math.tan(math.radians(20))),
                  D=0.05, tau=0.0, seed=3)
    write_video(v, root / "video.avi", "avi", progress=False)
    return root, v


def _args(root, out, workers, seg):
    return ["track", str(root / "video.avi"), "--diameter-px", "10", "--surface", "auto",
            "--workers", str(workers), "--segment-frames", str(seg), "--out", str(out)]


@pytest.fixture(scope="module")
def runs(video):
    root, v = video
    assert main(_args(root, root / "seq", 0, 0)) == 0
    assert main(_args(root, root / "seg", 2, SEG)) == 0
    return root


def _links(t: pd.DataFrame, key: np.ndarray) -> set:
    """(row key, successor's row key) of every link of a tracks table."""
    order = np.lexsort((t["frame"].to_numpy(), t["particle"].to_numpy()))
    p, k = t["particle"].to_numpy()[order], key[order]
    same = p[1:] == p[:-1]
    return set(zip(k[:-1][same].tolist(), k[1:][same].tolist()))


def _match_rows(a: pd.DataFrame, b: pd.DataFrame, tol: float) -> np.ndarray:
    """For each row of ``b``, the row of ``a`` at the same frame and position (within ``tol``
    px; the runs locate the same frames in strips cropped a row apart, which moves centroids
    by ~1e-4 px), else -1."""
    out = np.full(len(b), -1)
    ga = {f: np.flatnonzero(a["frame"].to_numpy() == f) for f in np.unique(a["frame"])}
    fb = b["frame"].to_numpy()
    for f in np.unique(fb):
        ib = np.flatnonzero(fb == f)
        ia = ga.get(f)
        if ia is None or not len(ia):
            continue
        d, j = cKDTree(a[["x", "y"]].to_numpy()[ia]).query(b[["x", "y"]].to_numpy()[ib], distance_upper_bound=tol)
        ok = np.isfinite(d)
        out[ib[ok]] = ia[j[ok]]
    return out


def test_plan_covers_every_frame_once_with_warm_ups():
    for n, workers, seg in ((120, 2, 40), (10_000, 16, 1000), (1000, 2, 1000), (4000, 16, None), (437, 3, 100)):
        segs = sg.plan(n, workers, seg)
        assert segs[0].lo == 0 and segs[-1].hi == n
        assert all(a.hi == b.lo for a, b in zip(segs, segs[1:]))  # contiguous, no frame twice
        assert all(s.lo % sg.ALIGN == 0 for s in segs)
        assert segs[0].warm == 0 and all(s.warm == max(0, s.lo - sg.OVERLAP) for s in segs[1:])
        assert len(segs) >= min(workers, math.ceil(n / (seg or sg.SEGMENT_FRAMES)))
    assert len(sg.plan(4000, 16)) == 16  # every worker gets a segment of >= MIN_SEGMENT frames
    assert sg.plan(300, 2, None) == []   # short: one stream
    assert sg.plan(5000, 0, 100) == [] and sg.plan(5000, 2, 0) == []


def test_segmented_run_equals_the_sequential_run(runs):
    root = runs
    a, b = read_tracks(root / "seq" / "tracks.parquet"), read_tracks(root / "seg" / "tracks.parquet")
    m = _match_rows(a, b, 0.1)
    # the same detections: rows found in both runs
    assert (m >= 0).mean() >= 0.999 and abs(len(a) - len(b)) <= 0.001 * len(a)
    la = _links(a, np.arange(len(a)))
    lb = {(i, j) for i, j in _links(b, m) if i >= 0 and j >= 0}
    same = len(la & lb) / len(la)
    assert same >= 0.999, same
    assert len(lb - la) <= 0.001 * len(la)  # and few links the sequential run does not have
    ka, kb = (json.loads((root / d / "kinematics.json").read_text()) for d in ("seq", "seg"))
    assert ka["n_frames"] == kb["n_frames"] == N
    for k in KEYS:
        assert kb[k] == pytest.approx(ka[k], rel=1e-3), k
    assert abs(kb["n_tracks"] - ka["n_tracks"]) <= 0.01 * ka["n_tracks"]
    # every frame tracked once, in order; no staging or temporary left behind
    assert sorted(b["frame"].unique()) == list(range(N)) and b["frame"].is_monotonic_increasing
    assert not [p for p in (root / "seg").iterdir() if p.name.startswith(".") and p.name != MANIFEST]


def _track_in_a_task(args):
    from heapseg.ptv.cli import main as ptv_main

    return ptv_main(args)


def test_inside_a_dask_task_the_segments_are_tasks_of_the_cluster(runs):
    """heapseg batch runs each experiment as a Dask task; a long video's segments then run as
    tasks of the same cluster (issue 14, item 4), and the result is the segmented run's."""
    from distributed import Client, LocalCluster, get_task_stream

    root = runs
    out = root / "dask"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
            Client(cl) as client:
        with get_task_stream(client) as ts:
            assert client.submit(_track_in_a_task, _args(root, out, 2, SEG)).result() == 0
        names = [t["key"] if isinstance(t["key"], str) else str(t["key"]) for t in ts.data]
    assert sum("run_segment" in n for n in names) == math.ceil(N / SEG)
    a, b = read_tracks(root / "seg" / "tracks.parquet"), read_tracks(out / "tracks.parquet")
    pd.testing.assert_frame_equal(a, b)
    ka, kb = (json.loads((d / "kinematics.json").read_text()) for d in (root / "seg", out))
    for k in KEYS:
        assert kb[k] == pytest.approx(ka[k], rel=1e-12), k


def _staged(out: Path) -> list[Path]:
    return sorted((out / sg.STAGING).glob("track-*/seg-*.json"))


def test_killed_run_resumes_to_the_same_outputs(runs, monkeypatch, capfd):
    root = runs
    out = root / "killed"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    pr = subprocess.Popen([sys.executable, "-m", "heapseg.ptv", *_args(root, out, 2, SEG)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    t0 = time.monotonic()
    try:
        while not _staged(out) and pr.poll() is None and time.monotonic() - t0 < 240:
            time.sleep(0.02)
    finally:
        pr.send_signal(signal.SIGKILL)
        pr.wait()
    done = _staged(out)
    assert done, "no segment was finished before the kill: " + pr.stderr.read().decode()[-500:]
    assert len(done) < 3 and not (out / "tracks.parquet").exists()  # killed mid-way
    time.sleep(1.0)  # (the workers notice their caller is gone within 0.5 s)
    before = {p.name: p.stat().st_mtime_ns for p in _staged(out)}
    kept = {}
    monkeypatch.setattr(sg, "clean_staging",  # look at the staging area before it is removed
                        lambda o: kept.update({p.name: p.stat().st_mtime_ns for p in _staged(Path(o))}))
    capfd.readouterr()
    assert main(_args(root, out, 2, SEG)) == 0
    # the resumed run says what it reuses: the segments finished before the kill
    assert f"resuming: {len(before)} of 3 segments done" in capfd.readouterr().err.splitlines()
    assert len(kept) == 3
    assert all(kept[n] == t for n, t in before.items())  # finished segments were not redone
    ref, got = read_tracks(root / "seg" / "tracks.parquet"), read_tracks(out / "tracks.parquet")
    pd.testing.assert_frame_equal(got, ref)
    ka, kb = (json.loads((d / "kinematics.json").read_text()) for d in (root / "seg", out))
    ka.pop("video"), kb.pop("video")
    assert kb == ka
    sg.clean_staging(out)
    assert not [p for p in out.iterdir() if p.name.startswith(".heapseg-tmp")]  # the killed run's temporary


def test_staging_key_follows_the_command(tmp_path):
    p = TrackParams(10.0)
    segs = sg.plan(120, 2, SEG)
    vid = tmp_path / "v.avi"
    vid.write_bytes(b"x" * 10)
    k = sg.staging_key(vid, None, p, segs, "auto")
    assert k == sg.staging_key(vid, None, replace(p, workers=5), segs, "auto")  # same segments
    for other in (sg.staging_key(vid, None, replace(p, depth=10.0), segs, "auto"),
                  sg.staging_key(vid, "0:100", p, segs, "auto"),
                  sg.staging_key(vid, None, p, sg.plan(120, 2, 60), "auto"),
                  sg.staging_key(vid, None, p, segs, (10, 60, 590, 270)),
                  sg.staging_key(vid, None, p, segs, "auto", c0=0.5)):
        assert other != k
    os.utime(vid, ns=(1, 1))  # the video changed
    assert sg.staging_key(vid, None, p, segs, "auto") != k
    # a different command's stale segments are dropped
    old = tmp_path / "out" / sg.STAGING / "track-0123456789abcdef"
    old.mkdir(parents=True)
    (old / "seg-00000.json").write_text("{}")
    sg.staging._staging(tmp_path / "out", k)
    assert not old.exists() and (tmp_path / "out" / sg.STAGING / f"track-{k}").is_dir()


def test_bad_segment_frames_is_one_line(tmp_path, capsys):
    assert main(["track", str(tmp_path / "v.avi"), "--diameter-px", "10", "--surface", "auto",
                 "--segment-frames", "-1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--segment-frames" in err[0]
