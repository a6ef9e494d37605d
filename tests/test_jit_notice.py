"""The first run after an install (an empty kernel cache) says on stderr that it compiles;
a run with the kernels cached says nothing.  Fresh processes, the cache in a temp folder."""

import os
import subprocess
import sys

# one small kernel of ptv._peaks, called as the locating code calls it
CODE = ("import numpy as np; from heapseg.ptv import _peaks; "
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
