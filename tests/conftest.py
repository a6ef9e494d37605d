"""Shared pytest fixtures.

``shared_data`` points at the project's sibling ``../shared/data`` folder of
real camera files (present for developers and CI, absent on a user's
machine); tests that request it skip cleanly when it is missing.
"""

from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real camera files not available ({SHARED_DATA} absent)")
    return SHARED_DATA
