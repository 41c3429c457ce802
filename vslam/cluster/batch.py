"""Many sequences at once (`vslam batch`): one task per sequence on a local process pool or a
Ray cluster, one row per sequence in a summary table (CSV and JSON).

Each task runs `vslam.runs.run_sequence`, the code of `vslam run`. On a local pool the task
reads the sequence folder and writes its output folder directly. On Ray the nodes share no
folder: the driver packs the sequence into bytes (`vslam.cluster.archive`), the task unpacks
it into a temporary folder on its node, runs it and returns its output folder packed, and the
driver unpacks that into OUT/NAME/. Both travel through Ray's object store.

A sequence that is not a sequence folder, or that fails while running (an unreadable image,
no frame that starts a map, results that cannot be written), gives a failed row with the
reason and the other sequences go on; so does a task whose worker process dies (on a local
pool, after a second attempt in a fresh pool, as a dead worker breaks the whole pool). Any other
exception is a bug and ends the batch.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import tempfile
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

from vslam.cluster.archive import ArchiveError, pack_folder, unpack_folder
from vslam.config import ConfigError
from vslam.io import SequenceError, detect_layout
from vslam.io.atomic import atomic_write
from vslam.mapio import MapFormatError
from vslam.runs import OutputWriteError, RunOptions, clear_outputs, run_sequence

log = logging.getLogger(__name__)

#: The columns of summary.csv, and the keys of every row of summary.json.
COLUMNS = (
    "name",
    "sequence",
    "status",
    "error",
    "frames",
    "keyframes",
    "landmarks",
    "lost_frames",
    "fps",
    "wall_s",
    "ate_rmse_m",
    "rpe_trans_m",
    "rpe_rot_deg",
    "ran_on",
    "output",
)
SUMMARY_FILES = ("summary.csv", "summary.json")
#: Broken local pools a sequence may be caught in before it fails.
LOCAL_ATTEMPTS = 2
#: What a sequence's bad data raises while it is opened, run or written (not bugs).
BAD_DATA = (
    SequenceError,
    FileNotFoundError,
    NotADirectoryError,
    MapFormatError,
    ConfigError,
    OutputWriteError,
    ArchiveError,
)


class BatchError(ValueError):
    """The batch cannot start: no sequences, an unusable output folder or Ray settings."""


@dataclass(frozen=True)
class RaySettings:
    """Where and how the tasks run on Ray.

    address: the cluster's GCS "HOST:PORT", or "auto".
    node_ip: this machine's Ray node IP when Ray cannot tell it (`ray_adapter.connect`).
    num_cpus: CPUs each task declares (None: 2 with the parallel back end, which runs in a
        second process, else 1).
    memory_mb: memory each task declares, MiB.
    """

    address: str
    node_ip: str | None = None
    num_cpus: float | None = None
    memory_mb: float = 2048.0

    def cpus_for(self, options: RunOptions) -> float:
        """The CPUs a task with `options` declares."""
        if self.num_cpus is not None:
            return self.num_cpus
        return 2.0 if options.backend and not options.sync_backend else 1.0


@dataclass(frozen=True)
class SequenceTask:
    """One sequence of the batch: its output folder name (unique in the batch), its folder
    (absolute) and its output folder OUT/NAME."""

    name: str
    sequence: Path
    out: Path


@dataclass(frozen=True)
class Outcome:
    """One row of the summary table (see COLUMNS). Figures are None for a failed sequence,
    ATE and RPE (m, m per frame, degrees per frame) also without ground truth."""

    name: str
    sequence: str
    status: Literal["succeeded", "failed"]
    error: str | None = None
    frames: int | None = None
    keyframes: int | None = None
    landmarks: int | None = None
    lost_frames: int | None = None
    fps: float | None = None
    wall_s: float | None = None
    ate_rmse_m: float | None = None
    rpe_trans_m: float | None = None
    rpe_rot_deg: float | None = None
    ran_on: str | None = None
    output: str | None = None

    @property
    def ok(self) -> bool:
        return self.status == "succeeded"

    def row(self) -> dict[str, Any]:
        """The row as a dict keyed by COLUMNS."""
        return asdict(self)


@dataclass(frozen=True)
class TaskResult:
    """What a task returns: the summary dict or the error, where and how long it ran, and
    (on Ray) its output folder packed."""

    summary: dict[str, Any] | None
    error: str | None
    ran_on: str
    wall_s: float
    archive: bytes | None = field(default=None, repr=False)


# ----------------------------------------------------------------------------- planning
def plan(sequences: Sequence[Path], out: Path) -> list[SequenceTask]:
    """One task per sequence, output folders named after the sequence folders; a name taken
    already (by another sequence, a summary file or a file in OUT) gets "-2", "-3", ...

    Raises:
        BatchError: no sequences.
    """
    if not sequences:
        raise BatchError("give at least one sequence folder")
    taken = set(SUMMARY_FILES)
    tasks = []
    for sequence in sequences:
        path = Path(sequence).expanduser()
        base = path.resolve().name or "sequence"
        name, k = base, 1
        while name in taken or (out / name).is_file():
            k += 1
            name = f"{base}-{k}"
        taken.add(name)
        tasks.append(SequenceTask(name, path.absolute(), out / name))
    return tasks


def prepare_out(out: Path) -> None:
    """Create OUT and remove an earlier batch's summary, so that a batch that stops half way
    leaves no table of another batch behind.

    Raises:
        BatchError: OUT is a file or cannot be created.
    """
    if out.exists() and not out.is_dir():
        raise BatchError(f"--out {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name in SUMMARY_FILES:
            (out / name).unlink(missing_ok=True)
    except OSError as exc:
        raise BatchError(f"cannot use --out {out}: {exc}") from None


# ----------------------------------------------------------------------------- tasks
def _attempt(
    sequence: Path, out: Path, options: RunOptions, label: str
) -> tuple[dict | None, str | None]:
    """(summary, None) when the run succeeded, else (None, why); a run that stopped before
    its end is a failure and leaves no results."""
    try:
        summary = run_sequence(sequence, out, options, label=label)
    except BAD_DATA as exc:
        return None, str(exc)
    if summary.get("complete") is not True:
        clear_outputs(out)
        return None, "the run stopped before the end of the sequence (no results kept)"
    return summary, None


def run_local_task(task: SequenceTask, options: RunOptions) -> TaskResult:
    """Run `task` in this process (a pool worker), writing OUT/NAME directly."""
    start = time.monotonic()
    summary, error = _attempt(task.sequence, task.out, options, str(task.sequence.resolve()))
    return TaskResult(summary, error, f"local pid {os.getpid()}", time.monotonic() - start)


def run_sequence_task(name: str, data: bytes, label: str, options: RunOptions) -> TaskResult:
    """The Ray task: unpack the sequence `data` (`pack_folder`) into a temporary folder of
    this node, run it and return its output folder packed. Error messages name the driver's
    folder `label`, not the temporary copy."""
    from vslam.cluster.ray_adapter import task_location

    start = time.monotonic()
    ran_on = task_location()
    with tempfile.TemporaryDirectory(prefix="vslam-batch-") as tmp:
        seq_dir, out = Path(tmp) / "seq" / name, Path(tmp) / "out"
        try:
            unpack_folder(data, seq_dir)
        except ArchiveError as exc:
            return TaskResult(None, f"{label}: {exc}", ran_on, time.monotonic() - start)
        summary, error = _attempt(seq_dir, out, options, label)
        archive = pack_folder(out) if summary is not None else None
    if error is not None:
        error = error.replace(str(seq_dir), label)
    return TaskResult(summary, error, ran_on, time.monotonic() - start, archive)


def _outcome(task: SequenceTask, result: TaskResult) -> Outcome:
    """The table row of a finished task."""
    base = Outcome(
        name=task.name,
        sequence=str(task.sequence),
        status="failed",
        error=result.error,
        wall_s=round(result.wall_s, 3),
        ran_on=result.ran_on,
    )
    summary = result.summary
    if summary is None:
        return base
    ev = summary.get("evaluation") or {}
    return replace(
        base,
        status="succeeded",
        frames=summary["frames"],
        keyframes=summary["keyframes"],
        landmarks=summary["landmarks"],
        lost_frames=len(summary["lost_frames"]),
        fps=summary["fps"],
        ate_rmse_m=ev["ate"]["rmse_m"] if ev else None,
        rpe_trans_m=ev["rpe_frames"]["trans_rmse_m"] if ev else None,
        rpe_rot_deg=ev["rpe_frames"]["rot_rmse_deg"] if ev else None,
        output=str(task.out),
    )


def _failed(task: SequenceTask, error: str, ran_on: str | None = None) -> Outcome:
    return Outcome(task.name, str(task.sequence), "failed", error=error, ran_on=ran_on)


# ----------------------------------------------------------------------------- running
def run_batch(
    sequences: Sequence[Path],
    out: Path,
    options: RunOptions,
    *,
    workers: int | None = None,
    ray: RaySettings | None = None,
    on_done: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Run every sequence into OUT/NAME/ and write OUT/summary.csv and OUT/summary.json.

    Args:
        workers: local pool size (default: min(sequences, CPUs)); ignored with `ray`.
        ray: run the tasks on this Ray cluster instead of a local pool.
        on_done: called with each row as its sequence finishes (a progress bar).
    Returns:
        The rows, in the order of `sequences`.
    Raises:
        BatchError: no sequences, or OUT or the Ray settings are unusable.
        RayUnavailable: Ray is not installed or the cluster cannot be reached.
    """
    tasks = plan(sequences, out)
    prepare_out(out)
    done: dict[str, Outcome] = {}

    def finish(outcome: Outcome) -> None:
        done[outcome.name] = outcome
        if on_done is not None:
            on_done(outcome)

    runnable = []
    for task in tasks:
        clear_outputs(task.out)  # a failed sequence never shows an earlier batch's results
        try:
            detect_layout(task.sequence)
        except SequenceError as exc:
            finish(_failed(task, str(exc)))
        else:
            runnable.append(task)
    if ray is None:
        _run_local(runnable, options, workers or min(len(tasks), os.cpu_count() or 1), finish)
    else:
        _run_ray(runnable, options, ray, finish)
    outcomes = [done[task.name] for task in tasks]
    write_summary(outcomes, out)
    return outcomes


def _run_local(
    tasks: list[SequenceTask], options: RunOptions, workers: int, finish: Callable[[Outcome], None]
) -> None:
    """Run `tasks` on a pool of `workers` spawned processes, one sequence per task.

    A worker process that dies breaks the whole pool, and every sequence not finished then
    (the one that died with it, and any running or queued beside it) goes to a fresh pool;
    a sequence caught in LOCAL_ATTEMPTS broken pools fails with the reason.
    """
    attempts = dict.fromkeys((task.name for task in tasks), 0)
    while tasks:
        broken: list[SequenceTask] = []
        pool = ProcessPoolExecutor(
            max_workers=max(1, min(workers, len(tasks))), mp_context=get_context("spawn")
        )
        try:
            futures = {pool.submit(run_local_task, task, options): task for task in tasks}
            for future in as_completed(futures):
                task = futures[future]
                try:
                    result = future.result()
                except BrokenProcessPool:
                    attempts[task.name] += 1
                    if attempts[task.name] < LOCAL_ATTEMPTS:
                        broken.append(task)
                        continue
                    clear_outputs(task.out)  # a worker killed while writing leaves a part
                    finish(
                        _failed(
                            task,
                            f"the local worker process died (killed or out of memory) in "
                            f"{LOCAL_ATTEMPTS} attempts",
                        )
                    )
                    continue
                finish(_outcome(task, result))
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        if broken:
            log.warning("a local worker process died; running %d sequence(s) again", len(broken))
        tasks = broken


def _run_ray(
    tasks: list[SequenceTask],
    options: RunOptions,
    settings: RaySettings,
    finish: Callable[[Outcome], None],
) -> None:
    """Run `tasks` as Ray tasks with declared resources, a few more in flight than the
    cluster has room for (so that the driver never holds every packed sequence at once)."""
    from vslam.cluster import ray_adapter

    cpus = settings.cpus_for(options)
    ray = ray_adapter.connect(settings.address, settings.node_ip)
    try:
        node_cpus, node_mb = ray_adapter.largest_node()
        if cpus > node_cpus or settings.memory_mb > node_mb:
            raise BatchError(
                f"no node of the Ray cluster has {cpus:g} CPU(s) and {settings.memory_mb:g} MiB "
                f"(the largest has {node_cpus:g} CPU(s) and {node_mb:.0f} MiB); lower "
                "--ray-cpus or --ray-memory-mb"
            )
        fn = ray_adapter.remote(run_sequence_task, num_cpus=cpus, memory_mb=settings.memory_mb)
        window = max(2, 2 * int(ray_adapter.cluster_cpus() // cpus))
        pending, inflight = deque(tasks), {}
        while pending or inflight:
            while pending and len(inflight) < window:
                task = pending.popleft()
                label = str(task.sequence.resolve())
                try:
                    data = pack_folder(task.sequence)
                except OSError as exc:
                    finish(_failed(task, f"cannot read {task.sequence}: {exc}"))
                    continue
                inflight[fn.remote(task.name, data, label, options)] = task
            if not inflight:
                break
            ready, _ = ray.wait(list(inflight), num_returns=1)
            task = inflight.pop(ready[0])
            finish(_ray_outcome(ray, ready[0], task))
    finally:
        ray_adapter.shutdown()


def _ray_outcome(ray: Any, ref: Any, task: SequenceTask) -> Outcome:
    """The row of a finished Ray task; its output folder is unpacked into OUT/NAME."""
    from vslam.cluster.ray_adapter import task_failure

    try:
        result: TaskResult = ray.get(ref)
    except Exception as exc:
        failure = task_failure(exc)
        if failure is None or failure.kind == "error":  # the task raised: a bug, not data
            raise
        return _failed(task, failure.message, "ray")
    if result.archive is not None:
        try:
            unpack_folder(result.archive, task.out)
        except (ArchiveError, OSError) as exc:
            clear_outputs(task.out)
            return _failed(task, f"cannot unpack the results into {task.out}: {exc}", result.ran_on)
    return _outcome(task, result)


# ----------------------------------------------------------------------------- the table
def write_summary(outcomes: Sequence[Outcome], out: Path) -> None:
    """OUT/summary.csv (COLUMNS, empty cells for None) and OUT/summary.json (counts and the
    same rows), each written atomically."""
    rows = [outcome.row() for outcome in outcomes]

    def write_csv(path: Path) -> None:
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(rows)

    failed = sum(1 for outcome in outcomes if not outcome.ok)
    document = {
        "sequences": len(rows),
        "succeeded": len(rows) - failed,
        "failed": failed,
        "columns": list(COLUMNS),
        "rows": rows,
    }
    atomic_write(out / "summary.csv", write_csv)
    atomic_write(
        out / "summary.json",
        lambda p: p.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n"),
    )


def format_table(outcomes: Sequence[Outcome]) -> str:
    """A short text table of the rows, then one line per failure with its error."""

    def num(value: float | int | None, fmt: str) -> str:
        return "-" if value is None else format(value, fmt)

    header = ("name", "status", "frames", "kf", "lost", "fps", "ATE m", "wall s", "ran on")
    lines = [header]
    for o in outcomes:
        lines.append(
            (
                o.name,
                o.status,
                num(o.frames, "d"),
                num(o.keyframes, "d"),
                num(o.lost_frames, "d"),
                num(o.fps, ".1f"),
                num(o.ate_rmse_m, ".4f"),
                num(o.wall_s, ".1f"),
                o.ran_on or "-",
            )
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    text = [
        "  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)).rstrip()
        for line in lines
    ]
    text += [f"{o.name}: {o.error}" for o in outcomes if not o.ok]
    return "\n".join(text)
