"""`vslam serve` with a damaged job store (issue 28 row 11): one line naming the file, exit 2,
and an emptied store never starts silently over job folders it no longer knows.

Real SQLite files made by `JobStore`, damaged on disk; `vslam serve` as a subprocess.
"""

from __future__ import annotations

import random
import subprocess
import sys
from pathlib import Path

import pytest

from server.db import JobStore, StoreError, check_store


def make_store(data: Path, jobs: int = 200) -> Path:
    """A real store of `jobs` queued jobs (several pages) and their folders."""
    path = data / "vslam.db"
    store = JobStore(path)
    for i in range(jobs):
        store.create(
            f"job{i:04d}",
            name="x" * 200,
            layout="folder",
            preset="synthetic",
            options={"note": "y" * 100},
            sequence_path="sequence",
            frames_total=10,
            input_bytes=1,
            input_files=1,
            ignored_files=0,
        )
        (data / "jobs" / f"job{i:04d}").mkdir(parents=True)
    store.close()
    for suffix in ("-wal", "-shm"):  # checkpointed on close; a clean file remains
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    return path


def serve(data: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vslam.cli", "serve", "--data-dir", str(data), "--port", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )


def _garbage_header(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[:100] = random.Random(1).randbytes(100)
    path.write_bytes(bytes(data))


def _truncated(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])


def _random_pages(path: Path) -> None:
    rng = random.Random(2)
    data = bytearray(path.read_bytes())
    page = 4096
    for n in range(1, len(data) // page):
        if n % 2:
            data[n * page : (n + 1) * page] = rng.randbytes(page)
    path.write_bytes(bytes(data))


def _folder(path: Path) -> None:
    path.unlink()
    path.mkdir()


def _empty(path: Path) -> None:
    path.write_bytes(b"")


DAMAGES = [_garbage_header, _truncated, _random_pages, _folder, _empty]


@pytest.mark.parametrize("damage", DAMAGES, ids=lambda f: f.__name__)
def test_serve_with_a_damaged_store_says_so_in_one_line_and_exits_2(tmp_path: Path, damage) -> None:
    data = tmp_path / "data"
    path = make_store(data)
    damage(path)
    with pytest.raises(StoreError) as info:
        check_store(path, data / "jobs")
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    r = serve(data)
    assert r.returncode == 2, r.stderr[-3000:]
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and str(path) in lines[0], r.stderr[-3000:]
    assert len(list((data / "jobs").iterdir())) == 200  # no job folder was removed


def test_an_empty_store_without_job_folders_is_a_fresh_start(tmp_path: Path) -> None:
    data = tmp_path / "data"
    (data / "jobs").mkdir(parents=True)
    (data / "vslam.db").write_bytes(b"")
    check_store(data / "vslam.db", data / "jobs")  # no error
    check_store(make_store(tmp_path / "other", jobs=3), tmp_path / "other" / "jobs")
