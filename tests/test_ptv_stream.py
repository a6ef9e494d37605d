"""ptv.parallel.stream: one decoder, a shared ring of frames, locating workers; results in frame order."""

import threading

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.ptv.locate import LocateParams, locate_frame
from heapseg.ptv.parallel.stream import locate_stream
from heapseg.synthetic.render import render_frame


def _frames(n, seed=0, shape=(120, 200), d=10.0):
    """n frames of beads on a square lattice, moved by one pixel per frame (known centres)."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(15, shape[1] - 15, 1.1 * d), np.arange(15, shape[0] - 15, 1.1 * d))
    x0, y0 = gx.ravel() + rng.uniform(-1, 1, gx.size), gy.ravel() + rng.uniform(-1, 1, gx.size)
    out = []
    for i in range(n):
        img = render_frame(shape, x0 + 0.5 * i, y0, d, np.zeros(x0.size, bool), rng=i,
                           ids=np.arange(x0.size))
        out.append((i, img))
    return out, (x0, y0)


@pytest.fixture(scope="module")
def video():
    return _frames(24)


@pytest.mark.parametrize("workers", [1, 2])
def test_parallel_equals_serial_and_in_order(video, workers):
    frames, _ = video
    lp = LocateParams(10.0)
    serial = {i: locate_frame(img, lp)[['x', 'y', 'mass', 'appearance']].to_numpy(float) for i, img in frames}
    got = list(locate_stream(iter(frames), frames[0][1].shape, frames[0][1].dtype, lp, workers=workers,
                             slots=3))
    assert [i for i, _ in got] == [i for i, _ in frames]  # frame order, although workers race
    for i, f in got:
        assert f.shape == serial[i].shape and f.shape[0] > 50
        np.testing.assert_array_equal(f, serial[i])


def test_features_are_the_beads(video):
    """The streamed features are the rendered beads (centres within 0.2 px)."""
    frames, (x0, y0) = video
    for i, f in locate_stream(iter(frames), frames[0][1].shape, np.uint8, LocateParams(10.0), workers=2):
        tx = x0 + 0.5 * i
        dist = np.hypot(f[:, 0, None] - tx[None], f[:, 1, None] - y0[None]).min(axis=1)
        assert np.median(dist) < 0.2


def test_strips_follow_the_callback(video):
    """strips_for(i) is asked per frame; features stay inside that frame's strip."""
    frames, _ = video
    asked = []

    def strips_for(i):
        asked.append(i)
        lo = 20 + 4 * i
        return [(0, 120, lo - 20, lo + 80, lo, lo + 60)]

    for i, f in locate_stream(iter(frames), (120, 200), np.uint8, LocateParams(10.0), workers=2,
                              strips_for=strips_for):
        lo = 20 + 4 * i
        assert len(f) and f[:, 0].min() >= lo and f[:, 0].max() < lo + 60
    assert sorted(asked) == [i for i, _ in frames]


def test_worker_error_is_raised_not_hung(video):
    frames, _ = video

    def bad(i):
        return [(0, 120, 0, 200, 0, 200)] if i < 5 else "not strips"

    with pytest.raises(RuntimeError, match="locating frame"):
        list(locate_stream(iter(frames), (120, 200), np.uint8, LocateParams(10.0), workers=2,
                           strips_for=bad))


def test_frame_of_another_shape_is_an_input_error(video):
    frames, _ = video
    odd = frames[:4] + [(4, np.zeros((100, 200), np.uint8))]
    with pytest.raises(InputError, match="frame 4 is 200x100"):
        list(locate_stream(iter(odd), (120, 200), np.uint8, LocateParams(10.0), workers=2))


def test_consumer_stopping_early_cleans_up(video):
    """Breaking out of the loop stops the decoder thread and the workers."""
    frames, _ = video
    before = threading.active_count()
    it = locate_stream(iter(frames * 10), (120, 200), np.uint8, LocateParams(10.0), workers=2, slots=2)
    for k, (i, f) in enumerate(it):
        if k == 3:
            break
    it.close()
    import multiprocessing as mp

    assert not [p for p in mp.active_children() if p.is_alive()]
    assert threading.active_count() <= before


def test_a_killed_worker_is_an_error_not_a_hang(video):
    """A worker that dies (out of memory, a crash) stops the stream with an error."""
    import os
    import signal

    frames, _ = video

    def strips_for(i):
        if i == 3:  # called in the decoding thread of the caller's process
            import multiprocessing as mp

            for p in mp.active_children():
                os.kill(p.pid, signal.SIGKILL)
        return None

    with pytest.raises(RuntimeError, match="worker died"):
        list(locate_stream(iter(frames * 4), (120, 200), np.uint8, LocateParams(10.0), workers=2,
                           strips_for=strips_for))


def test_strips_wait_for_the_frame_lag_before(video):
    """With a lag, strips_for for the k-th frame runs only once the caller has finished
    frame k - lag (so the caller's estimate as of that frame is ready), in frame order."""
    frames, _ = video
    finished = []
    seen = []

    def strips_for(i):
        seen.append((i, len(finished)))
        return None

    for i, f in locate_stream(iter(frames), (120, 200), np.uint8, LocateParams(10.0), workers=2,
                              strips_for=strips_for, lag=3):
        finished.append(i)
    assert [i for i, _ in seen] == [i for i, _ in frames]
    assert all(n_done >= k - 3 + 1 for k, (_, n_done) in enumerate(seen))


@pytest.mark.parametrize("method", ["spawn", "fork"])
def test_parallel_path_under_each_start_method(video, method):
    """The workers attach the shared ring by name: spawned workers (macOS, Windows, Jupyter)
    give the serial result, as forked ones do, and are gone afterwards."""
    import multiprocessing as mp

    if method not in mp.get_all_start_methods():
        pytest.skip(f"no {method} on this platform")
    frames, _ = video
    frames = frames[:10]
    lp = LocateParams(10.0)
    got = dict(locate_stream(iter(frames), frames[0][1].shape, frames[0][1].dtype, lp, workers=2,
                             start_method=method, slots=3))
    assert sorted(got) == [i for i, _ in frames]
    for i, img in frames:
        np.testing.assert_array_equal(got[i], locate_frame(img, lp)[["x", "y", "mass", "appearance"]].to_numpy(float))
    assert not [p for p in mp.active_children() if p.is_alive()]


def test_start_method_is_fork_only_without_other_threads():
    from heapseg.ptv.parallel.stream import choose_start_method as start_method

    ev = threading.Event()
    th = threading.Thread(target=ev.wait)
    th.start()
    try:
        assert start_method() == "spawn"  # a threaded process (a Jupyter kernel): never fork
    finally:
        ev.set()
        th.join()
    assert start_method("spawn") == "spawn"
    with pytest.raises(InputError, match="start_method"):
        start_method("teleport")


def test_progress_bars_leave_no_thread_so_workers_fork(tmp_path):
    """A progress bar, shown or not (a video written, a still averaged), starts no tqdm monitor
    thread: with it alive every later locate_stream of the process would spawn its workers."""
    import multiprocessing as mp

    from heapseg.progress import plain_bar, progress_bar
    from heapseg.ptv.parallel.stream import choose_start_method
    from heapseg.synthetic.writers import write_frames

    write_frames([np.zeros((20, 30), np.uint8)] * 3, tmp_path / "v.tif", "tiff", progress=False)
    for bar in (plain_bar(total=3, disable=True), plain_bar(total=3, disable=None),
                progress_bar(3, "x", progress=False)):
        bar.close()
    assert "tqdm_monitor" not in {t.name for t in threading.enumerate()}
    if "fork" in mp.get_all_start_methods():
        assert choose_start_method() == "fork"
