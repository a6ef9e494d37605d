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
