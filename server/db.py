"""SQLite job store (stdlib sqlite3, WAL, synchronous=FULL): the durable record of every job.

One connection per thread (API handlers run in a thread pool, the job dispatcher in its own
thread); writes are single statements or short `BEGIN IMMEDIATE` transactions, so WAL readers
never wait. Every state change a worker reports is conditional on the job still being in the
state and attempt the worker was given, so a late message from a worker that was written off
(server restart, cancel timeout) can never overwrite the record.

Schema 2 added `mode` ('slam' | 'sfm'), `fraction` and `stage` (SfM progress) and
`partial_results`; schema 3 added `owner` (the tenant of the API key that submitted the job).
An older store is migrated in place when it is opened (`ALTER TABLE ... ADD COLUMN`): existing
jobs become 'slam' jobs of the tenant 'admin' (the single shared token's), so after the upgrade
only admin keys see them.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SCHEMA_VERSION = 3

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED = (
    "queued",
    "running",
    "succeeded",
    "failed",
    "canceled",
)
STATES = (QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED)
TERMINAL = frozenset({SUCCEEDED, FAILED, CANCELED})

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id               TEXT PRIMARY KEY,
    state            TEXT NOT NULL,
    created_at       REAL NOT NULL,
    updated_at       REAL NOT NULL,
    started_at       REAL,
    finished_at      REAL,
    name             TEXT,
    layout           TEXT,
    preset           TEXT,
    options          TEXT NOT NULL DEFAULT '{}',
    sequence_path    TEXT,
    input_bytes      INTEGER,
    input_files      INTEGER,
    ignored_files    INTEGER,
    frames_total     INTEGER NOT NULL DEFAULT 0,
    frames_done      INTEGER NOT NULL DEFAULT 0,
    fps              REAL,
    keyframes        INTEGER,
    landmarks        INTEGER,
    lost_frames      INTEGER,
    error            TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    attempt          INTEGER NOT NULL DEFAULT 0,
    summary          TEXT,
    mode             TEXT NOT NULL DEFAULT 'slam',
    fraction         REAL,
    stage            TEXT,
    partial_results  INTEGER NOT NULL DEFAULT 0,
    owner            TEXT NOT NULL DEFAULT 'admin'
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, created_at);
CREATE INDEX IF NOT EXISTS jobs_by_created ON jobs (created_at);
"""

#: Columns added after schema 1, with their definitions (added to an older store on open).
_ADDED_COLUMNS: dict[str, str] = {
    "mode": "TEXT NOT NULL DEFAULT 'slam'",
    "fraction": "REAL",
    "stage": "TEXT",
    "partial_results": "INTEGER NOT NULL DEFAULT 0",
    "owner": "TEXT NOT NULL DEFAULT 'admin'",
}
#: Indexes on added columns (created after the columns are).
_ADDED_INDEXES = "CREATE INDEX IF NOT EXISTS jobs_by_owner ON jobs (owner, created_at);"

#: Columns a worker's progress report may set.
_PROGRESS_FIELDS = frozenset(
    {"frames_total", "frames_done", "fps", "keyframes", "landmarks", "lost_frames"}
    | {"fraction", "stage"}
)
#: ... and its final report.
_FINISH_FIELDS = _PROGRESS_FIELDS | {"partial_results"}


class StoreError(Exception):
    """The job store file cannot be used (corrupt, not a database, a folder, emptied while
    job folders exist); the message names the file, on one line."""


def check_store(path: Path, jobs_dir: Path) -> None:
    """Check the job store before the service opens it.

    Raises:
        StoreError: `path` is not a regular file, is not an SQLite database or fails SQLite's
            `quick_check`, or is missing or empty while `jobs_dir` holds job folders (starting
            with an empty store would remove them as folders without a record).
    """
    folders = sum(1 for p in jobs_dir.iterdir() if p.is_dir()) if jobs_dir.is_dir() else 0
    if path.exists() and not path.is_file():
        raise StoreError(f"{path}: the job store is not a file")
    if not path.exists() or path.stat().st_size == 0:
        if folders:
            state = "missing" if not path.exists() else "empty (0 bytes)"
            raise StoreError(
                f"{path}: the job store is {state} but {jobs_dir} holds {folders} job "
                "folder(s) whose records it held; restore it from a backup, or move the job "
                "folders away to start with an empty store"
            )
        return
    try:
        conn = sqlite3.connect(path, timeout=30.0)
        try:
            rows = conn.execute("PRAGMA quick_check").fetchall()
            conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise StoreError(f"{path}: not a usable job store ({exc})") from None
    problems = [str(r[0]) for r in rows if r and r[0] != "ok"]
    if problems:
        raise StoreError(
            f"{path}: the job store is corrupt ({len(problems)} problem(s), first: "
            f"{problems[0][:160]}); restore it from a backup"
        )


class QueueFull(Exception):
    """A job was not inserted: the queue is full, for the whole server (`tenant` False: its
    count is not told, it includes other tenants' jobs) or for the submitting tenant (`queued`
    of its jobs wait)."""

    def __init__(self, queued: int, tenant: bool = False) -> None:
        super().__init__(f"{queued} jobs are queued")
        self.queued = queued
        self.tenant = tenant


def _row(row: sqlite3.Row | None) -> dict[str, Any] | None:
    if row is None:
        return None
    job = dict(row)
    job["options"] = json.loads(job["options"] or "{}")
    job["summary"] = json.loads(job["summary"]) if job["summary"] else None
    job["cancel_requested"] = bool(job["cancel_requested"])
    job["partial_results"] = bool(job["partial_results"])
    return job


class JobStore:
    """The `jobs` table. Methods are thread-safe; every dict returned is a plain copy."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._all: list[sqlite3.Connection] = []
        self._all_lock = threading.Lock()
        try:
            self._open()
        except sqlite3.DatabaseError as exc:
            self.close()
            raise StoreError(f"{self.path}: not a usable job store ({exc})") from None

    def _open(self) -> None:
        conn = self._conn()
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise RuntimeError(
                f"{self.path}: job store schema {version} is newer than this server's "
                f"({SCHEMA_VERSION}); upgrade vslam"
            )
        conn.executescript(_SCHEMA)  # idempotent; executescript commits by itself
        self._migrate(conn)
        if version < SCHEMA_VERSION:
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    def _migrate(self, conn: sqlite3.Connection) -> None:
        """Add the columns a store created by an older server lacks (idempotent)."""
        have = {row["name"] for row in conn.execute("PRAGMA table_info(jobs)")}
        for name, definition in _ADDED_COLUMNS.items():
            if name in have:
                continue
            try:
                conn.execute(f"ALTER TABLE jobs ADD COLUMN {name} {definition}")
                log.info("%s: added the column jobs.%s", self.path, name)
            except sqlite3.OperationalError as exc:  # another process added it first
                if "duplicate column" not in str(exc).lower():
                    raise
        conn.executescript(_ADDED_INDEXES)

    # ------------------------------------------------------------------ connections
    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(
                self.path, timeout=30.0, isolation_level=None, check_same_thread=False
            )
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")  # a commit (a 202) survives a power cut
            conn.execute("PRAGMA busy_timeout=30000")
            self._local.conn = conn
            with self._all_lock:
                self._all.append(conn)
        return conn

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """A write transaction. When the body or the COMMIT fails (a full disk makes COMMIT
        fail), the transaction is rolled back if SQLite left it open, so the connection can
        write again once the cause is gone (it used to stay inside the failed transaction:
        every later BEGIN failed)."""
        conn = self._conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                with suppress(sqlite3.Error):
                    conn.execute("ROLLBACK")
            raise

    def close(self) -> None:
        """Close every connection opened by any thread (call once, at shutdown)."""
        with self._all_lock:
            conns, self._all = self._all, []
        for conn in conns:
            conn.close()
        self._local = threading.local()

    # ------------------------------------------------------------------ reads
    def get(self, job_id: str) -> dict[str, Any] | None:
        row = self._conn().execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return _row(row)

    def list_jobs(
        self,
        limit: int = 50,
        offset: int = 0,
        state: str | None = None,
        mode: str | None = None,
        owner: str | None = None,
    ) -> tuple[list[dict[str, Any]], int]:
        """(jobs newest first, total count), optionally only those in `state` / of `mode` /
        of tenant `owner`."""
        conds, args = [], []
        for column, value in (("state", state), ("mode", mode), ("owner", owner)):
            if value:
                conds.append(f"{column} = ?")
                args.append(value)
        where = f"WHERE {' AND '.join(conds)}" if conds else ""
        conn = self._conn()
        total = conn.execute(f"SELECT COUNT(*) FROM jobs {where}", args).fetchone()[0]
        rows = conn.execute(
            f"SELECT * FROM jobs {where} ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
            [*args, limit, offset],
        ).fetchall()
        return [_row(r) for r in rows], int(total)  # type: ignore[misc]

    def count(self, *states: str, owner: str | None = None) -> int:
        """Jobs in `states` (of tenant `owner` only, when given)."""
        marks = ",".join("?" * len(states))
        sql = f"SELECT COUNT(*) FROM jobs WHERE state IN ({marks})"
        args: list[Any] = list(states)
        if owner is not None:
            sql += " AND owner = ?"
            args.append(owner)
        return int(self._conn().execute(sql, args).fetchone()[0])

    # ------------------------------------------------------------------ writes
    def create(
        self,
        job_id: str,
        *,
        name: str,
        layout: str,
        preset: str,
        options: dict[str, Any],
        sequence_path: str,
        frames_total: int,
        input_bytes: int,
        input_files: int,
        ignored_files: int,
        mode: str = "slam",
        owner: str = "admin",
        max_queued: int | None = None,
        max_queued_owner: int | None = None,
    ) -> dict[str, Any]:
        """Insert a queued job. With `max_queued` (all tenants) and `max_queued_owner` (the
        job's tenant), the counts of queued jobs and the insert are one transaction
        (concurrent submissions cannot overshoot): `QueueFull` when that many are queued."""
        now = time.time()
        with self._tx() as conn:
            if max_queued_owner is not None:
                mine = conn.execute(
                    "SELECT COUNT(*) FROM jobs WHERE state = ? AND owner = ?", (QUEUED, owner)
                ).fetchone()[0]
                if mine >= max_queued_owner:
                    raise QueueFull(int(mine), tenant=True)
            if max_queued is not None:
                queued = conn.execute(
                    "SELECT COUNT(*) FROM jobs WHERE state = ?", (QUEUED,)
                ).fetchone()[0]
                if queued >= max_queued:
                    raise QueueFull(int(queued))
            conn.execute(
                "INSERT INTO jobs (id, state, created_at, updated_at, name, layout, preset, "
                "options, sequence_path, frames_total, input_bytes, input_files, ignored_files, "
                "mode, owner) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    job_id,
                    QUEUED,
                    now,
                    now,
                    name,
                    layout,
                    preset,
                    json.dumps(options),
                    sequence_path,
                    frames_total,
                    input_bytes,
                    input_files,
                    ignored_files,
                    mode,
                    owner,
                ),
            )
        job = self.get(job_id)
        assert job is not None
        return job

    def claim_next(self) -> dict[str, Any] | None:
        """Atomically move the oldest queued job to running (attempt + 1) and return it."""
        now = time.time()
        with self._tx() as conn:
            row = conn.execute(
                "SELECT id FROM jobs WHERE state = ? ORDER BY created_at, id LIMIT 1", (QUEUED,)
            ).fetchone()
            if row is None:
                return None
            conn.execute(
                "UPDATE jobs SET state = ?, started_at = ?, updated_at = ?, attempt = attempt + 1, "
                "frames_done = 0, fraction = NULL, stage = NULL, partial_results = 0, "
                "error = NULL WHERE id = ?",
                (RUNNING, now, now, row["id"]),
            )
        return self.get(row["id"])

    def requeue(self, job_id: str, attempt: int) -> bool:
        """Give a claimed job back (its worker could not take it)."""
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = ?, started_at = NULL, updated_at = ?, "
                "attempt = attempt - 1 WHERE id = ? AND state = ? AND attempt = ?",
                (QUEUED, time.time(), job_id, RUNNING, attempt),
            )
        return cur.rowcount == 1

    def update_progress(self, job_id: str, attempt: int, **fields: Any) -> bool:
        cols = {k: v for k, v in fields.items() if k in _PROGRESS_FIELDS}
        if not cols:
            return False
        sets = ", ".join(f"{k} = ?" for k in cols)
        with self._tx() as conn:
            cur = conn.execute(
                f"UPDATE jobs SET {sets}, updated_at = ? "
                "WHERE id = ? AND state = ? AND attempt = ?",
                [*cols.values(), time.time(), job_id, RUNNING, attempt],
            )
        return cur.rowcount == 1

    def finish(
        self,
        job_id: str,
        attempt: int,
        state: str,
        *,
        error: str | None = None,
        summary: dict[str, Any] | None = None,
        **fields: Any,
    ) -> bool:
        """running -> `state` (a terminal state) if the job is still at `attempt`."""
        assert state in TERMINAL, state
        cols = {k: v for k, v in fields.items() if k in _FINISH_FIELDS}
        cols["error"] = error
        cols["summary"] = json.dumps(summary) if summary is not None else None
        now = time.time()
        sets = ", ".join(f"{k} = ?" for k in cols)
        with self._tx() as conn:
            cur = conn.execute(
                f"UPDATE jobs SET {sets}, state = ?, finished_at = ?, updated_at = ? "
                "WHERE id = ? AND state = ? AND attempt = ?",
                [*cols.values(), state, now, now, job_id, RUNNING, attempt],
            )
        return cur.rowcount == 1

    def interrupt(self, job_id: str, attempt: int, reason: str, requeue: bool, max_attempts: int):
        """A running job lost its worker to a server stop: re-queue it (`requeue`, while it
        has had fewer than `max_attempts`) or fail it with `reason` (and, when it was re-queued
        before, the attempt count).

        Returns the new state, or None when the job was no longer running at `attempt`.
        """
        now = time.time()
        with self._tx() as conn:
            row = conn.execute(
                "SELECT attempt FROM jobs WHERE id = ? AND state = ? AND attempt = ?",
                (job_id, RUNNING, attempt),
            ).fetchone()
            if row is None:
                return None
            if requeue and row["attempt"] < max_attempts:
                conn.execute(
                    "UPDATE jobs SET state = ?, started_at = NULL, frames_done = 0, "
                    "fraction = NULL, stage = NULL, updated_at = ?, error = ? WHERE id = ?",
                    (QUEUED, now, f"re-queued: {reason}", job_id),
                )
                return QUEUED
            if requeue:
                reason = f"{reason} (attempt {row['attempt']} of {max_attempts})"
            conn.execute(
                "UPDATE jobs SET state = ?, finished_at = ?, updated_at = ?, error = ? "
                "WHERE id = ?",
                (FAILED, now, now, reason, job_id),
            )
            return FAILED

    def recover(self, reason: str, requeue: bool, max_attempts: int) -> dict[str, str]:
        """At start-up: every job left `running` is re-queued or failed. Returns {id: new state}."""
        rows = (
            self._conn()
            .execute("SELECT id, attempt FROM jobs WHERE state = ?", (RUNNING,))
            .fetchall()
        )
        out: dict[str, str] = {}
        for row in rows:
            new = self.interrupt(row["id"], row["attempt"], reason, requeue, max_attempts)
            if new:
                out[row["id"]] = new
        return out

    def fail_queued(self, job_id: str, reason: str) -> bool:
        now = time.time()
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = ?, error = ?, finished_at = ?, updated_at = ? "
                "WHERE id = ? AND state = ?",
                (FAILED, reason, now, now, job_id, QUEUED),
            )
        return cur.rowcount == 1

    def cancel_queued(self, job_id: str) -> bool:
        """queued -> canceled; False when the job is not queued (any more)."""
        now = time.time()
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = ?, cancel_requested = 1, finished_at = ?, updated_at = ? "
                "WHERE id = ? AND state = ?",
                (CANCELED, now, now, job_id, QUEUED),
            )
        return cur.rowcount == 1

    def request_cancel(self, job_id: str) -> bool:
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE jobs SET cancel_requested = 1, updated_at = ? WHERE id = ? AND state = ?",
                (time.time(), job_id, RUNNING),
            )
        return cur.rowcount == 1

    def delete(self, job_id: str) -> bool:
        with self._tx() as conn:
            cur = conn.execute("DELETE FROM jobs WHERE id = ?", (job_id,))
        return cur.rowcount == 1

    def ids(self, *states: str) -> list[str]:
        marks = ",".join("?" * len(states))
        rows = (
            self._conn()
            .execute(f"SELECT id FROM jobs WHERE state IN ({marks}) ORDER BY created_at", states)
            .fetchall()
        )
        return [r["id"] for r in rows]
