"""Shared fixtures: the real-data folder, which skips (or fails under VSLAM_REQUIRE_DATA=1)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
#: The checkout's copy of the demo sample (`vslam.sample.sample_sequence()` renders the same
#: files on first use; the package ships none).
SAMPLE = REPO_ROOT / "sample_sequences" / "synthetic_circle"


def require_data(name: str) -> Path:
    """Path of `../shared/data/<name>`; skip when absent, fail when VSLAM_REQUIRE_DATA=1."""
    path = SHARED_DATA / name
    if path.exists():
        return path
    message = f"real data {path} is not present"
    if os.environ.get("VSLAM_REQUIRE_DATA") == "1":
        pytest.fail(f"{message} and VSLAM_REQUIRE_DATA=1")
    pytest.skip(message)


@pytest.fixture
def kitti_seq_a() -> Path:
    return require_data("kitti_seqA")


@pytest.fixture
def kitti00_gt() -> Path:
    return require_data("kitti00_gt")


@pytest.fixture
def kitti00_poses(kitti00_gt: Path) -> Path:
    """KITTI odometry 00's ground-truth poses file (what `kitti00_config` renders along)."""
    return kitti00_gt / "KITTI_00_gt.txt"


#: Test files that take the longest (about 30 s or more of a 2-core run each), longest first.
#: Under pytest-xdist (`--dist loadfile`, as `make test` runs) files are handed to the workers
#: in collection order, so these start first and the short files fill in around them instead
#: of one long file starting last and running alone.
LONG_FILES = (
    "test_slam.py",
    "test_service_ray.py",
    "test_service.py",
    "test_sfm.py",
    "test_service_loops.py",
    "test_backend.py",
    "test_batch.py",
    "test_sfm_gt.py",
    "test_cli.py",
    "test_places.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Collect LONG_FILES first (in that order), every other file after them as before."""
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps the rest
