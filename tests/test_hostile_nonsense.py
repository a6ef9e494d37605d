"""Silent nonsense and decoder chatter through the command lines: each case's expected outcome is
stated in its parametrisation -- exit 2 with one ``prog: error:`` line, or exit 0 with one
``prog: warning:`` line naming the problem -- and no decoder or numpy text reaches stderr.

Cases: pure noise as a deposit still; a time-reversed video; a surface line in the air; diameter_px
off by a factor 3 either way; a --background taken from the video; identical species references;
truncated and corrupt-header TIFF stacks and stills; a failed segmented run (nothing left behind);
heap-synth's --out rule; an over-long path.  CLIs are called in-process (``main(argv)``); numpy's
RuntimeWarnings are turned into errors around each call, so one that escapes fails the case.
"""

from __future__ import annotations

import json
import struct
import warnings

import cv2
import numpy as np
import pytest
import tifffile

from heapseg.imaging.cli import main as imaging_main
from heapseg.model.cli import main as model_main
from heapseg.ptv.cli import main as ptv_main
from heapseg.synthetic.cli import main as synth_main

CHATTER = ("libpng", "Traceback", "[ WARN", "<tifffile", "RuntimeWarning", "internal error", "usage:", "@ 0x")


def _call(main, argv):
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)      # numpy chatter would be an internal error
        return main([str(a) for a in argv])


def _lines(capfd):
    err = capfd.readouterr().err
    for junk in CHATTER:
        assert junk not in err, (junk, err)
    return err, [ln for ln in err.splitlines() if ln.strip()]


def _refused(capfd, rc, *fragments):
    err, lines = _lines(capfd)
    assert rc == 2 and len(lines) == 1, err
    assert ": error: " in lines[0] and all(f in lines[0] for f in fragments), lines[0]
    return lines[0]


def _warned(capfd, rc, *fragments):
    """Exit 0 and exactly one warning line holding every fragment (other warnings may be there too)."""
    err, lines = _lines(capfd)
    assert rc == 0, err
    hit = [ln for ln in lines if ": warning: " in ln and all(f in ln for f in fragments)]
    assert len(hit) == 1, err
    return hit[0]


# --- fixtures: one short synthetic heap video, its frames, and files made from them ------------------

@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    d = tmp_path_factory.mktemp("clip")
    write_video(HeapVideo(n_frames=24, D=0.05, seed=4), d / "full.avi", "avi", progress=False)
    cap = cv2.VideoCapture(str(d / "full.avi"))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
    cap.release()
    assert len(frames) == 24
    (d / "reversed").mkdir()
    for i, f in enumerate(frames[::-1]):
        cv2.imwrite(str(d / "reversed" / f"{i:03d}.png"), f)
    cv2.imwrite(str(d / "first.png"), frames[0])
    with tifffile.TiffWriter(d / "stack.tif") as tw:              # one page per frame, as cameras write
        for f in frames[:12]:
            tw.write(f, contiguous=False, photometric="minisblack", metadata=None)
    raw = (d / "stack.tif").read_bytes()
    (d / "cut.tif").write_bytes(raw[: len(raw) * 6 // 10])        # cut inside page 7
    (d / "huge.tif").write_bytes(_huge_header(raw))
    bad_offset = bytearray(raw)
    bad_offset[4:8] = struct.pack("<I", 0xFFFFFFF0)              # first page offset past the end
    (d / "bad_offset.tif").write_bytes(bytes(bad_offset))
    tifffile.imwrite(d / "still.tif", frames[0])
    (d / "huge_still.tif").write_bytes(_huge_header((d / "still.tif").read_bytes()))
    png = (d / "first.png").read_bytes()
    (d / "cut.png").write_bytes(png[: len(png) // 2])
    # a frame folder whose 18th frame is damaged inside (header and end marker intact)
    (d / "damaged").mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(d / "damaged" / f"{i:03d}.png"), f)
    p = (d / "damaged" / "017.png").read_bytes()
    (d / "damaged" / "017.png").write_bytes(p[:200] + bytes(len(p) - 212) + p[-12:])
    return d


def _huge_header(raw: bytes) -> bytes:
    """The TIFF with its first page's ImageWidth and ImageLength set to 200000 px."""
    b = bytearray(raw)
    off = struct.unpack("<I", b[4:8])[0]
    for k in range(struct.unpack("<H", b[off:off + 2])[0]):
        e = off + 2 + 12 * k
        tag, typ = struct.unpack("<HH", b[e:e + 4])
        if tag in (256, 257):
            b[e + 8:e + 12] = struct.pack("<I", 200000) if typ == 4 else struct.pack("<HH", 60000, 0)
    return bytes(b)


def _track(video, out, *extra, diameter=10):
    return ["track", video, "--diameter-px", diameter, "--surface", "auto", "--workers", "0", "--out", out, *extra]


# --- exit 0, one warning line: the numbers are physically implausible --------------------------------

@pytest.mark.parametrize("case, video, extra, diameter, fragments", [
    ("time-reversed video", "reversed", (), 10, ("the heap surface sinks", "time-reversed")),
    ("surface line in the air", "full.avi", ("--surface", "100,5,900,30"), 10,
     ("length L could not be measured", "misses the heap")),
    ("diameter_px 3x too large", "full.avi", (), 30, ("bead texture repeats every 11 px", "--diameter-px is 30")),
    ("diameter_px 3x too small", "full.avi", (), 3.3, ("bead texture repeats every 11 px", "--diameter-px is 3.3")),
    ("background from the first frame", "full.avi", ("--background", "first.png"), 10,
     ("--background holds the video's beads", "empty cell")),
    ("identical references", "full.avi", ("--heavy-ref", "first.png", "--light-ref", "first.png"), 10,
     ("barely tells the references apart", "different beads")),
    ("truncated TIFF stack", "cut.tif", (), 10, ("truncated or corrupt", "decoding stopped at frame 7")),
])
def test_implausible_tracks_are_tracked_with_one_warning(clip, tmp_path, capfd, case, video, extra, diameter,
                                                         fragments):
    out = tmp_path / "out"
    extra = [str(clip / a) if a.endswith(".png") else a for a in extra]
    argv = _track(clip / video, out, *extra, diameter=diameter)
    if "--surface" in extra:                       # the given line replaces 'auto'
        argv[4:6] = []
    line = _warned(capfd, _call(ptv_main, argv), *fragments)
    assert line.startswith("heap-ptv: warning: ")
    assert (out / "kinematics.json").is_file()


def test_a_good_clip_is_tracked_without_those_warnings(clip, tmp_path, capfd):
    rc = _call(ptv_main, _track(clip / "full.avi", tmp_path / "out"))
    err, _ = _lines(capfd)
    assert rc == 0, err
    for frag in ("sinks", "could not be measured", "repeats every", "holds the video's beads", "barely tells"):
        assert frag not in err, err


# --- exit 2, one error line: unreadable or meaningless inputs ---------------------------------------

@pytest.mark.parametrize("video, extra, fragments", [
    ("huge.tif", (), ("header announces 200000x200000 px", "corrupt header")),
    ("bad_offset.tif", (), ("cannot read TIFF", "invalid offset to first page")),
    ("full.avi", ("--background", "cut.png"), ("--background", "truncated PNG")),
    ("full.avi", ("--background", "huge_still.tif"), ("--background", "more than 1073741824 pixels")),
    ("full.avi", ("--heavy-ref", "cut.png", "--light-ref", "first.png"), ("reference image", "truncated PNG")),
])
def test_unreadable_video_inputs_are_one_line(clip, tmp_path, capfd, video, extra, fragments):
    out = tmp_path / "out"
    extra = [str(clip / a) if a.endswith((".png", ".tif")) else a for a in extra]
    _refused(capfd, _call(ptv_main, _track(clip / video, out, *extra)), *fragments)
    assert not out.exists()


def test_a_failed_segmented_run_leaves_no_folder(clip, tmp_path, capfd):
    """A frame that does not decode, found by a worker: exit 2, and no --out (no resumable staging either)."""
    out = tmp_path / "new" / "out"
    argv = _track(clip / "damaged", out, "--segment-frames", "8")
    argv[argv.index("--workers") + 1] = "2"
    _refused(capfd, _call(ptv_main, argv), "017.png", "cannot read image")
    assert not (tmp_path / "new").exists()


@pytest.fixture(scope="module")
def deposit(tmp_path_factory):
    d = tmp_path_factory.mktemp("dep")
    assert synth_main(["deposit", "--out", str(d / "syn"), "--seed", "3"]) == 0
    img = cv2.imread(str(d / "syn" / "deposit.png"), cv2.IMREAD_UNCHANGED)
    noise = np.random.default_rng(1).integers(0, 256, img.shape).astype(np.uint8)   # no beads, no heap
    cv2.imwrite(str(d / "noise.png"), noise)
    box = np.asarray(json.loads((d / "syn" / "truth.json").read_text())["deposit"]["box"])
    return d, ",".join(f"{v:.6f}" for v in box.ravel())


def test_pure_noise_has_no_free_surface(deposit, capfd):
    d, _ = deposit
    _refused(capfd, _call(imaging_main, ["surface", d / "noise.png"]), "no free surface", "noise")
    assert _call(imaging_main, ["surface", d / "syn" / "deposit.png"]) == 0     # the real still has one
    assert json.loads(capfd.readouterr().out)["alpha_deg"] == pytest.approx(20.0, abs=0.5)


@pytest.mark.parametrize("image, box", [("noise.png", True), ("noise.png", False), ("syn/deposit.png", True)])
def test_pure_noise_is_not_profiled_as_a_deposit(deposit, tmp_path, capfd, image, box):
    d, b = deposit
    out = tmp_path / "out"
    where = ["--box", b] if box else ["--surface", "auto", "--below", "40", "--height", "100"]
    rc = _call(imaging_main, ["profile", d / image, "--heavy-ref", d / "syn" / "heavy_ref.png",
                              "--light-ref", d / "syn" / "light_ref.png", *where, "--out", out])
    if image == "noise.png":
        _refused(capfd, rc, "noise")
        assert not out.exists()
    else:
        assert rc == 0 and (out / "deposit.csv").is_file()


@pytest.mark.parametrize("name, fragments", [
    ("huge_still.tif", ("cannot read page 0", "more than 1073741824 pixels")),
    ("bad_offset.tif", ("cannot read image",)),
])
def test_damaged_tiff_stills_are_one_line(clip, deposit, tmp_path, capfd, name, fragments):
    d, b = deposit
    _refused(capfd, _call(imaging_main, ["profile", clip / name, "--heavy-ref", d / "syn" / "heavy_ref.png",
                                         "--light-ref", d / "syn" / "light_ref.png", "--box", b,
                                         "--out", tmp_path / "o"]), *fragments)


# --- heap-synth keeps the --out rule of the other commands --------------------------------------------

def test_heap_synth_needs_force_beside_foreign_files_and_keeps_them(tmp_path, capfd):
    out = tmp_path / "lab"
    out.mkdir()
    (out / "notes.txt").write_text("keep\n")
    argv = ["deposit", "--out", out, "--seed", "3", "--width", "500", "--height", "400"]
    _refused(capfd, _call(synth_main, argv), "holds files heapseg did not write", "(notes.txt)", "--force")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert _call(synth_main, argv + ["--force"]) == 0
    assert (out / "notes.txt").read_text() == "keep\n" and (out / "deposit.png").is_file()
    capfd.readouterr()
    prof = out / "profile.csv"
    prof.write_text("x_norm,c_light\n0.1,0.2\n0.5,0.5\n0.9,0.8\n")
    _refused(capfd, _call(synth_main, argv + ["--force", "--profile", prof]), "contains the input", "profile.csv")
    _refused(capfd, _call(synth_main, ["deposit", "--out", ""]), "--out", "must not be empty")


# --- an over-long path is named as such -------------------------------------------------------------

@pytest.mark.parametrize("where", ["--deposit", "--out"])
def test_a_5000_character_path_is_too_long_not_an_internal_error(tmp_path, capfd, where):
    long = tmp_path / ("a" * 5000)
    dep = tmp_path / "d.csv"
    dep.write_text("x_norm,c_light\n" + "".join(f"{(i + 0.5) / 10},{0.1 + 0.08 * i}\n" for i in range(10)))
    argv = ["fit", "--deposit", long if where == "--deposit" else dep, "--out", long if where == "--out" else
            tmp_path / "o"]
    _refused(capfd, _call(model_main, argv), "path too long", "255 per name")
