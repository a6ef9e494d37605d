"""The first run after an install (an empty kernel cache) says on stderr that it compiles;
a run with the kernels cached says nothing.  Fresh processes, the cache in a temp folder."""

import os
import subprocess
import sys
from pathlib import Path

# one small kernel of ptv._kernels, called as the locating code calls it
CODE = ("import numpy as np; from heapseg.ptv import _kernels as _peaks; "
        "a = np.ones((8, 8), np.float32); _peaks.refine_image(a, 1, np.float32(0.5), a); "
        "assert abs(float(a[0, 0]) - 0.501) < 1e-6; print('ran')")


def _run(cache):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    return subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, timeout=300)


def test_cold_cache_says_it_compiles_once_warm_cache_is_silent(tmp_path):
    cold = _run(tmp_path)
    assert cold.returncode == 0 and "ran" in cold.stdout, cold.stderr
    said = [ln for ln in cold.stderr.splitlines() if "compiling kernels" in ln]
    assert len(said) == 1, cold.stderr  # one line, however many kernels compile
    assert said[0].startswith("heapseg: compiling kernels (first run after install")
    assert any(tmp_path.rglob("*.nbi")), "the kernel was not cached"
    warm = _run(tmp_path)
    assert warm.returncode == 0 and "ran" in warm.stdout, warm.stderr
    assert "compiling" not in warm.stderr, warm.stderr


SPAWNED = ("import multiprocessing as mp\n"
           "def work(_):\n"
           "    import numpy as np\n"
           "    from heapseg.ptv import _kernels as _peaks\n"
           "    a = np.ones((8, 8), np.float32); _peaks.refine_image(a, 1, np.float32(0.5), a)\n"
           "    return float(a[0, 0])\n"
           "if __name__ == '__main__':\n"
           "    with mp.get_context('spawn').Pool(2) as p:\n"
           "        print(p.map(work, range(2)))\n")


def test_spawned_workers_compiling_say_nothing(tmp_path):
    """Workers (spawned: fresh interpreters) compile quietly; the parent speaks for a run."""
    script = tmp_path / "spawned.py"
    script.write_text(SPAWNED)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0 and r.stdout.count("0.5009") == 2, (r.stdout, r.stderr)
    assert any((tmp_path / "cache").rglob("*.nbi")), "the workers did not compile"
    assert "compiling" not in r.stderr, r.stderr


CODE16 = ("import sys, numpy as np; from heapseg.ptv.locate import LocateParams, locate_array; "
          "dt = np.uint16 if sys.argv[1] == '16' else np.uint8; yy, xx = np.mgrid[0:60, 0:80]; "
          "img = 200 * np.exp(-((xx - 30) ** 2 + (yy - 30) ** 2) / 8.0) + 10; "
          "img = (img * (200 if sys.argv[1] == '16' else 1)).astype(dt); "
          "print(len(locate_array(img, LocateParams(8.0))))")


def test_notice_once_per_install_not_again_for_the_first_16_bit_video(tmp_path):
    """The README's one line (README.md: "said once on stderr"), on the first run only: the
    first 16-bit frames compile new specialisations of the kernels, quietly."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "compiles the numba kernels" in readme and "said once on" in readme
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    runs, cached = [], []
    for bits in ("8", "16"):
        runs.append(subprocess.run([sys.executable, "-c", CODE16, bits], capture_output=True, text=True,
                                   env=env, timeout=300))
        cached.append(len(list(tmp_path.rglob("*.nbc"))))
    for r in runs:
        assert r.returncode == 0 and r.stdout.strip() == "1", r.stderr
    assert runs[0].stderr.count("compiling kernels (first run after install") == 1, runs[0].stderr
    assert "compiling" not in runs[1].stderr, runs[1].stderr
    assert cached[1] > cached[0] > 0  # (the 16-bit run did compile: new entries beside the 8-bit ones)
