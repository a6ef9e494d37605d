"""Shared pytest fixtures.

``shared_data`` points at the project's sibling ``../shared/data`` folder of
real camera files (present for developers and CI, absent on a user's
machine); tests that request it skip cleanly when it is missing.
"""

import sys
from concurrent.futures import ThreadPoolExecutor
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


@pytest.fixture(autouse=True)
def _no_dask_thread_left():
    """After a test that ran Dask, stop Dask's offload thread (a fresh executor starts its
    thread only when used): a process with a second thread spawns its locating workers
    instead of forking them (ptv.parallel.stream.choose_start_method), so every later
    tracking test in this worker would start fresh interpreters (~2 s of CPU each) and run
    the spawn path, not the fork path of a heap-ptv process."""
    yield
    utils = sys.modules.get("distributed.utils")
    ex = getattr(utils, "_offload_executor", None)
    if ex is not None and getattr(ex, "_threads", None):
        ex.shutdown(wait=True)
        utils._offload_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="Dask-Offload")


#: modules that take longest (their own long test or module fixtures), scheduled first so that
#: pytest-xdist's two workers finish together (longest first); the rest keep their order
LONGEST_FIRST = ("test_ptv_segregation_long.py", "test_doors.py", "test_ptv_hard_videos.py", "test_synthetic_dem.py",
                 "test_heapseg_pipeline.py", "test_ptv_pipeline.py", "test_batch.py", "test_ptv_segments.py",
                 "test_species_interval.py", "test_species_wiring.py", "test_ptv_segregation.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).name, len(rank)))
