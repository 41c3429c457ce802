"""Tests of the service under faults and careless or hostile clients (issue 17): what reaches
the log, the queue limit under concurrent uploads, restarts and what is kept or removed, and
the errors a session stream answers. Each runs a real `vslam serve` on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from service_helpers import (
    CALIBRATION,
    ServiceProcess,
    child_pids,
    get_job,
    long_zip_fixture,  # noqa: F401 (fixtures)
    submit,
    submit_long,
    synthetic_dir_fixture,  # noqa: F401
    synthetic_zip_fixture,  # noqa: F401
    wait_for,
    wait_running,
    wait_state,
    ws_connect,
)
from websockets.exceptions import InvalidStatus

from server.db import TERMINAL, JobStore
from server.sessions import encode_frame

TOKEN = "faults-token-91c2e"


# ----------------------------------------------------------------------------- the log
def test_the_api_token_never_reaches_the_log(tmp_path: Path) -> None:
    """A token given as `?token=` (WebSocket handshakes, accepted or refused, and plain HTTP)
    is masked in every line the server and its workers log."""
    svc = ServiceProcess(tmp_path / "data", token=TOKEN, workers=1, log_level="info").start()
    try:
        with svc.client(trust_env=False) as client:
            r = client.post("/v1/sessions", json={"calibration": CALIBRATION})
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
        with ws_connect(f"{svc.ws_url}/v1/sessions/{sid}/stream?token={TOKEN}") as ws:
            assert json.loads(ws.recv(timeout=60))["type"] == "hello"
        with pytest.raises(InvalidStatus) as refused:
            ws_connect(f"{svc.ws_url}/v1/jobs/{'0' * 32}/events?token={TOKEN}")
        assert refused.value.response.status_code == 404
        with pytest.raises(InvalidStatus) as refused:
            ws_connect(f"{svc.ws_url}/v1/sessions/{sid}/stream?a=1&token=x{TOKEN}&b=2")
        assert refused.value.response.status_code == 401
        r = httpx.get(f"{svc.url}/v1/jobs?token={TOKEN}", trust_env=False, timeout=30)
        assert r.status_code == 200
    finally:
        svc.stop()
    text = svc.log_path.read_text(errors="replace")
    assert "WebSocket" in text and "token=***" in text, text[-3000:]
    assert TOKEN not in text, [line for line in text.splitlines() if TOKEN in line]


# ----------------------------------------------------------------------------- queue limit
def test_the_queue_limit_holds_under_concurrent_uploads(
    tmp_path: Path, synthetic_zip: bytes, long_zip: bytes
) -> None:
    """With VSLAM_MAX_QUEUED_JOBS=2 and the only worker busy, 8 parallel uploads queue 2 jobs;
    the others get 429 `queue_full` with a Retry-After."""
    env = {"VSLAM_MAX_QUEUED_JOBS": "2", "VSLAM_LIVE_VIEWER": "false"}
    svc = ServiceProcess(tmp_path / "data", token=TOKEN, workers=1, env=env).start()
    try:
        with svc.client(trust_env=False) as client:
            busy = submit_long(client, long_zip)
            assert busy.status_code == 202, busy.text
            wait_running(client, busy.json()["id"])

            def upload(k: int) -> httpx.Response:
                with svc.client(trust_env=False) as c:
                    return submit(c, synthetic_zip, name=f"s{k}.zip")

            with ThreadPoolExecutor(max_workers=8) as pool:
                answers = list(pool.map(upload, range(8)))
            accepted = [r for r in answers if r.status_code == 202]
            refused = [r for r in answers if r.status_code != 202]
            assert all(r.status_code == 429 for r in refused), [r.text for r in refused]
            assert all(r.json()["code"] == "queue_full" for r in refused)
            assert all(int(r.headers["retry-after"]) > 0 for r in refused)
            queued = client.get("/v1/jobs", params={"state": "queued"}).json()["total"]
            assert queued <= 2
            # Two fit in the queue, and one more only if the busy job ended meanwhile.
            ended = get_job(client, busy.json()["id"])["state"] != "running"
            assert 2 <= len(accepted) <= 2 + int(ended), [r.status_code for r in answers]
            listed = {j["id"] for j in client.get("/v1/jobs").json()["items"]}
            assert {r.json()["id"] for r in accepted} <= listed
    finally:
        svc.stop()
    assert not list((svc.data_dir / "uploads").iterdir())  # refused uploads leave nothing


# ----------------------------------------------------------------------------- what is kept
def _job_folder(svc: ServiceProcess, job_id: str) -> Path:
    return svc.data_dir / "jobs" / job_id


def test_a_job_out_of_attempts_fails_and_leaves_no_folder(tmp_path: Path, long_zip: bytes) -> None:
    """Interrupted jobs are re-queued until VSLAM_MAX_ATTEMPTS; then failed, with the reason
    and the count, and nothing of them stays on disk."""
    env = {"VSLAM_MAX_ATTEMPTS": "2", "VSLAM_LIVE_VIEWER": "false"}
    svc = ServiceProcess(tmp_path / "data", token=None, workers=1, env=env).start()
    try:
        with svc.client(trust_env=False) as client:
            job_id = submit_long(client, long_zip).json()["id"]
            wait_running(client, job_id)
        svc.kill()
        svc.start()
        with svc.client(trust_env=False) as client:
            job = wait_running(client, job_id)  # re-queued, running again
            assert job["attempt"] == 2
            assert (_job_folder(svc, job_id) / "sequence").is_dir()  # its inputs are kept
        svc.kill()
        svc.start()
        with svc.client(trust_env=False) as client:
            job = get_job(client, job_id)
            assert job["state"] == "failed" and job["attempt"] == 2, job
            assert job["error"] == "server restarted while the job was running (attempt 2 of 2)"
        assert not _job_folder(svc, job_id).exists()
    finally:
        svc.stop()


def test_canceled_and_failed_jobs_leave_no_folder(tmp_path: Path, long_zip: bytes) -> None:
    """A job canceled while queued loses its inputs at once; a canceled running job and one
    whose worker died leave nothing on disk either."""
    env = {"VSLAM_LIVE_VIEWER": "false", "VSLAM_KEEP_INPUTS": "false"}
    svc = ServiceProcess(tmp_path / "data", token=None, workers=1, env=env).start()
    try:
        with svc.client(trust_env=False) as client:
            running = submit_long(client, long_zip).json()["id"]
            queued = submit_long(client, long_zip).json()["id"]
            wait_running(client, running)
            assert client.post(f"/v1/jobs/{queued}/cancel").status_code == 200
            assert not _job_folder(svc, queued).exists()

            assert client.post(f"/v1/jobs/{running}/cancel").status_code == 202
            assert wait_state(client, running, {"canceled"}, timeout=60)
            wait_for(lambda: not _job_folder(svc, running).exists(), 60, "the folder to go")

            crashed = submit_long(client, long_zip).json()["id"]
            wait_running(client, crashed)
            for pid in child_pids(svc.proc.pid):
                os.kill(pid, signal.SIGKILL)
            job = wait_state(client, crashed, TERMINAL)
            assert job["state"] == "failed", job
            wait_for(lambda: not _job_folder(svc, crashed).exists(), 60, "the folder to go")
    finally:
        svc.stop()
    assert sorted(p.name for p in (svc.data_dir / "jobs").iterdir()) == []


def test_the_job_store_syncs_every_commit(tmp_path: Path) -> None:
    """synchronous=FULL on every connection: a job answered with 202 survives a power cut."""
    store = JobStore(tmp_path / "vslam.db")
    try:
        values = []
        for _ in range(2):  # one connection per thread
            thread = threading.Thread(
                target=lambda: values.append(
                    store._conn().execute("PRAGMA synchronous").fetchone()[0]
                )
            )
            thread.start()
            thread.join()
        assert values == [2, 2]  # 2 = FULL
    finally:
        store.close()


# ----------------------------------------------------------------------------- sessions
def _png(width: int, height: int, seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 256, (height, width), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def test_a_wrong_image_size_is_reported_with_the_clients_frame_id(tmp_path: Path) -> None:
    """The error for a pair of the wrong size names the client's `frame` id and both sizes."""
    svc = ServiceProcess(tmp_path / "data", token=TOKEN, workers=1).start()
    try:
        with svc.client(trust_env=False) as client:
            r = client.post("/v1/sessions", json={"calibration": CALIBRATION})
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
        with ws_connect(f"{svc.ws_url}/v1/sessions/{sid}/stream", token=TOKEN) as ws:
            assert json.loads(ws.recv(timeout=60))["type"] == "hello"
            small = _png(64, 48, seed=1)
            ws.send(encode_frame(0.0, small, small, frame=1234))
            reply = json.loads(ws.recv(timeout=60))
    finally:
        svc.stop()
    assert reply["type"] == "error" and reply["frame"] == 1234, reply
    assert reply["error"].startswith("frame 1234: "), reply
    assert "64x48" in reply["error"] and "320x240" in reply["error"], reply
