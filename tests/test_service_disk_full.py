"""The service when its data disk fills (issue 28 rows 1 and 9): a real `vslam serve` whose
data folder is a small tmpfs, filled by a real file while a job runs.

Needs root (to mount the tmpfs); skipped otherwise, with the reason.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from disk_helpers import mounted_tmpfs
from service_helpers import (  # noqa: F401 (fixtures)
    ServiceProcess,
    get_job,
    long_zip_fixture,
    submit,
    submit_long,
    synthetic_dir_fixture,
    synthetic_zip_fixture,
    wait_for,
    wait_running,
    wait_state,
)

from server.db import TERMINAL

TOKEN = "disk-full-token-28"
TMPFS_MB = 40

pytestmark = pytest.mark.skipif(
    os.geteuid() != 0, reason="mounting the small tmpfs that fills needs root"
)


@pytest.fixture(scope="module")
def tmpfs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    with mounted_tmpfs(tmp_path_factory.mktemp("disk_full") / "mnt", TMPFS_MB) as mount:
        yield mount


@pytest.fixture(scope="module")
def server(tmpfs: Path) -> Iterator[ServiceProcess]:
    svc = ServiceProcess(
        tmpfs / "data", token=TOKEN, workers=1, log_path=tmpfs.parent / "server.log"
    ).start()
    yield svc
    svc.stop()


def fill(path: Path) -> int:
    """Write zeros to `path` until the disk is full; returns the bytes written."""
    chunk = bytes(1 << 20)
    written = 0
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        while True:
            try:
                written += os.write(fd, chunk)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
                break
        # The last bytes too: a full disk has no page left at all.
        for size in (4096, 512, 1):
            while True:
                try:
                    written += os.write(fd, bytes(size))
                except OSError:
                    break
    finally:
        os.close(fd)
    return written


def test_a_disk_that_fills_while_a_job_runs_fails_the_job_and_the_queue_goes_on(
    server: ServiceProcess, tmpfs: Path, long_zip: bytes, synthetic_zip: bytes
) -> None:
    with server.client(trust_env=False) as client:
        r = submit_long(client, long_zip, name="long.zip")
        assert r.status_code == 202, r.text
        running_id = r.json()["id"]
        r = submit(client, synthetic_zip, {"preset": "synthetic"}, name="next.zip")
        assert r.status_code == 202, r.text
        next_id = r.json()["id"]
        wait_running(client, running_id, timeout=180)
        filler = tmpfs / "filler.bin"
        fill(filler)
        try:
            # Row 9: an upload that meets the full disk is the server's 507, not a 400.
            r = submit(client, synthetic_zip, {"preset": "synthetic"}, name="late.zip")
            assert r.status_code == 507, r.text
            assert r.json()["code"] == "disk_full" and len(r.content) < 4096
            wait_for(
                lambda: get_job(client, running_id)["state"] in TERMINAL or _store_failing(client),
                180,
                "the running job to meet the full disk",
                interval=0.2,
            )
        finally:
            filler.unlink()
        job = wait_state(client, running_id, TERMINAL, timeout=180)
        assert job["state"] == "failed", job
        assert "disk full" in job["error"], job["error"]
        done = wait_state(client, next_id, TERMINAL, timeout=300)
        assert done["state"] == "succeeded", done
        health = client.get("/healthz").json()
        assert health["status"] == "ok" and health["job_store"] == "ok", health
    log = server.log()
    assert log.count("Traceback") == 0, log
    assert not list((tmpfs / "data" / "uploads").iterdir())


def _store_failing(client: httpx.Client) -> bool:
    return client.get("/healthz").json().get("job_store", "ok") != "ok"
