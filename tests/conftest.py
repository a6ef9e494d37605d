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


#: modules that take longest (their own long test or module fixtures), scheduled first so that
#: pytest-xdist's two workers finish together (longest first); the rest keep their order
LONGEST_FIRST = ("test_ptv_segregation_long.py", "test_doors.py", "test_ptv_hard_videos.py", "test_synthetic_dem.py",
                 "test_heapseg_pipeline.py", "test_ptv_pipeline.py", "test_batch.py", "test_ptv_segments.py",
                 "test_species_interval.py", "test_species_wiring.py", "test_ptv_segregation.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).name, len(rank)))
