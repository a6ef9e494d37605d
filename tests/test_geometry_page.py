"""geometry.html in a real browser: headless Chromium (Debian's chromium + chromium-driver) under selenium.

Clicks at known image positions at display scales 1 and 1/3 (a still 3000 px wide), reads back the
TOML lines the page writes (within 1 image pixel), checks the drawn line's pixels on a screenshot, and
measures the deposit with the page's geometry against heap-synth's own.  A missing browser fails.
"""

from __future__ import annotations

import math
import shutil
import time
import tomllib

import numpy as np
import pytest

pytestmark = pytest.mark.xdist_group("geometry_page")

WINDOW = (1400, 1100)


@pytest.fixture(scope="module")
def browser():
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:  # the test extra installs it: no skip
        pytest.fail("selenium is not installed (pip install -e '.[test]')")
    driver_path, chromium = shutil.which("chromedriver"), shutil.which("chromium")
    if driver_path is None or chromium is None:
        pytest.fail("headless Chromium is needed: apt-get install chromium chromium-driver "
                    f"(chromedriver: {driver_path}, chromium: {chromium})")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--force-device-scale-factor=1",
              f"--window-size={WINDOW[0]},{WINDOW[1]}", "--allow-file-access-from-files"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(driver_path), options=opts)
    drv.set_window_size(*WINDOW)
    yield drv
    drv.quit()


@pytest.fixture(scope="module")
def wide_still():
    """A 3000 x 900 px deposit still with its references and exact box (heap-synth)."""
    from heapseg.synthetic.deposit import DepositScene, default_surface, make_deposit

    sc = DepositScene(shape=(900, 3000), surface=default_surface((900, 3000), alpha_deg=9.0, margin=120, top=60),
                      diameter_px=24, delta_px=110, seed=3)
    return make_deposit(sc)


def _open(browser, path):
    browser.get(path.as_uri())
    for _ in range(100):
        if browser.execute_script("return window.heapsegGeometry && window.heapsegGeometry.ready()"):
            return
        time.sleep(0.05)
    pytest.fail("geometry.html did not load its image")


def _rect(browser):
    return browser.execute_script("var r = document.getElementById('view').getBoundingClientRect();"
                                  "return [r.left, r.top, r.width, r.height];")


def _click(browser, mode, x_img, y_img, natural_w):
    """Click at the CSS pixel nearest image point (x, y); returns the image point the click stands for."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.action_builder import ActionBuilder

    browser.execute_script(f"window.heapsegGeometry.setMode('{mode}')")
    left, top, w, h = _rect(browser)
    view = browser.execute_script("return window.heapsegGeometry.view()")
    s = w / natural_w * view["zoom"]                   # CSS px per image px
    cx, cy = round(left + (x_img - view["ox"]) * s), round(top + (y_img - view["oy"]) * s)
    ab = ActionBuilder(browser)
    ab.pointer_action.move_to_location(cx, cy).click()
    ab.perform()
    ActionChains(browser).reset_actions()
    return (cx - left) / s + view["ox"], (cy - top) / s + view["oy"]


def _toml(browser) -> dict:
    return tomllib.loads(browser.find_element("id", "toml").get_attribute("value"))


def test_clicks_at_scale_one_round_trip(browser, tmp_path):
    from heapseg.geometry_page import write_geometry_page

    img = (np.indices((300, 500)).sum(axis=0) % 7 * 30).astype(np.uint8)
    page = write_geometry_page(tmp_path / "geometry.html", [("video", "frame", img)])
    _open(browser, page)
    browser.execute_script("window.heapsegGeometry.setScale(1)")
    assert abs(_rect(browser)[2] - 500) < 0.01
    up = _click(browser, "up", 20, 30, 500)
    down = _click(browser, "down", 470, 200, 500)
    e1 = _click(browser, "bead1", 100, 250, 500)
    e2 = _click(browser, "bead2", 112, 250, 500)
    t = _toml(browser)
    assert np.allclose(t["video"]["surface"], [*up, *down], atol=0.11)
    assert np.allclose(t["video"]["surface"], [20, 30, 470, 200], atol=1.0)
    assert t["video"]["diameter_px"] == pytest.approx(math.dist(e1, e2), abs=0.11)
    assert t["video"]["diameter_px"] == pytest.approx(12.0, abs=1.0)
    assert "deposit" not in t


def test_wide_still_at_one_third_scale_gives_the_same_deposit(browser, tmp_path, wide_still):
    """The 3000 px still shown at 1/3: clicked surface, below and height within 1 image pixel, the line drawn
    where it belongs, and the deposit measured with the page's TOML equal to the one with heap-synth's box."""
    import cv2

    from heapseg import imaging
    from heapseg.geometry_page import write_geometry_page

    dep = wide_still
    box = np.asarray(dep.truth["box"], float)
    (x0, y0), (x1, y1) = box[0], box[1]
    sx0, sy0, sx1, sy1 = np.asarray(dep.truth["surface"], float).ravel()
    below_true = float(box[0, 1] - sy0)
    height_true = float(box[3, 1] - box[0, 1])
    page = write_geometry_page(tmp_path / "geometry.html", [("deposit", "still", dep.image)])
    _open(browser, page)
    browser.execute_script("window.heapsegGeometry.setScale(1/3)")
    left, top, w, h = _rect(browser)
    assert abs(w - 1000) < 0.01 and abs(h - 300) < 0.01
    up = _click(browser, "up", sx0, sy0, 3000)
    down = _click(browser, "down", sx1, sy1, 3000)
    t = _toml(browser)
    assert np.allclose(t["deposit"]["surface"], [*up, *down], atol=0.11)          # what was clicked
    assert np.allclose(t["deposit"]["surface"], [sx0, sy0, sx1, sy1], atol=1.6)   # (1/3 scale: 3 px a CSS px)
    s = t["deposit"]["surface"]

    def y_at(x):
        return s[1] + (x - s[0]) * (s[3] - s[1]) / (s[2] - s[0])
    xm = 1500.0
    pb = _click(browser, "below", xm, y_at(xm) + below_true, 3000)
    ph = _click(browser, "height", xm, y_at(xm) + below_true + height_true, 3000)
    t = _toml(browser)
    assert t["deposit"]["below"] == pytest.approx(pb[1] - y_at(pb[0]), abs=0.11)
    assert t["deposit"]["height"] == pytest.approx(ph[1] - y_at(ph[0]) - t["deposit"]["below"], abs=0.11)
    assert t["deposit"]["below"] == pytest.approx(below_true, abs=1.6)
    # zoomed in 3x about the upstream end: image-pixel precision; the upstream point set exactly
    browser.execute_script("window.heapsegGeometry.setView(3, 0, 0)")
    up = _click(browser, "up", round(sx0), round(sy0), 3000)
    assert np.allclose(_toml(browser)["deposit"]["surface"][:2], [round(sx0), round(sy0)], atol=0.11)
    browser.execute_script("window.heapsegGeometry.setView(1, 0, 0)")
    t = _toml(browser)
    s = t["deposit"]["surface"]

    # the drawn surface line: magenta pixels along it on a screenshot (device scale 1)
    shot = cv2.imdecode(np.frombuffer(browser.get_screenshot_as_png(), np.uint8), cv2.IMREAD_COLOR)
    magenta = (shot[..., 2] > 200) & (shot[..., 1] < 90) & (shot[..., 0] > 200)
    hits = 0
    for f in np.linspace(0.05, 0.95, 19):
        cx = left + (s[0] + f * (s[2] - s[0])) / 3
        cy = top + (s[1] + f * (s[3] - s[1])) / 3
        r, c = int(round(cy)), int(round(cx))
        hits += bool(magenta[r - 2:r + 3, c - 2:c + 3].any())
    assert hits == 19
    assert magenta.sum() < 20 * 1000        # a line, not the page

    # the deposit with the page's TOML lines vs heap-synth's exact box: the same profile
    ref = imaging.measure_deposit(dep.image, dep.heavy_ref, dep.light_ref, box=box.tolist(), bins=12)
    got = imaging.measure_deposit(dep.image, dep.heavy_ref, dep.light_ref, surface=t["deposit"]["surface"],
                                  below=t["deposit"]["below"], height=t["deposit"]["height"], bins=12)
    assert np.allclose(got.box, box, atol=2.5)
    assert np.abs(got.profile["c_light"] - ref.profile["c_light"]).max() < 0.02
    assert got.alpha_deg == pytest.approx(ref.alpha_deg, abs=0.1)


def test_heapseg_geometry_command_on_a_video(tmp_path):
    """heapseg geometry VIDEO: one self-contained page with the chosen frame."""
    import cv2

    from heapseg.cli import main

    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"f{k:03d}.png"), np.full((60, 80), 40 * k, np.uint8))
    assert main(["geometry", str(folder), "--out", str(tmp_path / "g"), "--frame", "2"]) == 0
    html = (tmp_path / "g" / "geometry.html").read_text()
    assert '"key": "video"' in html and "frame 2" in html and "data:image/png;base64," in html
    assert main(["geometry", str(folder), "--out", str(tmp_path / "g"), "--frame", "5"]) == 2


def _click_zoomed(browser, mode, x, y, natural_w, natural_h, zoom=3.0):
    """Click at image point (x, y) with the view zoomed ``zoom`` times about it (as a user aims)."""
    vw, vh = natural_w / zoom, natural_h / zoom
    ox = min(max(x - vw / 2, 0.0), natural_w - vw)
    oy = min(max(y - vh / 2, 0.0), natural_h - vh)
    browser.execute_script(f"window.heapsegGeometry.setView({zoom}, {ox}, {oy})")
    got = _click(browser, mode, x, y, natural_w)
    browser.execute_script("window.heapsegGeometry.setView(1, 0, 0)")
    return got


def test_page_toml_runs_the_chain_like_heap_synths(browser, tmp_path, wide_still):
    """A 3000 px still and a 3000 px video frame shown at 1/3 scale, their lines clicked (zoomed 3x at the
    ends, as a user aims; the frame's surface off the pixel grid): the TOML the page writes gives, through the chain's deposit step and video
    set-up, the c_l per bin of heap-synth's own TOML within 0.02, and the tracked surface at the first
    frame within 1 px (its end points and the first frame's detections' z_s)."""
    import cv2

    from heapseg import ptv
    from heapseg.chain import _deposit_step, _video_params
    from heapseg.experiment import load_experiment
    from heapseg.geometry_page import write_geometry_page
    from heapseg.synthetic.experiment import ExperimentSetup, dumps_toml, experiment_toml
    from heapseg.synthetic.video import HeapVideo

    dep = wide_still
    sx0, sy0, sx1, sy1 = np.asarray(dep.truth["surface"], float).ravel()
    video = HeapVideo(shape=(900, 3000), n_frames=4, surface=(sx0 + 0.37, sy0 + 30.42, sx1 - 0.21, sy1 + 30.3), diameter_px=24,
                      delta=110, us_inlet=6.0, D=0.5, seed=3)
    states = list(video.states())
    frames = [video.render(st) for st in states]
    folder = tmp_path / "exp"
    (folder / "video").mkdir(parents=True)
    for name, img in (("deposit", dep.image), ("heavy_ref", dep.heavy_ref), ("light_ref", dep.light_ref)):
        cv2.imwrite(str(folder / f"{name}.png"), img)
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / "video" / f"{k:05d}.png"), f)
    synth = experiment_toml(ExperimentSetup(diameter_px=24.0, n_frames=4, profile="logistic"), dep.truth,
                            video.truth(trajectories=None), "video",
                            {"source": "logistic", "x_mid": 0.5, "width": 0.1, "c0": 0.5}, dep.scene)

    # the page: the still's line, below and height; the frame's line and one bead's diameter
    page = write_geometry_page(tmp_path / "geometry.html", [("deposit", "still", dep.image),
                                                            ("video", "first frame", frames[0])])
    _open(browser, page)
    browser.execute_script("window.heapsegGeometry.setScale(1/3)")
    browser.execute_script("window.heapsegGeometry.select('deposit')")
    _click_zoomed(browser, "up", sx0, sy0, 3000, 900)
    _click_zoomed(browser, "down", sx1, sy1, 3000, 900)
    xm = 1500.0
    ym = sy0 + (xm - sx0) * (sy1 - sy0) / (sx1 - sx0)
    d_toml = synth["deposit"]
    _click(browser, "below", xm, ym + d_toml["below"], 3000)
    _click(browser, "height", xm, ym + d_toml["below"] + d_toml["height"], 3000)
    browser.execute_script("window.heapsegGeometry.select('video')")
    vx0, vy0, vx1, vy1 = synth["video"]["surface"]
    _click_zoomed(browser, "up", vx0, vy0, 3000, 900)
    _click_zoomed(browser, "down", vx1, vy1, 3000, 900)
    st = states[0]
    b = int(np.argmin(np.abs(st.d - 24.0) + 1e3 * ((st.x < 300) | (st.x > 2700) | (st.y < 100) | (st.y > 800))))
    _click_zoomed(browser, "bead1", st.x[b] - st.d[b] / 2, st.y[b], 3000, 900)
    _click_zoomed(browser, "bead2", st.x[b] + st.d[b] / 2, st.y[b], 3000, 900)
    clicked = _toml(browser)
    mine = {**synth, "deposit": {k: v for k, v in synth["deposit"].items() if k not in ("box", "surface", "below",
                                                                                       "height")},
            "video": {**synth["video"], **clicked["video"]}}
    mine["deposit"].update(clicked["deposit"])
    for name, data in (("synth.toml", synth), ("page.toml", mine)):
        (folder / name).write_text(dumps_toml(data))
    ref, got = load_experiment(folder / "synth.toml"), load_experiment(folder / "page.toml")
    # the page's own values: no box, its clicked lines and bead
    assert got.deposit.box is None and np.allclose(got.video.surface, clicked["video"]["surface"])
    assert got.video.diameter_px == pytest.approx(st.d[b], abs=1.0)

    # the chain's deposit step
    r_ref, r_got = _deposit_step(ref, tmp_path / "dep_ref"), _deposit_step(got, tmp_path / "dep_got")
    assert np.abs(r_got.profile["c_light"] - r_ref.profile["c_light"]).max() < 0.02
    # the chain's video set-up, tracked over the 4 frames
    stack = np.stack(frames)
    tr = {}
    for key, e in (("ref", ref), ("got", got)):
        tr[key] = ptv.track_frames(stack, float(e.video.diameter_px), surface=list(e.video.surface),
                                   params=_video_params(e), progress=False)
    s_ref = np.asarray(tr["ref"].attrs["heapseg"]["surface"], float)
    s_got = np.asarray(tr["got"].attrs["heapseg"]["surface"], float)
    assert np.abs(s_got - s_ref).max() < 1.0
    # the same beads located in the first frame, at the same depth below the surface (within 1 px)
    f_ref, f_got = (t[t["frame"] == t["frame"].min()] for t in (tr["ref"], tr["got"]))
    assert abs(len(f_got) - len(f_ref)) < 0.02 * len(f_ref)
    from scipy.spatial import cKDTree

    dist, j = cKDTree(f_ref[["x", "y"]].to_numpy()).query(f_got[["x", "y"]].to_numpy())
    near = dist < 1.0
    assert near.mean() > 0.95
    dz = f_got["zs"].to_numpy()[near] - f_ref["zs"].to_numpy()[j[near]]
    assert np.abs(dz).max() < 1.0
