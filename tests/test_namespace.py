"""The distribution installs only the ``heapseg`` namespace (issue 12)."""

import subprocess
import sys


def _run(code, cwd):
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True)


def test_generic_top_level_names_are_not_installed(tmp_path):
    # run from a folder that is not the source tree, as a user's notebook would
    for name in ("model", "ptv", "imaging", "synthetic"):
        r = _run(f"import {name}", tmp_path)
        assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr, (name, r.stderr)


def test_subpackages_import_under_heapseg_beside_a_users_model_py(tmp_path):
    (tmp_path / "model.py").write_text("raise SystemExit('the user file ran')\n")
    code = ("import heapseg.model, heapseg.ptv, heapseg.imaging, heapseg.synthetic;"
            "import model; print(model.__file__)")
    r = _run(code, tmp_path)
    # the user's own model.py is what `import model` means; heapseg's is heapseg.model
    assert r.returncode != 0 and "the user file ran" in r.stderr


def test_python_dash_m_entry_points(tmp_path):
    for mod in ("heapseg.model", "heapseg.ptv", "heapseg.imaging", "heapseg.synthetic", "heapseg"):
        r = subprocess.run([sys.executable, "-m", mod, "--help"], cwd=tmp_path, capture_output=True, text=True)
        assert r.returncode == 0 and "usage:" in r.stdout, (mod, r.stderr)
