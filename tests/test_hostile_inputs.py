"""Hostile inputs through the command lines (issue 15): every class of input a lab meets -- mixed exports,
a changed exposure, a covered box, truncated files, typos in the experiment, broken tables, absurd
resolutions -- ends in a correct result, a clean refusal or an explicit warning.

Each refusal asserts: exit status 2, one line on stderr naming the problem, no traceback, no decoder
chatter (libpng/FFmpeg, captured at file descriptor 2), and the output folder byte-for-byte as it was
(a folder holding an earlier good run stays untouched; a new --out is not left behind).  Accepted
inputs are checked against the clean input's result.  CLIs are called in-process (``main(argv)``).
"""

from __future__ import annotations

import json
import textwrap

import cv2
import numpy as np
import pandas as pd
import pytest

from heapseg.errors import InputError, run_cli
from heapseg.imaging.cli import main as imaging_main
from heapseg.model.cli import main as model_main
from heapseg.outputs import MANIFEST
from heapseg.ptv.cli import main as ptv_main

CHATTER = ("libpng", "Traceback", "[ffv1", "[mov", "[h264", "@ 0x", "usage:")


# --- helpers -----------------------------------------------------------------------------------

def _snapshot(folder):
    """{relative path: bytes} of everything under ``folder`` (None if it does not exist)."""
    if not folder.exists():
        return None
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _earlier_run(folder):
    """A folder holding a (pretend) good earlier run: it must survive a failed command unchanged."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "deposit.csv").write_text("x_norm,c_light\n0.5,0.5\n")
    (folder / "kinematics.json").write_text('{"units": "m,s"}\n')
    (folder / "sub").mkdir(exist_ok=True)
    (folder / "sub" / "old.txt").write_text("earlier results\n")
    # written by heapseg (its manifest says so): a later command may replace its files
    (folder / MANIFEST).write_text(json.dumps({"files": ["deposit.csv", "kinematics.json", "sub/old.txt"]}))
    return _snapshot(folder)


def _refused(capfd, rc, *fragments):
    """Exit 2, exactly one stderr line containing every fragment, no traceback or decoder chatter."""
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1, err
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    for junk in CHATTER:
        assert junk not in err, (junk, err)
    return lines[0]


def _warned(capfd, rc, *fragments):
    """Exit 0 and a one-line ``prog: warning:`` naming the problem; no chatter."""
    err = capfd.readouterr().err
    assert rc == 0, err
    # the warning about this input is one line (others, e.g. a short clip's D, may follow)
    warn = [ln for ln in err.splitlines() if ": warning: " in ln and fragments[0] in ln]
    assert len(warn) == 1, err
    assert all(ln.startswith(("heap-", "heapseg")) for ln in err.splitlines() if ln.strip()), err
    for frag in fragments:
        assert frag in warn[0], (frag, warn[0])
    for junk in CHATTER:
        assert junk not in err, (junk, err)
    return warn[0]


# --- deposit stills: bit depth, colour, exposure, covered box, truncated files --------------------

@pytest.fixture(scope="module")
def still(tmp_path_factory):
    """A realistic synthetic deposit (heap-synth deposit: 8-bit, noise, blur, uneven light) and variants."""
    from heapseg.synthetic.cli import main as synth_main

    d = tmp_path_factory.mktemp("still")
    assert synth_main(["deposit", "--out", str(d / "syn"), "--seed", "3"]) == 0
    syn = d / "syn"
    truth = json.loads((syn / "truth.json").read_text())["deposit"]
    img = cv2.imread(str(syn / "deposit.png"), cv2.IMREAD_UNCHANGED)
    heavy = cv2.imread(str(syn / "heavy_ref.png"), cv2.IMREAD_UNCHANGED)
    light = cv2.imread(str(syn / "light_ref.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint8 and img.ndim == 2

    def put(name, a):
        cv2.imwrite(str(d / name), a)

    put("deposit.png", img)
    put("heavy.png", heavy)
    put("light.png", light)
    put("deposit16.png", img.astype(np.uint16) * 257)                       # the same picture, 16 bit
    put("deposit_rgb_grey.png", np.repeat(img[:, :, None], 3, axis=2))      # grey saved as RGB
    tint = np.array([0.7, 0.9, 1.0])                                        # B, G, R: a warm cast
    put("deposit_tint.png", np.rint(img[:, :, None] * tint).astype(np.uint8))
    put("heavy_tint.png", np.rint(heavy[:, :, None] * tint).astype(np.uint8))
    put("light_tint.png", np.rint(light[:, :, None] * tint).astype(np.uint8))
    shift = lambda a, s: np.clip(a.astype(int) + s, 0, 255).astype(np.uint8)  # noqa: E731
    put("bright80.png", shift(img, 80))                                     # exposure far outside
    put("bright20.png", shift(img, 20))                                     # a little outside
    box = np.asarray(truth["box"])
    x_cut = int(box[0, 0] + 0.7 * (box[1, 0] - box[0, 0]))
    covered = img.copy()
    covered[:, x_cut:] = 0                                                  # a lens cap / hand over the end
    put("covered_black.png", covered)
    card = img.copy()
    card[:, x_cut:] = 120                                                   # a grey card: in range, no beads
    put("covered_card.png", card)
    put("light_low_contrast.png", np.clip(heavy.astype(float) * 1.02, 0, 255).astype(np.uint8))
    raw = (d / "deposit.png").read_bytes()
    (d / "truncated.png").write_bytes(raw[: len(raw) // 2])
    # same length, IEND intact, the middle overwritten: libpng's own complaint must not reach the user
    (d / "corrupt.png").write_bytes(raw[:200] + bytes(len(raw) - 212) + raw[-12:])
    # a stack of frames of the still, 16 bit, with one 8-bit frame among them
    (d / "frames").mkdir()
    for i in range(4):
        a = img.astype(np.uint16) * 257
        cv2.imwrite(str(d / "frames" / f"f{i:02d}.png"), a if i != 2 else img)
    return d, box


def _profile(d, box, out, image="deposit.png", heavy="heavy.png", light="light.png", extra=()):
    return ["profile", str(d / image), "--heavy-ref", str(d / heavy), "--light-ref", str(d / light),
            "--box", ",".join(f"{v:.6f}" for v in box.ravel()), "--out", str(out), *extra]


@pytest.fixture(scope="module")
def reference_profile(still, tmp_path_factory):
    d, box = still
    out = tmp_path_factory.mktemp("ref") / "out"
    assert imaging_main(_profile(d, box, out)) == 0
    return pd.read_csv(out / "deposit.csv"), json.loads((out / "deposit.json").read_text())


@pytest.mark.parametrize("image, heavy, light, tol", [
    ("deposit16.png", "heavy.png", "light.png", 0.005),           # 16-bit still, 8-bit references
    ("deposit_rgb_grey.png", "heavy.png", "light.png", 1e-6),     # grey picture stored as RGB
    ("deposit_tint.png", "heavy_tint.png", "light_tint.png", 0.01),  # all in colour: one conversion
])
def test_mixed_exports_give_the_all_8_bit_grey_profile(still, reference_profile, tmp_path, capfd,
                                                         image, heavy, light, tol):
    d, box = still
    ref, ref_meta = reference_profile
    out = tmp_path / "out"
    assert imaging_main(_profile(d, box, out, image, heavy, light)) == 0
    err = capfd.readouterr().err
    assert "warning" not in err and "libpng" not in err
    got = pd.read_csv(out / "deposit.csv")
    assert np.abs(got.c_light_raw - ref.c_light_raw).max() < tol
    meta = json.loads((out / "deposit.json").read_text())
    assert max(meta["calibration_check"]["outside_fraction_bins"]) < 0.05   # inside the references' range
    if image == "deposit16.png":
        assert meta["sources"]["image"]["bit_depth"] == 16 and meta["sources"]["heavy_ref"]["bit_depth"] == 8


def test_good_still_is_inside_the_reference_range(reference_profile):
    _, meta = reference_profile
    chk = meta["calibration_check"]
    assert len(chk["outside_fraction_bins"]) == meta["n_bins"]
    assert max(chk["outside_fraction_bins"]) < chk["warn_above"] and chk["warning"] is None


@pytest.mark.parametrize("image, heavy, light, fragments", [
    ("deposit_tint.png", "heavy.png", "light.png", ("in colour", "is grey")),
    ("bright80.png", "heavy.png", "light.png", ("outside the references' range", "exposure")),
    ("covered_black.png", "heavy.png", "light.png", ("outside the references' range", "covers the box")),
    ("covered_card.png", "heavy.png", "light.png", ("no particles in bin", "covers")),
    ("deposit.png", "heavy.png", "light_low_contrast.png", ("not clearly different", "too little contrast")),
    ("truncated.png", "heavy.png", "light.png", ("truncated PNG",)),
    ("corrupt.png", "heavy.png", "light.png", ("cannot read image",)),
    ("frames", "heavy.png", "light.png", ("f02.png", "8-bit grey", "16-bit grey", "bit depth")),
])
def test_unusable_stills_are_refused_and_the_old_folder_kept(still, tmp_path, capfd, image, heavy, light,
                                                               fragments):
    d, box = still
    out = tmp_path / "out"
    before = _earlier_run(out)
    rc = imaging_main(_profile(d, box, out, image, heavy, light))
    _refused(capfd, rc, *fragments)
    assert _snapshot(out) == before


def test_a_slightly_brighter_still_is_profiled_with_a_warning(still, reference_profile, tmp_path, capfd):
    d, box = still
    out = tmp_path / "out"
    rc = imaging_main(_profile(d, box, out, "bright20.png"))
    line = _warned(capfd, rc, "outside the references' grey-level range", "extrapolated")
    assert line.startswith("heap-imaging: warning: ")
    meta = json.loads((out / "deposit.json").read_text())
    chk = meta["calibration_check"]
    assert chk["warn_above"] < max(chk["outside_fraction_bins"]) <= chk["refuse_above"]
    assert chk["warning"] and "outside" in chk["warning"]
    # and the numbers are indeed off where the warning says so (brighter -> more "light")
    ref, _ = reference_profile
    assert (pd.read_csv(out / "deposit.csv").c_light_raw - ref.c_light_raw).mean() > 0.05


def test_new_out_is_not_left_behind_and_a_file_is_not_a_folder(still, tmp_path, capfd):
    d, box = still
    out = tmp_path / "new" / "out"
    _refused(capfd, imaging_main(_profile(d, box, out, "bright80.png")), "outside")
    assert not (tmp_path / "new").exists()
    blocker = tmp_path / "results.txt"
    blocker.write_text("keep me\n")
    _refused(capfd, imaging_main(_profile(d, box, blocker)), "is a file, not a folder")
    assert blocker.read_text() == "keep me\n"
    _refused(capfd, imaging_main(_profile(d, box, blocker / "sub")), "is a file, not a folder")


# --- videos: truncated, short, mixed frames --------------------------------------------------------

@pytest.fixture(scope="module")
def video(tmp_path_factory):
    from heapseg.synthetic.video import HeapVideo
    from heapseg.synthetic.writers import write_video

    d = tmp_path_factory.mktemp("video")
    v = HeapVideo(n_frames=30, D=0.05, seed=4)
    write_video(v, d / "full.avi", "avi", progress=False)
    raw = (d / "full.avi").read_bytes()
    (d / "cut.avi").write_bytes(raw[: len(raw) * 6 // 10])
    cap = cv2.VideoCapture(str(d / "cut.avi"))
    n_ok = 0
    while cap.read()[0]:
        n_ok += 1
    cap.release()
    assert 5 < n_ok < 30
    (d / "flat").mkdir()                                # a folder of frames without any beads
    for i in range(8):
        cv2.imwrite(str(d / "flat" / f"{i:03d}.png"), np.full((200, 300), 90, np.uint8))
    (d / "mixed").mkdir()                               # 16-bit frames, one 8-bit among them
    for i in range(6):
        a = np.full((200, 300), 30000, np.uint16)
        cv2.imwrite(str(d / "mixed" / f"{i:03d}.png"), a if i != 4 else (a // 257).astype(np.uint8))
    return d, n_ok


def _track(path, out, *extra):
    return ["track", str(path), "--diameter-px", "10", "--surface", "auto", "--workers", "0",
            "--out", str(out), *extra]


def test_truncated_video_is_tracked_on_the_frames_that_decode_with_a_warning(video, tmp_path, capfd):
    d, n_ok = video
    out = tmp_path / "out"
    rc = ptv_main(_track(d / "cut.avi", out))
    line = _warned(capfd, rc, "truncated or corrupt", f"decoding stopped at frame {n_ok} of the 30")
    assert line.startswith("heap-ptv: warning: ")
    k = json.loads((out / "kinematics.json").read_text())
    assert k["n_frames"] == n_ok                        # the frames actually used
    assert k["q"] > 0 and 15 < k["alpha_deg"] < 25


def test_frame_reader_reports_what_it_decoded(video):
    from heapseg.frames import open_video

    d, n_ok = video
    v = open_video(d / "cut.avi")
    with pytest.warns(Warning, match=f"decoding stopped at frame {n_ok}"):
        got = [i for i, _ in v.frames()]
    assert got == list(range(n_ok))
    assert v.frames_decoded == n_ok and v.truncated_at == n_ok
    rep = v.decode_report()
    assert rep["frames_expected"] == 30 and rep["frames_decoded"] == n_ok and rep["last_frame"] == n_ok - 1


@pytest.mark.parametrize("name, extra, fragments", [
    ("full.avi", ("--frames", "20:100"), ("--frames 20:100 reaches past the end", "30 frames")),
    ("mixed", (), ("frame 4 (004.png)", "8-bit grey", "16-bit grey")),
    ("flat", (), ("no particles found",)),             # fails inside the atomic writer
    ("full.avi", ("--diameter-px", "x"), ("--diameter-px", "--help")),
])
def test_unusable_videos_are_refused_and_leave_no_folder(video, tmp_path, capfd, name, extra, fragments):
    d, _ = video
    out = tmp_path / "out"
    argv = _track(d / name, out, *extra)
    _refused(capfd, ptv_main(argv), *fragments)
    assert not out.exists()
    before = _earlier_run(out)                        # and an existing folder is left as it was
    _refused(capfd, ptv_main(argv), *fragments)
    assert _snapshot(out) == before


# --- tables: NaN rows, text, percent -------------------------------------------------------------

@pytest.fixture(scope="module")
def table(tmp_path_factory):
    from heapseg.model.solver import solve

    d = tmp_path_factory.mktemp("table")
    pe, lam, delta, length, q = 189.0, 0.21, 0.02, 0.4, 3.5e-3
    x = (np.arange(20) + 0.5) / 20
    c = np.clip(solve(pe, lam).deposit_at(x) + 0.01 * np.random.default_rng(2).standard_normal(20), 0, 1)
    clean = pd.DataFrame({"x_norm": x, "c_light": c, "stderr": np.full(20, 0.01)})
    clean.to_csv(d / "clean.csv", index=False)
    text = clean.astype(object)
    text.loc[3, "c_light"] = "n/a"
    text.loc[11, "c_light"] = np.nan
    text.to_csv(d / "gappy.csv", index=False)
    pct = clean.copy()
    pct["c_light"] *= 100
    pct.to_csv(d / "percent.csv", index=False)
    off = clean.copy()
    off.loc[5, "c_light"] = 1.4
    off.to_csv(d / "outside.csv", index=False)
    mostly = clean.astype(object)
    mostly.loc[:12, "c_light"] = "?"
    mostly.to_csv(d / "mostly_text.csv", index=False)
    (d / "kin.json").write_text(json.dumps({"units": "m,s", "delta": delta, "L": length, "q": q,
                                            "D": 2 * q * delta / (pe * length), "k": 2.3,
                                            "S_D": lam * delta ** 2 / length}))
    clean.drop(index=[3, 11]).to_csv(d / "clean_minus_two.csv", index=False)
    return d


def test_rows_with_text_or_nan_are_dropped_with_a_counted_warning(table, tmp_path, capfd):
    d = table
    rc = model_main(["compare", "--deposit", str(d / "gappy.csv"), "--kinematics", str(d / "kin.json"),
                     "--out", str(tmp_path / "a")])
    _warned(capfd, rc, "dropped 2 of 20 rows", "lines 5, 13")
    assert model_main(["compare", "--deposit", str(d / "clean_minus_two.csv"), "--kinematics",
                       str(d / "kin.json"), "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "comparison.json").read_text())
    b = json.loads((tmp_path / "b" / "comparison.json").read_text())
    assert a["rms"] == pytest.approx(b["rms"], abs=1e-12)     # exactly the clean rows were used


@pytest.mark.parametrize("cmd", ["compare", "fit"])
@pytest.mark.parametrize("name, fragments", [
    ("percent.csv", ("looks like a percentage",)),
    ("outside.csv", ("c_light = 1.4", "not a light fraction")),
    ("mostly_text.csv", ("13 of 20 rows", "too few rows remain")),
])
def test_tables_that_are_not_light_fractions_are_refused(table, tmp_path, capfd, cmd, name, fragments):
    d = table
    out = tmp_path / "out"
    before = _earlier_run(out)
    argv = [cmd, "--deposit", str(d / name), "--out", str(out)]
    if cmd == "compare":
        argv[3:3] = ["--kinematics", str(d / "kin.json")]
    _refused(capfd, model_main(argv), *fragments)
    assert _snapshot(out) == before


# --- resources and parser errors ---------------------------------------------------------------

def test_absurd_resolution_is_a_user_error_with_the_limit(tmp_path, capfd):
    out = tmp_path / "out"
    rc = model_main(["predict", "--pe", "189", "--lambda", "0.21", "--nz", "100000000", "--out", str(out)])
    _refused(capfd, rc, "--nz", "between 8 and 4096")
    assert not out.exists()
    rc = model_main(["predict", "--pe", "189", "--lambda", "0.21", "--nx", "10000000", "--out", str(out)])
    _refused(capfd, rc, "--nx", "5000")


def test_out_of_memory_anywhere_is_a_one_line_user_error(capfd):
    def main(argv):
        np.empty(10 ** 16)                                   # far more than any machine has

    _refused(capfd, run_cli(main, [], prog="heap-x"), "heap-x: error: not enough memory")


def test_solver_messages_name_no_hidden_settings():
    from heapseg.model.solver import solve

    with pytest.raises(InputError) as err:
        solve(189.0, 0.21, nz=10 ** 6)
    assert "4096" in str(err.value)
    with pytest.raises(InputError) as err:                   # no room for a single refinement
        solve(2000.0, 2.0, nz=16, max_refine=0)
    msg = str(err.value)
    assert "too sharp" in msg and "max_refine" not in msg and "dmax" not in msg


@pytest.mark.parametrize("main, argv, prog", [
    (imaging_main, ["profile", "x.png"], "heap-imaging profile"),
    (imaging_main, ["nonsense"], "heap-imaging"),
    (ptv_main, ["track", "v.avi", "--diameter-px", "ten", "--surface", "auto", "--out", "o"], "heap-ptv track"),
    (model_main, ["predict", "--pe", "abc", "--out", "o"], "heap-model predict"),
    (model_main, ["predict", "--nz", "1e8", "--out", "o"], "heap-model predict"),
    (model_main, ["fit"], "heap-model fit"),
])
def test_parser_errors_are_one_line_with_a_pointer_to_help(main, argv, prog, capfd):
    line = _refused(capfd, main(argv), f"{prog}: error: ", f"(see '{prog} --help')")
    assert "usage" not in line


def test_heapseg_parser_errors_are_one_line(capfd):
    from heapseg.cli import main as heapseg_main

    _refused(capfd, heapseg_main(["run"]), "heapseg run: error: ", "--help")


# --- the experiment file: validated before any step runs -------------------------------------------

GOOD_TOML = """
name = "hostile"
[camera]
px_size = 3.0e-4
fps = 400.0
[particles]
diameter = 0.003
density_light = 2580.0
density_heavy = 7840.0
[deposit]
image = "deposit.png"
heavy_ref = "heavy.png"
light_ref = "light.png"
surface = [100.0, 80.0, 900.0, 371.0]
below = 40.0
height = 120.0
"""


@pytest.mark.parametrize("change, fragments", [
    (("px_size = 3.0e-4", "pxsize = 3.0e-4"), ("unknown key [camera] pxsize", "did you mean px_size?")),
    (("[camera]\npx_size = 3.0e-4\nfps = 400.0\n", ""), ("missing section [camera]",)),
    (("density_light = 2580.0", "density_light = 9000.0"), ("density_light = 9000", "wrong order")),
    (("[100.0, 80.0, 900.0, 371.0]", "[100.0, 80.0, 100.01, 80.0]"), ("[deposit] surface", "0.01 px long")),
    (("diameter = 0.003", "diameter = 3.0"), ("[particles] diameter = 3", "metres, not mm")),
    (("density_heavy = 7840.0", "density_heavy = 7840.0\nc0 = 1.0"), ("[particles] c0 = 1", "does not segregate")),
])
def test_bad_experiment_fails_before_any_step_and_keeps_the_old_results(still, tmp_path, capfd, change,
                                                                       fragments):
    from heapseg.cli import main as heapseg_main

    d, _ = still
    toml = d / f"exp_{abs(hash(change)) % 10 ** 8}.toml"
    toml.write_text(textwrap.dedent(GOOD_TOML).replace(*change))
    out = tmp_path / "run"
    before = _earlier_run(out)
    line = _refused(capfd, heapseg_main(["run", str(toml), "--out", str(out)]), *fragments)
    assert " --" not in line                                  # TOML terms, not CLI flags
    assert _snapshot(out) == before


# --- --out never loses a user's file: refused in one line, inputs byte-for-byte kept ------

@pytest.fixture()
def exp_folder(still, video, tmp_path):
    """An experiment folder as a lab keeps it: the still, both references, the video, the TOML, notes."""
    d, _ = still
    vd, _ = video
    e = tmp_path / "lab" / "exp"
    e.mkdir(parents=True)
    for src, name in (("deposit.png", "deposit.png"), ("heavy.png", "heavy.png"), ("light.png", "light.png")):
        (e / name).write_bytes((d / src).read_bytes())
    (e / "video.avi").write_bytes((vd / "full.avi").read_bytes())
    (e / "notes.txt").write_text("bead batch 7, humidity 40 %\n")
    toml = textwrap.dedent(GOOD_TOML) + '\n[video]\npath = "video.avi"\ndiameter_px = 10.0\nsurface = "auto"\n'
    (e / "experiment.toml").write_text(toml)
    return e


@pytest.mark.parametrize("where, fragments", [
    ("lab/exp", ("contains the input",)),                   # --out the experiment folder itself
    ("lab", ("contains the input",)),                       # --out a parent of it (and of notes.txt)
    ("lab/exp/deposit.png", ("is the input",)),
    ("", ("--out", "must not be empty")),
])
def test_heapseg_run_never_writes_over_its_inputs(exp_folder, capfd, monkeypatch, where, fragments):
    from heapseg.cli import main as heapseg_main

    lab = exp_folder.parent
    before = _snapshot(lab)
    monkeypatch.chdir(lab)
    out = where if where == "" else str(lab.parent / where)
    _refused(capfd, heapseg_main(["run", str(exp_folder / "experiment.toml"), "--out", out]), *fragments)
    assert _snapshot(lab) == before


def test_profile_out_holding_the_still_is_refused(still, tmp_path, capfd):
    d, box = still
    here = tmp_path / "here"
    here.mkdir()
    for name in ("deposit.png", "heavy.png", "light.png"):
        (here / name).write_bytes((d / name).read_bytes())
    before = _snapshot(here)
    _refused(capfd, imaging_main(_profile(here, box, here)), "contains the input", "deposit.png")
    assert _snapshot(here) == before


def test_predict_into_a_folder_with_a_measured_deposit_needs_force(tmp_path, capfd):
    out = tmp_path / "lab"
    out.mkdir()
    (out / "deposit.csv").write_text("x_norm,c_light\n0.1,0.2\n0.5,0.4\n0.9,0.8\n")
    (out / "notes.txt").write_text("keep\n")
    before = _snapshot(out)
    argv = ["predict", "--pe", "189", "--lambda", "0.21", "--out", str(out)]
    _refused(capfd, model_main(argv), "holds files heapseg did not write", "--force")
    assert _snapshot(out) == before
    assert model_main(argv + ["--force"]) == 0                      # --force: own outputs only
    assert (out / "notes.txt").read_text() == "keep\n" and (out / "prediction.png").is_file()
    capfd.readouterr()                    # deposit.csv is now heapseg's; notes.txt still the user's
    line = _refused(capfd, model_main(argv), "holds files heapseg did not write", "(notes.txt)")
    assert "more" not in line


@pytest.mark.parametrize("argv", [
    ["predict", "--pe", "189", "--lambda", "0.21", "--out", ""],
    ["fit", "--deposit", "d.csv", "--out", ""],
])
def test_empty_out_is_refused_and_the_current_folder_untouched(tmp_path, capfd, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "d.csv").write_text("x_norm,c_light\n0.1,0.2\n0.5,0.4\n0.9,0.8\n")
    before = _snapshot(tmp_path)
    _refused(capfd, model_main(argv), "--out", "must not be empty")
    assert _snapshot(tmp_path) == before


def test_compare_out_holding_its_deposit_is_refused_even_with_force(table, tmp_path, capfd):
    d = tmp_path / "t"
    d.mkdir()
    (d / "clean.csv").write_bytes((table / "clean.csv").read_bytes())
    before = _snapshot(d)
    argv = ["compare", "--deposit", str(d / "clean.csv"), "--kinematics", str(table / "kin.json"), "--out", str(d),
            "--force"]
    _refused(capfd, model_main(argv), "contains the input", "clean.csv")
    assert _snapshot(d) == before


def test_heapseg_run_out_dot_works_and_keeps_other_files_with_force(still, tmp_path, capfd, monkeypatch):
    """``--out .``: no 'Device or resource busy'; a folder with other files needs --force, which keeps them."""
    from heapseg.cli import main as heapseg_main

    d, _ = still
    toml = d / "deposit_only.toml"
    toml.write_text(textwrap.dedent(GOOD_TOML))
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    assert heapseg_main(["run", str(toml), "--out", ".", "--no-fit"]) == 0, capfd.readouterr().err
    assert (cwd / "report.md").is_file() and (cwd / "deposit" / "deposit.csv").is_file()
    (cwd / "notes.txt").write_text("mine\n")
    capfd.readouterr()
    _refused(capfd, heapseg_main(["run", str(toml), "--out", ".", "--no-fit"]), "notes.txt", "--force")
    assert heapseg_main(["run", str(toml), "--out", ".", "--no-fit", "--force"]) == 0
    assert (cwd / "notes.txt").read_text() == "mine\n" and (cwd / "report.md").is_file()
    assert not [p for p in cwd.iterdir() if p.name.startswith(".heapseg-run")]


def test_a_static_video_is_not_reported_as_a_flow_without_a_word(video, tmp_path, capfd):
    """All frames identical: tracked, but one warning line says there is no measurable flow."""
    d, _ = video
    cap = cv2.VideoCapture(str(d / "full.avi"))
    ok, frame = cap.read()
    cap.release()
    assert ok
    still = tmp_path / "static"
    still.mkdir()
    for i in range(12):
        cv2.imwrite(str(still / f"{i:03d}.png"), cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    rc = ptv_main(_track(still, tmp_path / "out"))
    _warned(capfd, rc, "the beads barely move", "static video")
