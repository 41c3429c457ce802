"""`vslam run` and `vslam export` on a disk that fills (issue 28 row 10): exit code 2 and
nothing partial left, every output being written to a temporary name and renamed.

Real runs of the sample sequence; the output goes to a small tmpfs (needs root to mount it;
skipped otherwise, with the reason).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from disk_helpers import mounted_tmpfs

SAMPLE = Path(__file__).resolve().parents[1] / "sample_sequences" / "synthetic_circle"

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vslam.cli", *args], capture_output=True, text=True, timeout=180
    )


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    with mounted_tmpfs(tmp_path / "mnt", 1) as mount:
        yield mount


def leave_free(mount: Path, free: int) -> None:
    """Fill `mount` with a file, then give back `free` bytes."""
    filler = mount / "filler.bin"
    with filler.open("wb", buffering=0) as fh:
        try:
            while True:
                fh.write(bytes(1 << 16))
        except OSError:
            pass
    os.truncate(filler, max(0, filler.stat().st_size - free))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("disk_full_run") / "run"
    r = cli("run", str(SAMPLE), "--out", str(out), "--max-frames", "12", "--no-progress")
    assert r.returncode == 0, r.stderr
    return out


def files_under(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())


def test_run_on_a_disk_that_fills_exits_2_and_leaves_no_output(tmpfs: Path) -> None:
    leave_free(tmpfs, 48 * 1024)  # the trajectories fit, map.npz (170 KB) does not
    out = tmpfs / "out"
    r = cli("run", str(SAMPLE), "--out", str(out), "--max-frames", "12", "--no-progress")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "No space left" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert files_under(out) == [], files_under(out)


@pytest.mark.parametrize(
    ("fmt", "free"),
    [("colmap", 32 * 1024), ("ply", 8 * 1024), ("tum", 4096)],  # tum: the first file fits
)
def test_export_on_a_disk_that_fills_exits_2_and_leaves_no_output(
    tmpfs: Path, run_dir: Path, fmt: str, free: int
) -> None:
    leave_free(tmpfs, free)
    out = tmpfs / "export"
    r = cli("export", str(run_dir), "--format", fmt, "--out", str(out))
    assert r.returncode == 2, (r.stdout, r.stderr[-2000:])
    assert "wrote" not in r.stdout and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert files_under(out) == [], files_under(out)
