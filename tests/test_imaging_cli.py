"""``heap-imaging profile`` end to end, stacks and videos as input, and bad input (issue 4 items 1, 6, 7)."""

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from heapseg.imaging import deposit_profile, read_grey
from heapseg.imaging.cli import main
from fakebed import box_truth, render_bed

SHAPE = (240, 480)
SURF = (30.0, 40.0, 450.0, 180.0)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bed")
    img, lab = render_bed(lambda x: 0.2 + 0.6 * x, shape=SHAPE, surface=SURF, seed=31, noise=0.0)
    heavy, _ = render_bed(0.0, shape=SHAPE, surface=SURF, seed=32)
    light, _ = render_bed(1.0, shape=SHAPE, surface=SURF, seed=33)
    cv2.imwrite(str(d / "deposit.png"), img)
    cv2.imwrite(str(d / "heavy.png"), heavy)
    cv2.imwrite(str(d / "light.png"), light)
    cv2.imwrite(str(d / "heavy_small.png"), heavy[:200])
    cv2.imwrite(str(d / "uniform.png"), np.full(SHAPE, 128, np.uint8))
    (d / "broken.png").write_bytes(b"not an image")
    # the same bed filmed: 6 frames with independent camera noise (a TIFF stack, a PNG folder, an AVI)
    rng = np.random.default_rng(5)
    frames = [np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8) for _ in range(6)]
    cv2.imwritemulti(str(d / "stack.tif"), frames)
    (d / "frames").mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(d / "frames" / f"f{i:03d}.png"), f)
    vw = cv2.VideoWriter(str(d / "video.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 30, SHAPE[::-1], isColor=False)
    for f in frames:
        vw.write(f)
    vw.release()
    return d, img, lab, frames


def _args(d, out, *extra, image="deposit.png", heavy="heavy.png"):
    return [ "profile", str(d / image), "--heavy-ref", str(d / heavy), "--light-ref", str(d / "light.png"),
             "--surface", ",".join(map(str, SURF)), "--below", "10", "--height", "30", "--out", str(out), *extra]


def test_profile_writes_csv_json_png(files, tmp_path, capsys):
    d, img, lab, _ = files
    out = tmp_path / "out"
    assert main(_args(d, out, "--px-size", "3e-4")) == 0
    assert "deposit profile: 20 bins" in capsys.readouterr().out
    df = pd.read_csv(out / "deposit.csv")
    assert list(df.columns) == ["x_norm", "c_light", "c_light_raw", "stderr", "n_px", "x_m"]
    meta = json.loads((out / "deposit.json").read_text())
    for key in ("box", "affine", "calibration", "alpha_deg", "surface"):
        assert key in meta
    assert meta["alpha_deg"] == pytest.approx(np.degrees(np.arctan2(140, 420)))
    assert meta["calibration"]["i_light_mean"] > meta["calibration"]["i_heavy_mean"]
    # the affine map in the JSON takes the box corners to the strip's corners
    m = np.array(meta["affine"]["matrix"])
    box = np.array(meta["box"])
    uv = box @ m[:, :2].T + m[:, 2]
    w, h = meta["affine"]["strip_size"]
    np.testing.assert_allclose(uv, [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], atol=1e-3)
    png = cv2.imread(str(out / "deposit.png"))
    assert png is not None and png.shape[0] > 600 and png.shape[1] > 600
    truth = box_truth(lab, box, np.array(meta["bin_edges"]))
    assert np.sqrt(np.mean((df.c_light_raw - truth) ** 2)) < 0.03


def test_box_corners_and_auto_surface_give_the_same_box_profile(files, tmp_path):
    d, *_ = files
    assert main(_args(d, tmp_path / "a")) == 0
    box = json.loads((tmp_path / "a" / "deposit.json").read_text())["box"]
    argv = ["profile", str(d / "deposit.png"), "--heavy-ref", str(d / "heavy.png"), "--light-ref",
            str(d / "light.png"), "--box", ",".join(f"{v:.6f}" for v in np.ravel(box)), "--out", str(tmp_path / "b")]
    assert main(argv) == 0
    a = pd.read_csv(tmp_path / "a" / "deposit.csv")
    b = pd.read_csv(tmp_path / "b" / "deposit.csv")
    np.testing.assert_allclose(a.c_light_raw, b.c_light_raw, atol=1e-4)
    argv = ["profile", str(d / "deposit.png"), "--heavy-ref", str(d / "heavy.png"), "--light-ref",
            str(d / "light.png"), "--surface", "auto", "--below", "12", "--height", "25", "--columns", "40,440",
            "--out", str(tmp_path / "c")]
    assert main(argv) == 0
    meta = json.loads((tmp_path / "c" / "deposit.json").read_text())
    assert meta["surface_source"] == "detected"
    assert abs(meta["alpha_deg"] - np.degrees(np.arctan2(140, 420))) < 0.5


@pytest.mark.parametrize("name", ["stack.tif", "frames", "video.avi"])
def test_stacks_and_videos_are_averaged_frame_by_frame(files, name):
    d, img, lab, frames = files
    g = read_grey(d / name, progress=False)
    assert g.n_frames == 6
    np.testing.assert_allclose(g.data, np.mean(frames, axis=0), atol=1e-9)
    # averaging six noisy frames gives the noise-free still's profile to within the noise / sqrt(6)
    kw = dict(surface=SURF, below=10, height=30)
    p_stack = deposit_profile(d / name, d / "heavy.png", d / "light.png", **kw)
    p_still = deposit_profile(img, d / "heavy.png", d / "light.png", **kw)
    assert np.abs(p_stack.c_light_raw - p_still.c_light_raw).max() < 0.01


@pytest.mark.parametrize("change, message", [
    (dict(image="missing.png"), "not found"),
    (dict(image="broken.png"), "cannot read"),
    (dict(heavy="heavy_small.png"), "same framing"),
    (dict(image="uniform.png"), "no particles"),
    (dict(extra=("--bins", "0")), "must be > 0"),
    (dict(extra=("--bins", "5000")), "narrower than one image column"),
    (dict(extra=("--bin-width", "0.01")), "needs the pixel size"),
    (dict(extra=("--height", "500")), "outside"),
])
def test_bad_input_is_a_one_line_error_and_writes_nothing(files, tmp_path, capsys, change, message):
    d, *_ = files
    out = tmp_path / "out"
    extra = change.pop("extra", ())
    rc = main(_args(d, out, *extra, **change))
    err = capsys.readouterr().err.strip()
    assert rc != 0
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def test_help_explains_units(capsys):
    assert main(["profile", "--help"]) == 0
    text = capsys.readouterr().out
    assert "px" in text and "metres" in text and "--surface auto" in text


def test_real_camera_files_are_averaged_frame_by_frame(shared_data):
    import cv2 as _cv2
    g = read_grey(shared_data / "discs.mp4", progress=False)        # H.264, colour, 60 frames
    assert g.n_frames == 60 and g.data.shape == (960, 1280) and g.bit_depth == 8
    cap = _cv2.VideoCapture(str(shared_data / "discs.mp4"))
    ok, first = cap.read()
    cap.release()
    assert ok and abs(g.data.mean() - _cv2.cvtColor(first, _cv2.COLOR_BGR2GRAY).mean()) < 10
    c = read_grey(shared_data / "cine_781.cine", progress=False)     # Phantom, uint16, 15 frames
    assert c.n_frames == 15 and c.data.shape == (256, 256) and c.bit_depth == 16
    assert c.data.max() > 255                                         # 16-bit depth kept


def test_surface_command_prints_the_detected_surface(files, capsys):
    d, *_ = files
    assert main(["surface", str(d / "deposit.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out["alpha_deg"] - np.degrees(np.arctan2(140, 420))) < 0.5
    assert out["units"] == "px" and len(out["surface"]) == 2
    assert main(["surface", str(d / "uniform.png")]) == 2
    assert "error" in capsys.readouterr().err
