"""Tests of `vslam batch` (vslam.commands.batch, vslam.cluster.batch): many rendered sequences
on a real local process pool and on a real two-node local Ray cluster on loopback, real GTSAM.

The local runs go through typer's CliRunner in this process (the pool's workers are real
spawned processes); the Ray runs are `python -m vslam.cli batch` subprocesses, drivers of the
cluster with its token. Ray must be importable here: these tests fail, never skip, without it.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from ray_helpers import LocalRayCluster, ray_worker_pids
from service_helpers import (
    RENDER,
    child_pids,
    free_port,
    pid_alive,
    ping_pong_sequence,
    wait_for,
)
from typer.testing import CliRunner

from vslam.cli import app
from vslam.cluster.batch import COLUMNS
from vslam.io import read_tum
from vslam.outputs import OUTPUT_FILES
from vslam.synthetic.render import write_sequence

runner = CliRunner()
#: The rendered arcs the batches run: the service tests' render, shortened for speed.
BATCH_RENDER = RENDER.with_(num_frames=20)
#: Bad frame of the corrupt sequence: opens fine, fails mid-run.
BAD_IMAGE = Path("left") / "000012.png"


def invoke(*args: str | Path):
    """`vslam ARGS...` in-process; exceptions other than SystemExit propagate."""
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def cli(*args: str | Path, env: dict[str, str] | None = None, timeout: float = 240):
    """`python -m vslam.cli ARGS...` in a subprocess with `env` added to this environment."""
    return subprocess.run(
        [sys.executable, "-m", "vslam.cli", *(str(a) for a in args)],
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def poses(folder: Path) -> np.ndarray:
    return read_tum(folder / "trajectory_tum.txt").poses


def table(out: Path) -> tuple[list[dict], dict]:
    """(summary.csv rows, summary.json document) of a batch folder; same columns, same rows."""
    with (out / "summary.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == COLUMNS
        rows = list(reader)
    document = json.loads((out / "summary.json").read_text())
    assert document["columns"] == list(COLUMNS)
    assert [r["name"] for r in rows] == [r["name"] for r in document["rows"]]
    for row, full in zip(rows, document["rows"], strict=True):
        assert set(full) == set(COLUMNS)
        assert row["status"] == full["status"] and row["ran_on"] == (full["ran_on"] or "")
    return rows, document


@contextmanager
def long_and_short_batch(
    long: Path, short: Path, out: Path, *args: str | Path | int, env: dict | None = None
) -> Iterator[subprocess.Popen]:
    """`vslam batch LONG SHORT --out OUT --sync-backend ARGS` in a subprocess (output in
    OUT.log), yielded once the batch has SHORT's outcome (its "NAME: succeeded" line) while
    LONG still runs; waited for after the block, killed if it does not end.

    Not as soon as SHORT's summary.json is written: its worker still has to hand the outcome
    back, and a worker killed in between loses it (the sequence then runs again)."""
    cmd = [sys.executable, "-m", "vslam.cli", "batch", long, short, "--out", out, "--sync-backend"]
    with out.with_suffix(".log").open("w") as log:
        proc = subprocess.Popen(
            [str(c) for c in (*cmd, *args, "--no-progress")],
            env={**os.environ, **(env or {})},
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    try:
        log_path, done = out.with_suffix(".log"), f"{short.name}: succeeded"
        wait_for(lambda: done in log_path.read_text(), 120, "the short one's outcome")
        yield proc
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def long_failed_short_succeeded(proc: subprocess.Popen, out: Path) -> str:
    """Exit 1, the short sequence succeeded, the long one failed with no results; its error."""
    output = out.with_suffix(".log").read_text()
    assert proc.returncode == 1, output
    assert "Traceback" not in output
    by_name = {r["name"]: r for r in table(out)[1]["rows"]}
    assert [by_name[n]["status"] for n in ("long", "b")] == ["failed", "succeeded"]
    assert not any((out / "long" / name).exists() for name in OUTPUT_FILES)
    return by_name["long"]["error"]


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def seqs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two rendered 20-frame arcs ("a", "b", exact ground truth), a folder that is no sequence
    and a copy of "a" with a garbage image mid-sequence ("corrupt")."""
    root = tmp_path_factory.mktemp("batch")
    a = write_sequence(BATCH_RENDER, root / "a")
    b = write_sequence(BATCH_RENDER.with_(seed=7), root / "b")
    broken = root / "broken"
    broken.mkdir()
    (broken / "notes.txt").write_text("not a sequence\n")
    corrupt = shutil.copytree(a, root / "corrupt")
    (corrupt / BAD_IMAGE).write_bytes(b"this is not a png file\x00\xff" * 8)
    return {"a": a, "b": b, "broken": broken, "corrupt": corrupt}


@pytest.fixture(scope="module")
def long_seq(seqs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """400 frames ("a"'s back and forth, JPEG): a run of several seconds, to kill mid-way."""
    return ping_pong_sequence(seqs["a"], tmp_path_factory.mktemp("batch") / "long", 400)


@pytest.fixture(scope="module")
def local_batch(seqs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`vslam batch a b broken corrupt a --sync-backend` on a local pool of 2; its OUT."""
    out = tmp_path_factory.mktemp("batch") / "local"
    result = invoke(
        "batch",
        *(seqs[k] for k in ("a", "b", "broken", "corrupt", "a")),
        "--out",
        out,
        "--sync-backend",
        "--workers",
        2,
        "--no-progress",
    )
    assert result.exit_code == 1, result.output
    assert "2 of 5 sequences failed: broken, corrupt" in result.stderr
    assert "Traceback" not in result.output
    for name in ("a", "a-2", "b", "broken", "corrupt"):
        assert name in result.stdout  # the text table
    return out


@pytest.fixture(scope="module")
def cluster() -> LocalRayCluster:
    import ray  # noqa: F401  (the [ray] extra is installed wherever the tests run)

    with LocalRayCluster() as running:
        yield running


# ----------------------------------------------------------------------------- local pool
def test_local_batch_table_and_outputs(local_batch: Path, seqs: dict[str, Path]) -> None:
    rows, document = table(local_batch)
    assert [r["name"] for r in rows] == ["a", "b", "broken", "corrupt", "a-2"]
    assert (document["sequences"], document["succeeded"], document["failed"]) == (5, 3, 2)
    by_name = {r["name"]: r for r in document["rows"]}
    for name in ("a", "b", "a-2"):
        row = by_name[name]
        summary = json.loads((local_batch / name / "summary.json").read_text())
        assert row["status"] == "succeeded" and row["error"] is None
        assert row["output"] == str(local_batch / name)
        assert row["frames"] == summary["frames"] == BATCH_RENDER.num_frames
        assert row["keyframes"] == summary["keyframes"] >= 2
        assert row["landmarks"] == summary["landmarks"] > 100
        assert row["lost_frames"] == 0 and row["fps"] > 0 and row["wall_s"] > 0
        assert (
            row["ate_rmse_m"] == summary["evaluation"]["ate"]["rmse_m"] < 0.01 * BATCH_RENDER.radius
        )
        assert row["rpe_trans_m"] == summary["evaluation"]["rpe_frames"]["trans_rmse_m"]
        assert row["rpe_rot_deg"] == summary["evaluation"]["rpe_frames"]["rot_rmse_deg"]
        assert row["ran_on"].startswith("local pid ")
        assert int(row["ran_on"].split()[-1]) != os.getpid()  # a pool process, not this one
        assert summary["complete"] is True and summary["realtime"]["backend_mode"] == "sync"
        for file in OUTPUT_FILES:
            assert (local_batch / name / file).is_file(), (name, file)
    assert by_name["a"]["sequence"] == by_name["a-2"]["sequence"] == str(seqs["a"])
    np.testing.assert_array_equal(poses(local_batch / "a"), poses(local_batch / "a-2"))
    assert not np.array_equal(poses(local_batch / "a"), poses(local_batch / "b"))


def test_local_batch_failed_rows_say_why(local_batch: Path, seqs: dict[str, Path]) -> None:
    by_name = {r["name"]: r for r in table(local_batch)[1]["rows"]}
    broken, corrupt = by_name["broken"], by_name["corrupt"]
    assert broken["status"] == "failed" and "unrecognised sequence layout" in broken["error"]
    assert str(seqs["broken"]) in broken["error"]
    assert corrupt["status"] == "failed" and str(seqs["corrupt"] / BAD_IMAGE) in corrupt["error"]
    for row in (broken, corrupt):
        assert row["output"] is None and row["frames"] is None and row["ate_rmse_m"] is None
        assert not (local_batch / row["name"]).exists() or not any(
            (local_batch / row["name"]).iterdir()
        ), "a failed sequence left results"


def test_batch_sync_equals_vslam_run(
    local_batch: Path, seqs: dict[str, Path], tmp_path: Path
) -> None:
    """The batch runs the code of `vslam run`: with the sync back end, the same trajectory."""
    result = invoke("run", seqs["b"], "--out", tmp_path / "b", "--no-progress", "--sync-backend")
    assert result.exit_code == 0, result.output
    np.testing.assert_array_equal(poses(local_batch / "b"), poses(tmp_path / "b"))
    run_summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    batch_summary = json.loads((local_batch / "b" / "summary.json").read_text())
    assert batch_summary["sequence"] == run_summary["sequence"] == str(seqs["b"].resolve())


def test_batch_default_backend_and_rerun_into_the_same_out(
    seqs: dict[str, Path], tmp_path: Path
) -> None:
    """The default parallel back end runs inside pool workers; a second batch into the same
    OUT replaces the table, and a sequence that now fails keeps none of its old results."""
    out = tmp_path / "out"
    result = invoke("batch", seqs["a"], "--out", out, "--max-frames", 12, "--no-progress")
    assert result.exit_code == 0, result.output
    rows, _ = table(out)
    assert [(r["name"], r["status"], r["frames"]) for r in rows] == [("a", "succeeded", "12")]
    assert json.loads((out / "a" / "summary.json").read_text())["realtime"]["backend_mode"] == (
        "parallel"
    )
    shutil.copytree(seqs["corrupt"], tmp_path / "x" / "a")  # same name, now it fails
    result = invoke("batch", tmp_path / "x" / "a", "--out", out, "--no-progress")
    assert result.exit_code == 1, result.output
    rows, _ = table(out)
    assert [(r["name"], r["status"]) for r in rows] == [("a", "failed")]
    assert str(tmp_path / "x" / "a" / BAD_IMAGE) in rows[0]["error"]
    assert not any((out / "a" / name).exists() for name in OUTPUT_FILES)


def test_local_worker_killed(long_seq: Path, seqs: dict[str, Path], tmp_path: Path) -> None:
    """Killing the pool's workers breaks the pool: the unfinished sequence runs again in a
    fresh pool, and killed there too it fails with the reason; the finished one stays
    succeeded, exit 1."""
    out = tmp_path / "out"
    with long_and_short_batch(long_seq, seqs["b"], out, "--workers", 2) as proc:
        killed: set[int] = set()
        for attempt in (1, 2):
            workers = wait_for(
                lambda: [p for p in child_pids(proc.pid) if p not in killed],
                60,
                f"the pool's workers (attempt {attempt})",
            )
            for pid in workers:
                os.kill(pid, signal.SIGKILL)
            killed.update(workers)
            wait_for(
                lambda dead=tuple(workers): not any(pid_alive(p) for p in dead),
                30,
                "the workers to die",
            )
    error = long_failed_short_succeeded(proc, out)
    assert "local worker process died" in error and "2 attempts" in error


def test_batch_help() -> None:
    result = invoke("batch", "--help")
    assert result.exit_code == 0 and "Usage" in result.stdout
    for option in ("--out", "--workers", "--ray", "--ray-cpus", "--ray-memory-mb"):
        assert option in result.stdout


def test_batch_argument_errors(seqs: dict[str, Path], tmp_path: Path) -> None:
    """Exit 2 and a precise message, nothing written."""
    a_file = tmp_path / "file.txt"
    a_file.write_text("x\n")
    cases = [
        (("batch", "--out", tmp_path / "o1"), "give at least one sequence folder"),
        (("batch", seqs["a"], "--out", a_file), "exists and is not a folder"),
        (("batch", seqs["a"]), "--out DIR is required"),
        (("batch", seqs["a"], "--out", tmp_path / "o2", "--preset", "bogus"), "bogus"),
    ]
    for args, message in cases:
        result = invoke(*args)
        assert result.exit_code == 2, (args, result.output)
        assert "error:" in result.stderr and message in result.stderr, result.stderr
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_batch_without_ray_installed(seqs: dict[str, Path], tmp_path: Path) -> None:
    """Ray hidden from the interpreter (as on an install without the extra): exit 2, and the
    message says how to install it."""
    code = (
        "import sys; sys.modules['ray'] = None; from vslam.cli import main; "
        f"sys.argv = ['vslam', 'batch', {str(seqs['a'])!r}, '--out', {str(tmp_path / 'o')!r}, "
        "'--ray', 'auto', '--no-progress']; main()"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "pip install 'vslam[ray]'" in proc.stderr and "Traceback" not in proc.stderr


def test_batch_unreachable_ray_cluster(seqs: dict[str, Path], tmp_path: Path) -> None:
    address = f"127.0.0.2:{free_port()}"  # nothing listens there
    started = time.monotonic()
    result = invoke("batch", seqs["a"], "--out", tmp_path / "o", "--ray", address)
    assert result.exit_code == 2, result.output
    assert f"no Ray cluster answers at {address}" in result.stderr
    assert "Traceback" not in result.output
    assert time.monotonic() - started < 30


# ----------------------------------------------------------------------------- Ray
def test_ray_batch_matches_the_local_pool(
    cluster: LocalRayCluster, local_batch: Path, seqs: dict[str, Path], tmp_path: Path
) -> None:
    """Sequences and results travel through the object store; the sync back end gives the
    same trajectories as the local pool, and a corrupt image fails its row, named by the
    driver's path (not the task's temporary copy)."""
    out = tmp_path / "ray"
    proc = cli(
        "batch",
        *(seqs[k] for k in ("a", "b", "corrupt")),
        "--out",
        out,
        "--sync-backend",
        "--ray",
        cluster.address,
        "--ray-memory-mb",
        256,
        "--no-progress",
        env=cluster.env,
    )
    assert proc.returncode == 1, proc.stderr + cluster.log()
    assert "1 of 3 sequences failed: corrupt" in proc.stderr
    rows, document = table(out)
    by_name = {r["name"]: r for r in document["rows"]}
    for name in ("a", "b"):
        assert by_name[name]["status"] == "succeeded", by_name[name]
        assert by_name[name]["ran_on"].startswith("ray node "), by_name[name]
        np.testing.assert_array_equal(poses(out / name), poses(local_batch / name))
        summary = json.loads((out / name / "summary.json").read_text())
        assert summary["sequence"] == str(seqs[name].resolve())  # the driver's folder
        for file in OUTPUT_FILES:
            assert (out / name / file).is_file(), (name, file)
    corrupt = by_name["corrupt"]
    assert corrupt["status"] == "failed" and corrupt["ran_on"].startswith("ray node ")
    assert str(seqs["corrupt"] / BAD_IMAGE) in corrupt["error"]
    assert "vslam-batch-" not in corrupt["error"]


def test_ray_batch_worker_killed(
    cluster: LocalRayCluster, long_seq: Path, seqs: dict[str, Path], tmp_path: Path
) -> None:
    """The worker of one task is killed mid-run: its row fails with the reason, the other
    sequence succeeds, exit 1."""
    out = tmp_path / "ray"
    args = ("--ray", cluster.address, "--ray-memory-mb", 256)
    with long_and_short_batch(long_seq, seqs["b"], out, *args, env=cluster.env) as proc:
        (pid,) = wait_for(lambda: ray_worker_pids(), 30, "the long sequence's Ray worker")
        os.kill(pid, signal.SIGKILL)
    error = long_failed_short_succeeded(proc, out)
    assert "worker process running the job died" in error


def test_ray_batch_more_than_any_node_has(
    cluster: LocalRayCluster, seqs: dict[str, Path], tmp_path: Path
) -> None:
    """A task declaring more CPUs than any node has could never start: exit 2 at once."""
    out = tmp_path / "out"
    args = ("batch", seqs["a"], "--out", out, "--ray", cluster.address, "--ray-cpus", 4)
    proc = cli(*args, "--no-progress", env=cluster.env, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "no node of the Ray cluster has 4 CPU(s)" in proc.stderr
    assert "--ray-cpus" in proc.stderr and "Traceback" not in proc.stderr
    assert not (out / "a").exists() or not any((out / "a").iterdir())
