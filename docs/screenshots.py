"""Screenshots of inspect.html and geometry.html for docs/inspect.md (headless Chromium via selenium).

    python docs/screenshots.py OUT_OF_HEAPSEG_INSPECT_DIR      # writes docs/inspect.png, docs/geometry.png
"""

import shutil
import sys
import time
from pathlib import Path

from selenium import webdriver
from selenium.webdriver.chrome.service import Service


def main(folder):
    folder = Path(folder).resolve()
    docs = Path(__file__).resolve().parent
    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--force-device-scale-factor=1",
              "--window-size=1400,1000"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    try:
        drv.get((folder / "inspect.html").as_uri())
        time.sleep(1.0)
        drv.execute_script("var s = document.getElementById('video_first'); if (s) s.scrollIntoView();")
        time.sleep(0.3)
        drv.save_screenshot(str(docs / "inspect.png"))
        drv.get((folder / "geometry.html").as_uri())
        time.sleep(1.0)
        drv.execute_script("window.heapsegGeometry.setScale('fit'); window.heapsegGeometry.setMode('below')")
        time.sleep(0.3)
        drv.save_screenshot(str(docs / "geometry.png"))
    finally:
        drv.quit()


if __name__ == "__main__":
    main(sys.argv[1])
