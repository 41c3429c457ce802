"""Shared fixtures: the real-data folder, which skips (or fails under VSLAM_REQUIRE_DATA=1)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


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
