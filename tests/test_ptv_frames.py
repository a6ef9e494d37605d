"""heapseg.frames: streamed readers keep bit depth, read fps, honour ranges; real files open."""

import numpy as np
import pytest

from heapseg.errors import InputError
from heapseg.frames import FrameRange, open_video


def _write_folder(tmp_path, n=5, dtype=np.uint16):
    import cv2

    folder = tmp_path / "imgs"
    folder.mkdir()
    frames = []
    for i in range(n):
        img = (np.arange(12 * 16, dtype=np.uint32).reshape(12, 16) * 300 + i * 1000).astype(dtype)
        frames.append(img)
        cv2.imwrite(str(folder / f"frame_{i}.png"), img)  # natural order: 10 after 9
    return folder, frames


def test_frame_range_parse():
    assert FrameRange.parse("2:10:3").indices(100) == range(2, 10, 3)
    with pytest.raises(InputError, match="reaches past the end"):   # never silently cut short
        FrameRange.parse(":5").indices(3)
    assert FrameRange.parse(":3").indices(3) == range(0, 3)
    assert FrameRange.parse(None).indices(4) == range(4)
    for bad in ("5", "a:b", "4:2", "0:5:0"):
        with pytest.raises(InputError):
            FrameRange.parse(bad)


def test_folder_keeps_16_bit_and_order(tmp_path):
    folder, frames = _write_folder(tmp_path, n=12)
    v = open_video(folder, "1:12:5")
    assert v.info.dtype == "uint16" and v.info.fps is None
    got = list(v.frames())
    assert [i for i, _ in got] == [1, 6, 11]
    for i, img in got:
        assert img.dtype == np.uint16
        np.testing.assert_array_equal(img, frames[i])


def test_tiff_stack_streams(tmp_path):
    import tifffile

    stack = (np.random.default_rng(0).random((6, 20, 30)) * 65535).astype(np.uint16)
    path = tmp_path / "s.tif"
    tifffile.imwrite(path, stack)
    v = open_video(path)
    assert len(v) == 6 and v.shape == (20, 30)
    chunks = list(v.chunks(4))
    assert [len(c) for c in chunks] == [4, 2]
    np.testing.assert_array_equal(chunks[1][1][1], stack[5])


def test_avi_fps_and_grey(tmp_path):
    import cv2

    path = tmp_path / "v.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 250.0, (32, 24), isColor=True)
    for i in range(7):
        img = np.zeros((24, 32, 3), np.uint8)
        img[:, :, 1] = 10 * i  # green channel only
        vw.write(img)
    vw.release()
    v = open_video(path, "2:6")
    assert v.fps == pytest.approx(250.0)
    got = list(v.frames())
    assert [i for i, _ in got] == [2, 3, 4, 5]
    # BT.601 grey of pure green 10*i
    assert got[1][1].ndim == 2 and abs(int(got[1][1][5, 5]) - round(0.587 * 30)) <= 1


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="not found"):
        open_video(tmp_path / "nope.avi")
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(InputError):
        open_video(empty)
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video at all" * 100)
    with pytest.raises(InputError):
        open_video(junk)
    (tmp_path / "none").mkdir()
    with pytest.raises(InputError, match="no images"):
        open_video(tmp_path / "none")
    folder, _ = _write_folder(tmp_path, n=3)
    with pytest.raises(InputError, match="reaches past the end.*has 3 frames"):
        open_video(folder, "5:9")


def test_real_cine(shared_data):
    v = open_video(shared_data / "cine_781.cine")
    assert len(v) == 15 and v.shape == (256, 256)
    assert v.info.dtype == "uint16" and v.fps == pytest.approx(90000)
    n = 0
    for i, img in v.frames():
        assert img.dtype == np.uint16 and img.max() > 255  # 16-bit data kept
        n += 1
    assert n == 15


def test_real_mp4_and_locate_link(shared_data):
    import pandas as pd

    from heapseg.geometry import Surface
    from heapseg.ptv.link import LinkParams, link_frames
    from heapseg.ptv.locate import LocateParams, locate_frame

    v = open_video(shared_data / "discs.mp4", "0:6")
    assert v.fps == pytest.approx(30.0) and v.shape == (960, 1280) and v.info.n_total == 60
    feats = []
    for i, img in v.frames():
        assert img.ndim == 2 and img.dtype == np.uint8
        f = locate_frame(img, LocateParams(91.0))  # discs ~90 px across, ~100 in view
        assert 60 <= len(f) <= 130
        feats.append(f.assign(frame=i))
    feats = pd.concat(feats, ignore_index=True)
    tracks = link_frames(feats, LinkParams(91.0), Surface(0, 0, 1279, 1))
    # a nearly static packing: most discs are followed through all 6 frames
    lengths = tracks.groupby("particle").size()
    assert (lengths == 6).sum() >= 0.6 * len(feats[feats.frame == 0])
