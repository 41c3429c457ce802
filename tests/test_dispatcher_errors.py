"""The job dispatcher when it fails on a job (issue 30): the job ends with the reason, and the
dispatcher goes on with the next instead of retrying forever.

A real `JobManager` with its real worker process and SQLite store; the failing records are
real rows the dispatcher cannot turn into a task (as a hand-edited or damaged store holds).
"""

from __future__ import annotations

from pathlib import Path

from service_helpers import wait_for

from server import db
from server.db import JobStore
from server.events import EventHub
from server.jobs import JobManager
from server.settings import Settings


def _bad_job(store: JobStore, job_id: str) -> None:
    store.create(
        job_id,
        name="bad.zip",
        layout="folder",
        preset="synthetic",
        options={},
        sequence_path="sequence",
        frames_total=1,
        input_bytes=1,
        input_files=1,
        ignored_files=0,
    )
    conn = store._conn()
    conn.execute("UPDATE jobs SET sequence_path = NULL WHERE id = ?", (job_id,))


def test_a_job_the_dispatcher_fails_on_ends_with_the_reason_and_the_next_goes_on(
    tmp_path: Path, caplog
) -> None:
    settings = Settings(data_dir=tmp_path / "data", workers=1, live_viewer=False)
    settings.jobs_dir.mkdir(parents=True)
    store = JobStore(settings.db_path)
    manager = JobManager(settings, store, EventHub())
    try:
        manager.start()
        for job_id in ("bad1", "bad2"):
            (settings.jobs_dir / job_id / "sequence").mkdir(parents=True)
            _bad_job(store, job_id)
            manager.wake()
        for job_id in ("bad1", "bad2"):
            job = wait_for(
                lambda j=job_id: (r := store.get(j))["state"] in db.TERMINAL and r,
                120,
                f"{job_id} to end",
            )
            assert job["state"] == "failed", job
            assert job["error"].startswith("internal error in the job dispatcher: TypeError")
        assert manager.broken is None and manager._thread.is_alive()
        assert "dispatcher step failed" not in caplog.text
    finally:
        manager.stop()
        store.close()
