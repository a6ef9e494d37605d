"""heapseg inspect: overlays of every input, validation drawn on its picture (small synthetic experiment)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from heapseg.synthetic.experiment import dumps_toml

pytestmark = pytest.mark.xdist_group("inspect")


@pytest.fixture(scope="module")
def small_experiment(tmp_path_factory) -> Path:
    from heapseg.synthetic.experiment import ExperimentSetup, write_experiment

    out = tmp_path_factory.mktemp("inspect") / "exp"
    write_experiment(out, ExperimentSetup(n_frames=8, profile="logistic", seed=2), progress=False)
    return out / "experiment.toml"


def _variant(toml: Path, name: str, edit) -> Path:
    data = tomllib.loads(toml.read_text())
    edit(data)
    p = toml.parent / name
    p.write_text(dumps_toml(data))
    return p


def test_inspect_writes_every_overlay_and_one_page(small_experiment, tmp_path):
    from heapseg.inspect import inspect_experiment

    res = inspect_experiment(small_experiment, tmp_path / "out")
    assert res.ok, [p.message for p in res.problems]
    assert set(res.pictures) == {"deposit", "heavy_ref", "light_ref", "video_first", "video_last"}
    for p in res.pictures.values():
        assert p.is_file() and p.stat().st_size > 10_000
    page = res.html.read_text()
    # self-contained: every picture embedded, the TOML's values beside them, no external resource
    assert page.count("data:image/png;base64,") == 5
    assert "[deposit] surface" in page and "[video] diameter_px" in page
    assert not re.search(r"(src|href)=['\"]https?:", page)
    # the measured facts: species by colour with their confidence, the detected repose angle
    f = res.facts["video_first"]
    assert f["detections (first frame)"] > 500
    assert "light" in f["by species"] and "heavy" in f["by species"]
    assert float(f["mean species confidence"]) > 0.8
    assert abs(float(res.facts["deposit"]["detected repose angle"].rstrip("°")) - 20.0) < 1.5
    geo = res.geometry_html.read_text()
    assert "<script src" not in geo and "http" not in geo.split("<script id=\"config\"")[0]
    assert '"key": "deposit"' in geo and '"key": "video"' in geo


def test_wrong_video_surface_is_flagged_on_its_picture(small_experiment, tmp_path):
    """A [video] surface line 80 px below the beads' top passes load_experiment; inspect flags it, on the
    first-frame picture, in the page and the command's exit status."""
    from heapseg.cli import main

    def lower(d):
        s = d["video"]["surface"]
        d["video"]["surface"] = [s[0], s[1] + 80.0, s[2], s[3] + 80.0]
        d.pop("deposit")
    bad = _variant(small_experiment, "wrong_surface.toml", lower)
    out = tmp_path / "bad"
    assert main(["inspect", str(bad), "--out", str(out), "--frames", "3"]) == 1
    page = (out / "inspect.html").read_text()
    sec = page[page.index("<section id='video_first'>"):]
    sec = sec[:sec.index("</section>")]
    assert re.search(r"\[video\] surface lies (7\d|8\d) px \(\d\.\d bead diameters\) below the beads", sec)
    # drawn: the flagged line in the picture's red (the issue colour) on top of the frame
    import cv2

    img = cv2.imread(str(out / "video_first.png"))
    red = (img[..., 2] > 220) & (img[..., 1] < 60) & (img[..., 0] < 60)
    assert red.sum() > 2000


def test_validation_message_of_the_run_is_drawn(small_experiment, tmp_path):
    """What load_experiment refuses (a deposit surface point outside the image) is recorded with its source
    and marked on the deposit picture; the other pictures are still drawn."""
    from heapseg.inspect import inspect_experiment

    def outside(d):
        d["deposit"].pop("box")
        d["deposit"]["surface"] = [40.0, 45.0, 1200.0, 480.0]
        d.pop("video")
    res = inspect_experiment(_variant(small_experiment, "outside.toml", outside), tmp_path / "o")
    run = [p for p in res.problems if p.source == "load_experiment"]
    assert len(run) == 1 and run[0].picture == "deposit"
    assert "outside the 1000x720 px image" in run[0].message and run[0].points == [[1200.0, 480.0]]
    assert not res.ok and "deposit" in res.pictures and "heavy_ref" in res.pictures


def test_deposit_surface_in_the_air(small_experiment, tmp_path):
    from heapseg.inspect import inspect_experiment

    def up(d):
        d["deposit"].pop("box")
        s = d["deposit"]["surface"]
        d["deposit"]["surface"] = [s[0], s[1] - 40.0, s[2], s[3] - 40.0]
        d["deposit"]["below"] += 40.0
        d.pop("video")
    res = inspect_experiment(_variant(small_experiment, "air.toml", up), tmp_path / "a", geometry_page=False)
    msgs = [p.message for p in res.problems if p.picture == "deposit"]
    assert any("above the beads (in the air)" in m for m in msgs), msgs


def test_plot_functions_make_their_own_axes(small_experiment):
    """heapseg.plot: ax=None -> an Agg figure without pyplot; an ax given is drawn on and returned."""

    import pandas as pd
    from matplotlib.figure import Figure

    from heapseg import plot
    from heapseg.experiment import load_experiment

    exp = load_experiment(small_experiment)
    img = np.zeros((720, 1000))
    ax = plot.geometry(img, exp.deposit)
    assert isinstance(ax.figure, Figure) and len(ax.lines) >= 3
    tracks = pd.DataFrame({"frame": [0, 0, 1, 1], "particle": [1, 2, 1, 2], "x": [10., 20., 12., 21.],
                           "y": [10., 10., 11., 10.], "species": ["light", "heavy"] * 2,
                           "species_conf": [0.9, 0.6, 0.9, 0.6]})
    assert plot.detections(None, tracks, ax=ax) is ax
    assert plot.geometry(img, exp.video).lines


def test_report_shows_what_was_measured_on(small_experiment, tmp_path):
    """report.html's first figure: the run's box on the still, its tracks on one frame."""
    import json

    from heapseg import imaging, ptv
    from heapseg.experiment import load_experiment
    from heapseg.report import write_report

    exp = load_experiment(small_experiment)
    d = exp.deposit
    (tmp_path / "deposit").mkdir()
    (tmp_path / "ptv").mkdir()
    r = imaging.measure_deposit(d.image, d.heavy_ref, d.light_ref, box=[list(q) for q in d.box], bins=d.bins)
    (tmp_path / "deposit" / "deposit.json").write_text(json.dumps(r.to_json()))
    v = ptv.open_video(exp.video.path, "0:3")
    tr = ptv.track_frames(np.stack([f for _, f in v.frames()]), 10.0, surface=exp.video.surface, workers=0)
    tr.attrs = {}
    tr.to_parquet(tmp_path / "ptv" / "tracks.parquet")
    html = write_report(exp, tmp_path).with_suffix(".html").read_text()
    assert (tmp_path / "measured_on.png").stat().st_size > 10_000
    assert "<h2>What was measured on" in html
    # the inlet region of the c0 check, shaded with its legend entry: the first 0.2 L of the layer below
    # the first-frame surface (points 0.1 L and 0.3 L along it, 2 d deep, by plain trigonometry)
    from heapseg.inspect import measured_on

    ax = measured_on(exp, tmp_path).axes[1]
    assert "inlet region of the c0 check (x_s < 0.2 L)" in [t.get_text() for t in ax.get_legend().get_texts()]
    patch = [p for p in ax.patches if p.get_label().startswith("inlet region")][0]
    x0, y0, x1, y1 = np.ravel(exp.video.surface)
    length = np.hypot(x1 - x0, y1 - y0)
    t, nrm = np.array([x1 - x0, y1 - y0]) / length, np.array([-(y1 - y0), x1 - x0]) / length
    nrm = nrm if nrm[1] > 0 else -nrm                 # into the heap (image y down)
    inside = np.array([x0, y0]) + 0.1 * length * t + 20.0 * nrm
    outside = np.array([x0, y0]) + 0.3 * length * t + 20.0 * nrm
    assert patch.get_path().contains_point(inside) and not patch.get_path().contains_point(outside)


def test_imaging_preview_draws_the_deposit_from_arguments(small_experiment, tmp_path, capsys):
    """``heap-imaging preview`` with ``heap-imaging profile``'s options: the overlays inspect draws, its
    measured mean c_l against the beads counted in the box (truth.json), and a surface line typed 60 px
    too low flagged (exit 1) on the deposit picture."""
    import json

    from heapseg.imaging.cli import main

    exp = small_experiment.parent
    truth = json.loads((exp / "truth.json").read_text())["deposit"]
    (x0, y0), (x1, y1) = truth["surface"]
    below = truth["box"][0][1] - y0
    height = truth["box"][3][1] - truth["box"][0][1]
    common = [str(exp / "deposit.png"), "--heavy-ref", str(exp / "heavy_ref.png"), "--light-ref",
              str(exp / "light_ref.png"), "--below", f"{below}", "--height", f"{height}", "--bins", "20"]
    out = tmp_path / "good"
    assert main(["preview", *common, "--surface", f"{x0},{y0},{x1},{y1}", "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} >= {"deposit.png", "heavy_ref.png", "light_ref.png", "preview.html"}
    page = (out / "preview.html").read_text()
    assert page.count("data:image/png;base64,") == 3 and "--below" in page
    assert "mean c_l" in page
    mean_cl = float(re.search(r"mean c_l</i></td><td>([\d.]+)", page).group(1))
    assert abs(mean_cl - float(np.mean(truth["light_fraction"]))) < 0.05
    bad = tmp_path / "bad"
    assert main(["preview", *common, "--surface", f"{x0},{y0 + 60},{x1},{y1 + 60}", "--out", str(bad)]) == 1
    err = capsys.readouterr().err
    assert re.search(r"error: deposit: \[deposit\] surface lies (5\d|6\d) px .* below the beads' top", err)


def test_ptv_preview_draws_the_video_from_arguments(small_experiment, tmp_path, capsys):
    """``heap-ptv preview`` with ``heap-ptv track``'s options: detections coloured by species on the first
    and last frames, the surface detected from the beads at the truth's repose angle, the given line
    (truth.json's first-frame surface) within a bead diameter of it."""
    import json

    from heapseg.ptv.cli import main

    exp = small_experiment.parent
    truth = json.loads((exp / "truth.json").read_text())["video"]
    s = np.ravel(truth["surface"])
    out = tmp_path / "prev"
    rc = main(["preview", str(exp / "video.avi"), "--diameter-px", "10", "--surface", ",".join(map(str, s)),
               "--frames", "0:8", "--heavy-ref", str(exp / "heavy_ref.png"), "--light-ref",
               str(exp / "light_ref.png"), "--n-frames", "3", "--roi", "0,0,1000,0,1000,720,0,720",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert {p.name for p in out.iterdir()} >= {"video_first.png", "video_last.png", "preview.html"}
    page = (out / "preview.html").read_text()
    assert page.count("data:image/png;base64,") == 2 and "--diameter-px" in page
    n = int(re.search(r"detections \(first frame\)</i></td><td>(\d+)", page).group(1))
    assert n > 500
    assert "light: " in page and "heavy: " in page
    alpha = float(re.search(r"detected repose angle</i></td><td>([\d.]+)", page).group(1))
    assert abs(alpha - truth["alpha_deg"]) < 1.5
    off = float(re.search(r"surface line vs detected</i></td><td>([+-][\d.]+) px", page).group(1))
    assert abs(off) < 10.0


def test_inspect_and_previews_never_write_over_their_inputs(small_experiment):
    """inspect/preview --out the experiment's own folder (where deposit.png is) is refused with
    one line and exit 2, and the inputs are left as they were."""
    import subprocess
    import sys

    exp = small_experiment.parent
    before = {p.name: p.read_bytes() for p in exp.iterdir() if p.is_file()}
    cmds = [["-m", "heapseg", "inspect", str(small_experiment), "--out", str(exp)],
            ["-m", "heapseg.imaging", "preview", str(exp / "deposit.png"), "--heavy-ref", str(exp / "heavy_ref.png"),
             "--light-ref", str(exp / "light_ref.png"), "--surface", "auto", "--below", "50", "--height", "50",
             "--out", str(exp)],
            ["-m", "heapseg.ptv", "preview", str(exp / "video.avi"), "--diameter-px", "10", "--out", str(exp)]]
    for c in cmds:
        r = subprocess.run([sys.executable, *c], capture_output=True, text=True)
        assert r.returncode == 2, (c, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "input" in r.stderr, r.stderr
    assert {p.name: p.read_bytes() for p in exp.iterdir() if p.is_file()} == before


def test_inspect_and_geometry_refuse_an_empty_out(small_experiment, tmp_path):
    """--out '' is not the current folder: one line, exit 2, nothing written."""
    import subprocess
    import sys

    for c in (["inspect", str(small_experiment)], ["geometry", str(small_experiment.parent / "deposit.png")]):
        r = subprocess.run([sys.executable, "-m", "heapseg", *c, "--out", ""], capture_output=True, text=True,
                           cwd=tmp_path)
        assert r.returncode == 2 and "must not be empty" in r.stderr, r.stderr
    assert not any(tmp_path.iterdir())
