"""The first run after an install (an empty kernel cache) says on stderr that it compiles;
a run with the kernels cached says nothing.  Fresh processes, the cache in a temp folder."""

import os
import subprocess
import sys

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
