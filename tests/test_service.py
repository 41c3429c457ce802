"""Tests of the vslam service (`server/`, `vslam serve`) against a real server.

Every test talks to a real `vslam serve` subprocess on 127.0.0.1 and a free port, over real HTTP
(httpx) and real WebSockets (websockets): no mocks, and waits are polls with deadlines. Most
tests use a small rendered sequence; the accuracy test uploads a zip of ../shared/data/kitti_seqA.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import signal
import socket
import stat
import struct
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import yaml
from conftest import require_data
from service_helpers import (
    LONG_FRAMES,
    RENDER,
    ServiceProcess,
    child_pids,
    get_job,
    long_zip_fixture,  # noqa: F401 (fixtures)
    pid_alive,
    submit,
    submit_long,
    synthetic_dir_fixture,  # noqa: F401
    synthetic_zip_fixture,  # noqa: F401
    wait_for,
    wait_running,
    wait_state,
    ws_connect,
    ws_messages,
    zip_folder,
    zip_members,
)
from typer.testing import CliRunner
from websockets.exceptions import InvalidStatus

from server.db import TERMINAL
from server.sessions import encode_frame
from server.settings import is_loopback
from vslam.eval import ate
from vslam.io import read_euroc, read_kitti, read_ply, read_tum
from vslam.outputs import OUTPUT_FILES

TOKEN = "test-token-7f3a"
KITTI_ATE_TOL_M = 0.30
# uvicorn re-raises SIGTERM after its graceful shutdown, so the exit status is -SIGTERM.
CLEAN_EXIT = (0, -signal.SIGTERM)
# Limits of the secured test server: small enough to test cheaply, big enough for kitti_seqA.
LIMITS = {
    "VSLAM_MAX_UPLOAD_MB": "40",
    "VSLAM_MAX_UNCOMPRESSED_MB": "100",
    "VSLAM_MAX_FILES": "1000",
    "VSLAM_MAX_SESSIONS": "2",
    "VSLAM_SESSION_QUEUE_SIZE": "1",
}


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    """The shared server: token required, two workers, small hostile-input limits."""
    root = tmp_path_factory.mktemp("server")
    svc = ServiceProcess(root / "data", token=TOKEN, workers=2, env=LIMITS).start()
    yield svc
    code = svc.stop()
    assert code in CLEAN_EXIT, f"graceful shutdown exited with {code}:\n{svc.log()}"


@pytest.fixture
def client(server: ServiceProcess) -> Iterator[httpx.Client]:
    with server.client(trust_env=False) as c:
        yield c


def assert_healthy(svc: ServiceProcess) -> None:
    r = httpx.get(f"{svc.url}/healthz", timeout=10, trust_env=False)
    assert r.status_code == 200 and r.json()["status"] == "ok"


def calibration(seq: Path) -> dict:
    cal = yaml.safe_load((seq / "calib.yaml").read_text())
    return {k: cal[k] for k in ("fx", "fy", "cx", "cy", "baseline", "width", "height")}


def stereo_pairs(seq: Path) -> list[tuple[float, bytes, bytes]]:
    times = [float(t) for t in (seq / "times.txt").read_text().split()]
    lefts = sorted((seq / "left").iterdir())
    rights = sorted((seq / "right").iterdir())
    return [
        (t, a.read_bytes(), b.read_bytes()) for t, a, b in zip(times, lefts, rights, strict=True)
    ]


def trajectory_ate(text: str, gt: np.ndarray, tmp: Path, fmt: str = "tum") -> float:
    path = tmp / f"traj.{fmt}"
    path.write_text(text)
    if fmt == "tum":
        poses = read_tum(path).poses
    elif fmt == "kitti":
        poses = read_kitti(path)
    else:
        poses = read_euroc(path).poses
    assert len(poses) == len(gt)
    return ate(poses, gt).rmse


# ----------------------------------------------------------------------------- auth
def test_only_healthz_and_docs_are_open(server: ServiceProcess) -> None:
    with httpx.Client(base_url=server.url, trust_env=False, timeout=30) as anon:
        assert anon.get("/healthz").status_code == 200
        for method, path in [
            ("GET", "/v1/jobs"),
            ("POST", "/v1/jobs"),
            ("GET", "/v1/jobs/0123456789abcdef0123456789abcdef"),
            ("POST", "/v1/sessions"),
            ("GET", "/v1/sessions"),
        ]:
            r = anon.request(method, path)
            assert r.status_code == 401, (method, path, r.text)
            assert r.headers["www-authenticate"] == "Bearer"
            assert r.json()["code"] == "unauthorized"
        bad = anon.get("/v1/jobs", headers={"Authorization": "Bearer wrong"})
        assert bad.status_code == 401
        assert anon.get("/v1/jobs", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        assert anon.get("/v1/jobs", params={"token": TOKEN}).status_code == 200
        # the API's documentation holds no data: open, its Authorize button takes the key
        docs = anon.get("/docs")
        assert docs.status_code == 200 and "swagger" in docs.text.lower()
        spec = anon.get("/openapi.json").json()
        for route in ("/v1/jobs", "/v1/jobs/{job_id}/results.zip", "/v1/sessions"):
            assert route in spec["paths"]
    # WebSockets: refused with HTTP 401 during the handshake without the token.
    for path in ("/v1/jobs/0123456789abcdef0123456789abcdef/events", "/v1/sessions/x/stream"):
        with pytest.raises(InvalidStatus) as info:
            ws_connect(server.ws_url + path)
        assert info.value.response.status_code == 401
        with pytest.raises(InvalidStatus) as info:
            ws_connect(server.ws_url + path, token="wrong")
        assert info.value.response.status_code == 401
        with pytest.raises(InvalidStatus) as info:  # right token: now it is the 404
            ws_connect(server.ws_url + path, token=TOKEN)
        assert info.value.response.status_code == 404


def test_serve_refuses_a_public_host_without_a_token(monkeypatch: pytest.MonkeyPatch) -> None:
    from vslam.cli import app

    monkeypatch.delenv("VSLAM_API_TOKEN", raising=False)
    result = CliRunner().invoke(app, ["serve", "--host", "0.0.0.0", "--port", "1"])
    assert result.exit_code == 2
    assert "refusing to listen on 0.0.0.0 without an API token" in result.stderr
    assert "--insecure" in result.stderr
    for host in ("127.0.0.1", "127.8.0.1", "localhost", "::1", "[::1]"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "::", "192.168.1.4", "example.com"):
        assert not is_loopback(host), host


def test_tokens_in_query_strings_are_masked_in_the_access_log() -> None:
    from server.logs import RedactTokens

    record = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5000", "GET", f"/v1/jobs/x/events?a=1&token={TOKEN}&b=2", "1.1", 101),
        None,
    )
    assert RedactTokens().filter(record)
    assert TOKEN not in record.getMessage()
    assert "?a=1&token=***&b=2" in record.getMessage()


# ----------------------------------------------------------------------------- KITTI job
@pytest.mark.data
@pytest.mark.slow
def test_kitti_job_events_results_and_accuracy(client: httpx.Client, server, tmp_path) -> None:
    kitti = require_data("kitti_seqA")
    data = zip_folder(kitti, top="kitti_seqA")  # inside a single top-level folder
    r = submit(client, data, {"preset": "kitti"}, name="kitti_seqA.zip")
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["state"] in ("queued", "running")
    assert job["layout"] == "kitti" and job["preset"] == "kitti"
    assert job["progress"]["frames_total"] == 51
    assert job["input"]["ignored_files"] == 1  # SOURCE.md is not extracted

    events: list[dict] = []
    with ws_connect(f"{server.ws_url}/v1/jobs/{job['id']}/events", token=TOKEN) as ws:
        events = list(ws_messages(ws))
    assert events[0]["type"] == "state"  # a (late) subscriber first gets the current state
    assert events[-1]["type"] == "state" and events[-1]["job"]["state"] == "succeeded"
    progress = [e["frames_done"] for e in events if e["type"] == "progress"]
    assert progress and progress == sorted(progress) and progress[-1] == 51
    poses = [e for e in events if e["type"] == "pose"]
    assert poses and all(np.asarray(p["world_from_cam"]).shape == (4, 4) for p in poses)
    assert all(len(p["tum"]) == 8 for p in poses)
    assert any(e["type"] == "map" for e in events)

    job = get_job(client, job["id"])
    assert job["state"] == "succeeded" and job["error"] is None
    assert job["progress"] == {"frames_done": 51, "frames_total": 51, "fraction": 1.0}
    assert job["keyframes"] > 2 and job["landmarks"] > 100 and job["fps"] > 0
    assert job["timing"]["run_s"] > 0

    gt = read_kitti(kitti / "poses.txt")
    base = f"/v1/jobs/{job['id']}"
    for fmt in ("tum", "kitti", "euroc"):
        r = client.get(f"{base}/trajectory", params={"format": fmt})
        assert r.status_code == 200, r.text
        err = trajectory_ate(r.text, gt, tmp_path, fmt)
        assert err <= KITTI_ATE_TOL_M, f"{fmt}: ATE {err:.3f} m"
    kf = client.get(f"{base}/trajectory", params={"keyframes": "true"})
    assert kf.status_code == 200 and len(kf.text.strip().splitlines()) - 1 == job["keyframes"]
    for fmt, media in (("kitti", "text/plain"), ("euroc", "text/csv")):
        r = client.get(f"{base}/trajectory", params={"keyframes": "true", "format": fmt})
        assert r.status_code == 200 and r.headers["content-type"].startswith(media), r.text
        rows = [line for line in r.text.splitlines() if line and not line.startswith("#")]
        assert len(rows) == job["keyframes"], fmt

    summary = client.get(f"{base}/summary").json()
    assert summary["frames"] == 51 and summary["complete"] is True
    assert summary["evaluation"]["ate"]["rmse_m"] <= KITTI_ATE_TOL_M
    assert summary["layout"] == "kitti" and summary["sequence"] == "kitti_seqA.zip"
    # A job runs the back end in its own process unless the options say sync_backend.
    assert summary["realtime"]["backend_mode"] == "parallel"
    assert summary["realtime"]["backend_updates"] >= 1

    ply = client.get(f"{base}/map.ply")
    assert ply.status_code == 200
    (tmp_path / "map.ply").write_bytes(ply.content)
    points, _ = read_ply(tmp_path / "map.ply")
    assert len(points) == job["landmarks"]

    zipped = client.get(f"{base}/results.zip")
    assert zipped.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(zipped.content)) as zf:
        names = set(zf.namelist())
        assert set(OUTPUT_FILES) | {"trajectory_euroc.csv"} <= names
        assert json.loads(zf.read("summary.json")) == summary

    # The finished job in the browser viewer: a viser server on loopback serving its page.
    viewer = client.get(f"{base}/viewer")
    assert viewer.status_code == 200, viewer.text
    url = viewer.json()["url"]
    assert url.startswith("http://127.0.0.1:") and viewer.json()["live"] is False
    page = httpx.get(url, timeout=30)
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert client.get(f"{base}/viewer").json()["url"] == url  # one viewer per job, reused

    # A subscriber arriving after the end gets the final state and a clean close.
    with ws_connect(f"{server.ws_url}{base}/events?token={TOKEN}") as ws:
        late = list(ws_messages(ws, timeout=30))
    assert [e["type"] for e in late] == ["state"] and late[0]["job"]["state"] == "succeeded"


# ----------------------------------------------------------------------------- concurrency
@pytest.mark.slow
def test_two_jobs_run_at_once_and_the_api_stays_responsive(
    client: httpx.Client, server: ServiceProcess, long_zip: bytes
) -> None:
    ids = [submit_long(client, long_zip, name=f"long{i}.zip").json()["id"] for i in range(2)]
    both = wait_for(
        lambda: all(get_job(client, i)["state"] == "running" for i in ids),
        120,
        "both jobs to run at the same time",
    )
    assert both
    # While two workers are busy, the API answers quickly (jobs do not run on the event loop).
    latencies = []
    while all(get_job(client, i)["state"] == "running" for i in ids) and len(latencies) < 20:
        t0 = time.perf_counter()
        assert_healthy(server)
        latencies.append(time.perf_counter() - t0)
    assert latencies and max(latencies) < 1.0, latencies
    for job_id in ids:
        job = wait_state(client, job_id, TERMINAL)
        assert job["state"] == "succeeded", job
        assert job["progress"]["frames_done"] == LONG_FRAMES
    runs = [get_job(client, i) for i in ids]
    # Their run intervals overlap.
    assert max(j["started_at"] for j in runs) < min(j["finished_at"] for j in runs)

    page = client.get("/v1/jobs", params={"limit": 1}).json()
    assert page["total"] >= 2 and len(page["items"]) == 1 and page["next_offset"] == 1
    second = client.get("/v1/jobs", params={"limit": 1, "offset": 1}).json()
    assert second["items"][0]["id"] != page["items"][0]["id"]
    succeeded = client.get("/v1/jobs", params={"state": "succeeded", "limit": 500}).json()
    assert set(ids) <= {j["id"] for j in succeeded["items"]}
    assert client.get("/v1/jobs", params={"state": "bogus"}).status_code == 422


@pytest.mark.slow
def test_cancel_queued_and_running_jobs_and_delete(
    client: httpx.Client, server: ServiceProcess, long_zip: bytes
) -> None:
    a, b, c = (submit_long(client, long_zip, name=f"c{i}.zip").json()["id"] for i in range(3))
    wait_running(client, a)
    wait_running(client, b)
    assert get_job(client, c)["state"] == "queued"  # two workers, both busy

    r = client.post(f"/v1/jobs/{c}/cancel")  # queued: canceled at once
    assert r.status_code == 200 and r.json()["state"] == "canceled"

    r = client.post(f"/v1/jobs/{a}/cancel")  # running: stops after the current frame
    assert r.status_code in (200, 202), r.text
    job = wait_state(client, a, TERMINAL, timeout=90)
    assert job["state"] == "canceled" and job["cancel_requested"]
    assert 0 < job["progress"]["frames_done"] < LONG_FRAMES
    assert client.post(f"/v1/jobs/{a}/cancel").status_code == 200  # idempotent
    r = client.get(f"/v1/jobs/{a}/trajectory")
    assert r.status_code == 409 and r.json()["code"] == "no_results"

    # Deleting a running job stops it and removes its files.
    assert get_job(client, b)["state"] == "running"
    assert client.delete(f"/v1/jobs/{b}").status_code == 204
    assert client.get(f"/v1/jobs/{b}").status_code == 404
    assert not (server.data_dir / "jobs" / b).exists()
    assert client.delete(f"/v1/jobs/{b}").status_code == 404

    # The freed workers still run jobs; a finished job cannot be canceled.
    d = submit(client, long_zip[:], {"max_frames": 20}, name="short.zip").json()["id"]
    assert wait_state(client, d, TERMINAL)["state"] == "succeeded"
    r = client.post(f"/v1/jobs/{d}/cancel")
    assert r.status_code == 409 and r.json()["code"] == "already_finished"
    assert client.delete(f"/v1/jobs/{d}").status_code == 204
    assert client.get(f"/v1/jobs/{d}/results.zip").status_code == 404
    assert not (server.data_dir / "jobs" / d).exists()


@pytest.mark.slow
def test_a_crashed_worker_fails_its_job_and_is_replaced(
    client: httpx.Client, server: ServiceProcess, long_zip: bytes, synthetic_zip: bytes
) -> None:
    job_id = submit_long(client, long_zip, name="crash.zip").json()["id"]
    wait_running(client, job_id)
    workers = child_pids(server.proc.pid)
    assert len(workers) == 2
    for pid in workers:  # e.g. a segfault in native code, or the OOM killer
        os.kill(pid, signal.SIGKILL)
    job = wait_state(client, job_id, TERMINAL, timeout=90)
    assert job["state"] == "failed"
    assert job["error"] == "the worker process died (exit code -9)"
    wait_for(
        lambda: (
            set(child_pids(server.proc.pid)).isdisjoint(workers)
            and httpx.get(f"{server.url}/healthz", trust_env=False).json()["workers_alive"] == 2
        ),
        60,
        "the workers to be replaced",
    )
    again = submit(client, synthetic_zip, name="after-crash.zip").json()["id"]
    assert wait_state(client, again, TERMINAL)["state"] == "succeeded"


def _port_closed(url: str) -> bool:
    """Nothing accepts connections on `url`'s port any more."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(2.0)
        return s.connect_ex(("127.0.0.1", httpx.URL(url).port)) != 0


@pytest.mark.slow
def test_a_running_job_has_a_live_viewer(
    client: httpx.Client, server: ServiceProcess, long_zip: bytes
) -> None:
    """A running SLAM job's viewer is served live by its worker and closed when the job ends
    (succeeded or canceled); a succeeded job then gets the viewer of its results."""
    a, b, c = (submit_long(client, long_zip, name=f"live{i}.zip").json()["id"] for i in range(3))
    wait_running(client, a)
    wait_running(client, b)
    assert get_job(client, c)["state"] == "queued"  # two workers, both busy
    r = client.get(f"/v1/jobs/{c}/viewer")
    assert r.status_code == 409 and r.json()["code"] == "job_queued", r.text
    assert r.json()["detail"] == f"job {c} is queued; its viewer starts when it runs"
    assert client.post(f"/v1/jobs/{c}/cancel").status_code == 200

    live = {}
    for job_id in (a, b):
        r = client.get(f"/v1/jobs/{job_id}/viewer")
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["job_id"] == job_id and body["live"] is True
        assert body["url"].startswith("http://127.0.0.1:")
        live[job_id] = body["url"]
    assert live[a] != live[b]  # one viewer per worker
    page = httpx.get(live[a], timeout=30, trust_env=False)
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert client.get(f"/v1/jobs/{a}/viewer").json()["url"] == live[a]

    # A canceled job's live viewer closes with it, and it gets no result viewer.
    assert client.post(f"/v1/jobs/{b}/cancel").status_code in (200, 202)
    assert wait_state(client, b, TERMINAL, timeout=90)["state"] == "canceled"
    wait_for(lambda: _port_closed(live[b]), 60, "the canceled job's live viewer to close")
    r = client.get(f"/v1/jobs/{b}/viewer")
    assert r.status_code == 409 and r.json()["code"] == "no_results", r.text

    job = wait_state(client, a, TERMINAL)
    assert job["state"] == "succeeded", job
    wait_for(lambda: _port_closed(live[a]), 60, "the live viewer to close after the job")
    r = client.get(f"/v1/jobs/{a}/viewer")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["job_id"] == a and body["live"] is False
    assert body["url"].startswith("http://127.0.0.1:") and body["url"] != live[a]
    page = httpx.get(body["url"], timeout=30, trust_env=False)
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert_healthy(server)


@pytest.mark.slow
def test_the_live_viewer_can_be_turned_off(tmp_path: Path, long_zip: bytes) -> None:
    env = {"VSLAM_LIVE_VIEWER": "false"}
    svc = ServiceProcess(tmp_path / "data", token=None, workers=1, env=env).start()
    try:
        with svc.client(trust_env=False) as client:
            job_id = submit_long(client, long_zip, name="no-live.zip").json()["id"]
            wait_running(client, job_id)
            r = client.get(f"/v1/jobs/{job_id}/viewer")
            assert r.status_code == 409 and r.json()["code"] == "live_viewer_disabled", r.text
            assert "live viewer is disabled" in r.json()["detail"]
            assert wait_state(client, job_id, TERMINAL)["state"] == "succeeded"
            r = client.get(f"/v1/jobs/{job_id}/viewer")
            assert r.status_code == 200 and r.json()["live"] is False, r.text
    finally:
        assert svc.stop() in CLEAN_EXIT


# ----------------------------------------------------------------------------- restart
@pytest.mark.slow
def test_restart_mid_job(tmp_path: Path, long_zip: bytes, synthetic_zip: bytes) -> None:
    """Kill -9 the server while a job runs: after the restart the interrupted job runs again
    (attempt 2), the queued one runs too, and no orphan worker is left; a clean stop re-queues
    as well. With VSLAM_REQUEUE_INTERRUPTED=0 either fails the job with its reason. Also: auth
    off, clean stop."""
    svc = ServiceProcess(tmp_path / "data", token=None, workers=1).start()
    try:
        with svc.client(trust_env=False) as client:
            assert client.get("/v1/jobs").status_code == 200  # auth off: no token needed
            running = submit_long(client, long_zip, name="running.zip").json()["id"]
            queued = submit(client, synthetic_zip, name="queued.zip").json()["id"]
            wait_running(client, running)
            assert get_job(client, queued)["state"] == "queued"
        workers = child_pids(svc.proc.pid)
        assert workers
        svc.kill()
        wait_for(lambda: not any(pid_alive(p) for p in workers), 60, "orphan workers to exit")

        svc.start()
        with svc.client(trust_env=False) as client:
            job = wait_state(client, running, TERMINAL)
            assert job["state"] == "succeeded" and job["attempt"] == 2, job
            assert job["error"] is None
            done = wait_state(client, queued, TERMINAL)
            assert done["state"] == "succeeded" and done["attempt"] == 1, done
            assert client.get(f"/v1/jobs/{running}/trajectory").status_code == 200

            # A clean stop (SIGTERM) re-queues the running job too.
            again = submit_long(client, long_zip, name="again.zip").json()["id"]
            wait_running(client, again)
        assert svc.stop() in CLEAN_EXIT
        svc.start()
        with svc.client(trust_env=False) as client:
            job = wait_state(client, again, TERMINAL)
            assert job["state"] == "succeeded" and job["attempt"] == 2, job
            assert not list((svc.data_dir / "jobs" / again).glob(".work-*"))

            # Without re-queueing, an interrupted job fails with the reason of the stop.
            crashed = submit_long(client, long_zip, name="crashed.zip").json()["id"]
            wait_running(client, crashed)
        svc.extra_env["VSLAM_REQUEUE_INTERRUPTED"] = "0"
        svc.kill()
        svc.start()
        with svc.client(trust_env=False) as client:
            job = get_job(client, crashed)
            assert job["state"] == "failed"
            assert job["error"] == "server restarted while the job was running"
            stopped = submit_long(client, long_zip, name="stopped.zip").json()["id"]
            wait_running(client, stopped)
        assert svc.stop() in CLEAN_EXIT
        svc.start()
        with svc.client(trust_env=False) as client:
            job = get_job(client, stopped)
            assert job["state"] == "failed"
            assert job["error"] == "server stopped while the job was running"
        assert not (svc.data_dir / "jobs" / crashed).exists()
        assert not (svc.data_dir / "jobs" / stopped).exists()
    finally:
        svc.stop()


# ----------------------------------------------------------------------------- hostile input
def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _members(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


def _variant(folder: Path, drop=(), replace=None) -> bytes:
    members = _members(folder)
    for name in drop:
        del members[name]
    members.update(replace or {})
    return zip_members(members)


def _symlink_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("calib.yaml", "fx: 1\n")
        link = zipfile.ZipInfo("left/000000.png")
        link.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(link, "/etc/passwd")
    return buf.getvalue()


def _bomb_zip(mib: int) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("left/000000.png", "w", force_zip64=True) as f:
            block = bytes(1 << 20)
            for _ in range(mib):
                f.write(block)
    return buf.getvalue()


def _lying_zip() -> bytes:
    """A member whose headers declare 10 bytes but whose data inflates to 1 MiB."""
    data = bytearray(zip_members({"calib.yaml": bytes(1 << 20)}))
    for sig, offset in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
        at = data.index(sig)
        struct.pack_into("<I", data, at + offset, 10)
    return bytes(data)


def _bad_cases(seq: Path) -> dict[str, tuple[bytes, int, str, str]]:
    """name -> (zip bytes, HTTP status, error code, fragment of the message)."""
    grey = cv2.imread(str(seq / "right" / "000010.png"), cv2.IMREAD_GRAYSCALE)
    small = _png(cv2.resize(grey, (160, 120)))
    many = {f"left/{i:06d}.png": b"" for i in range(1001)}
    return {
        "not a zip": (b"PK definitely not a zip file", 400, "not_a_zip", "not a zip archive"),
        "empty zip": (zip_members({}), 400, "empty_archive", "empty"),
        "no sequence files": (
            zip_members({"notes.docx": b"x", "run.sh": b"rm -rf /"}),
            422,
            "no_sequence",
            "no image or calibration file",
        ),
        "unknown layout": (
            zip_members({"images/0001.png": _png(grey), "images/0002.png": _png(grey)}),
            422,
            "unknown_layout",
            "unrecognised sequence layout",
        ),
        "left/right count mismatch": (
            _variant(seq, drop=["right/000029.png"]),
            422,
            "invalid_sequence",
            "left/right image count mismatch: 30 in left/ vs 29 in right/",
        ),
        "image size mismatch": (
            _variant(seq, replace={"right/000010.png": small}),
            422,
            "invalid_sequence",
            "right/000010.png: image size 160x120 differs",
        ),
        "unreadable image": (
            _variant(seq, replace={"left/000005.png": b"\x89PNG\r\n\x1a\n garbage"}),
            422,
            "invalid_sequence",
            "left/000005.png: unreadable or corrupt image",
        ),
        "decompression bomb image": (
            _variant(seq, replace={"left/000003.png": _png(np.zeros((8000, 9000), np.uint8))}),
            422,
            "invalid_sequence",
            "left/000003.png: image of 9000x8000 px (72 megapixels) is over the decoding limit",
        ),
        "bad calibration": (
            _variant(
                seq,
                replace={
                    "calib.yaml": (seq / "calib.yaml")
                    .read_text()
                    .replace("fx: 225.0", "fx: -225.0")
                    .encode()
                },
            ),
            422,
            "invalid_sequence",
            "calib.yaml: fx = -225 px must be positive",
        ),
        "unparsable calibration": (
            _variant(seq, replace={"calib.yaml": b"fx: [unclosed"}),
            422,
            "invalid_sequence",
            "calib.yaml: cannot parse calibration YAML",
        ),
        "zip bomb (uncompressed size)": (
            _bomb_zip(101),
            413,
            "zip_bomb",
            "the limit is 100 MiB",
        ),
        "zip bomb (file count)": (
            zip_members(many),
            413,
            "too_many_files",
            "1001 members; the limit is 1000",
        ),
        "zip bomb (lying header)": (_lying_zip(), 400, "corrupt_archive", "calib.yaml"),
        "path traversal": (
            zip_members({"../evil.txt": b"owned", "calib.yaml": b"x"}),
            400,
            "unsafe_path",
            "'../evil.txt' points outside the archive",
        ),
        "nested path traversal": (
            zip_members({"seq/left/../../../evil.txt": b"owned"}),
            400,
            "unsafe_path",
            "points outside the archive",
        ),
        "absolute path": (
            zip_members({"/tmp/evil.txt": b"owned"}),
            400,
            "unsafe_path",
            "absolute member name '/tmp/evil.txt'",
        ),
        "windows path": (
            zip_members({"..\\evil.txt": b"owned"}),
            400,
            "unsafe_path",
            "unsafe member name",
        ),
        "symlink": (_symlink_zip(), 400, "symlink", "is a symbolic link"),
    }


@pytest.fixture(scope="module")
def bad_cases(synthetic_dir: Path) -> dict[str, tuple[bytes, int, str, str]]:
    return _bad_cases(synthetic_dir)


BAD_CASE_NAMES = [
    "not a zip",
    "empty zip",
    "no sequence files",
    "unknown layout",
    "left/right count mismatch",
    "image size mismatch",
    "unreadable image",
    "decompression bomb image",
    "bad calibration",
    "unparsable calibration",
    "zip bomb (uncompressed size)",
    "zip bomb (file count)",
    "zip bomb (lying header)",
    "path traversal",
    "nested path traversal",
    "absolute path",
    "windows path",
    "symlink",
]


@pytest.mark.parametrize("case", BAD_CASE_NAMES)
def test_bad_upload_is_refused_with_a_clear_4xx(
    case: str, bad_cases: dict, client: httpx.Client, server: ServiceProcess
) -> None:
    data, status, code, fragment = bad_cases[case]
    before = {j["id"] for j in client.get("/v1/jobs", params={"limit": 500}).json()["items"]}
    r = submit(client, data, name="bad.zip")
    assert r.status_code == status, r.text
    body = r.json()
    assert body["code"] == code, body
    assert fragment in body["detail"], body
    assert str(server.data_dir) not in body["detail"]  # no server paths in messages
    # Nothing queued, nothing left behind, nothing written outside the data folder.
    after = {j["id"] for j in client.get("/v1/jobs", params={"limit": 500}).json()["items"]}
    assert after == before
    assert list((server.data_dir / "uploads").iterdir()) == []
    for folder in (server.data_dir, server.data_dir.parent, Path("/tmp")):
        assert not (folder / "evil.txt").exists()
    assert_healthy(server)


def test_oversize_upload_is_cut_off(client: httpx.Client, server: ServiceProcess) -> None:
    blob = os.urandom(41 * 1024 * 1024)  # limit: 40 MiB
    r = submit(client, blob, name="big.zip")  # with a Content-Length
    assert r.status_code == 413 and r.json()["code"] == "upload_too_large", r.text
    assert "40 MiB" in r.json()["detail"]
    assert_healthy(server)

    boundary = "vslamtestboundary"

    def chunked():  # no Content-Length: the limit is enforced while the body streams in
        yield (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; '
            f'filename="big.zip"\r\nContent-Type: application/zip\r\n\r\n'
        ).encode()
        for i in range(0, len(blob), 1 << 20):
            yield blob[i : i + (1 << 20)]
        yield f"\r\n--{boundary}--\r\n".encode()

    r = client.post(
        "/v1/jobs",
        content=chunked(),
        headers={"content-type": f"multipart/form-data; boundary={boundary}"},
    )
    assert r.status_code == 413 and r.json()["code"] == "upload_too_large", r.text
    assert list((server.data_dir / "uploads").iterdir()) == []
    assert_healthy(server)


def test_malformed_requests(client: httpx.Client, server, synthetic_zip: bytes) -> None:
    r = client.post("/v1/jobs", json={"file": "nope"})
    assert r.status_code == 415 and r.json()["code"] == "not_multipart"
    r = client.post("/v1/jobs", files={"other": ("x.zip", synthetic_zip)})
    assert r.status_code == 400 and r.json()["code"] == "missing_file"
    r = submit(client, synthetic_zip, {"preset": "nope"})
    assert r.status_code == 422 and r.json()["code"] == "bad_options"
    assert "preset" in r.json()["detail"]
    r = client.post("/v1/jobs", files={"file": ("s.zip", synthetic_zip)}, data={"options": "{"})
    assert r.status_code == 422 and r.json()["code"] == "bad_options"
    r = submit(client, synthetic_zip, {"keyframes": {"max_gap": 0}})
    assert r.status_code == 422 and "max_gap" in r.json()["detail"]
    r = submit(client, synthetic_zip, {"surprise": 1})
    assert r.status_code == 422
    for path in ("/v1/jobs/../../etc/passwd", "/v1/jobs/not-an-id", "/v1/jobs/" + "0" * 32):
        assert client.get(path).status_code == 404, path
    assert client.get("/v1/sessions/nope").status_code == 404
    assert_healthy(server)


def test_job_options_are_applied(client: httpx.Client, synthetic_zip: bytes) -> None:
    r = submit(client, synthetic_zip, {"max_frames": 12, "backend": False, "preset": "default"})
    assert r.status_code == 202, r.text
    job = wait_state(client, r.json()["id"], TERMINAL)
    assert job["state"] == "succeeded", job
    assert job["progress"]["frames_total"] == 12 and job["preset"] == "default"
    assert job["options"] == {"max_frames": 12, "backend": False, "preset": "default"}
    summary = client.get(f"/v1/jobs/{job['id']}/summary").json()
    assert summary["frames"] == 12 and summary["backend"] is False
    options = {"max_frames": 12, "sync_backend": True, "preset": "default"}
    r = submit(client, synthetic_zip, options)
    assert r.status_code == 202, r.text
    job = wait_state(client, r.json()["id"], TERMINAL)
    assert job["state"] == "succeeded" and job["options"] == options, job
    summary = client.get(f"/v1/jobs/{job['id']}/summary").json()
    assert summary["realtime"]["backend_mode"] == "sync"
    assert summary["realtime"]["backend_updates"] == summary["keyframes"]


def test_map_file_records_the_config_the_job_ran_with(
    client: httpx.Client, synthetic_zip: bytes, tmp_path: Path
) -> None:
    options = {"max_frames": 12, "preset": "default", "keyframes": {"max_gap": 3}}
    r = submit(client, synthetic_zip, options)
    assert r.status_code == 202, r.text
    job = wait_state(client, r.json()["id"], TERMINAL)
    assert job["state"] == "succeeded", job
    zipped = client.get(f"/v1/jobs/{job['id']}/results.zip")
    with zipfile.ZipFile(io.BytesIO(zipped.content)) as zf:
        (tmp_path / "map.npz").write_bytes(zf.read("map.npz"))
    from vslam.mapio import load_map

    saved = load_map(tmp_path / "map.npz")
    assert saved.config is not None
    assert saved.config.frontend.kf_max_gap == 3  # the override, not the preset's value


# ----------------------------------------------------------------------------- live sessions
def _open_session(client: httpx.Client, seq: Path) -> dict:
    r = client.post("/v1/sessions", json={"calibration": calibration(seq), "preset": "synthetic"})
    assert r.status_code == 201, r.text
    return r.json()


def _next_reply(ws, timeout: float = 60.0) -> dict:
    """The next per-frame message (pose / dropped / error), skipping map and keyframe events."""
    while True:
        msg = json.loads(ws.recv(timeout=timeout))
        if msg["type"] in ("pose", "dropped", "error"):
            return msg


@pytest.mark.slow
def test_live_session_frame_by_frame(
    client: httpx.Client, server: ServiceProcess, synthetic_dir: Path, tmp_path: Path
) -> None:
    session = _open_session(client, synthetic_dir)
    sid = session["id"]
    assert session["state"] == "ready" and session["frames_received"] == 0
    pairs = stereo_pairs(synthetic_dir)
    replies = []
    map_events = 0
    with ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream", token=TOKEN) as ws:
        hello = json.loads(ws.recv(timeout=30))
        assert hello["type"] == "hello" and hello["width"] == 320 and hello["height"] == 240
        for i, (t, left, right) in enumerate(pairs):
            ws.send(encode_frame(t, left, right, frame=i))
            while True:
                msg = json.loads(ws.recv(timeout=60))
                if msg["type"] == "map":
                    map_events += 1
                    continue
                if msg["type"] in ("pose", "dropped", "error"):
                    break
            assert msg["type"] == "pose", msg
            assert msg["frame"] == i and msg["index"] == i and msg["timestamp"] == t
            replies.append(msg)
        ws.send(json.dumps({"type": "ping"}))
        assert _pong(ws)["type"] == "pong"
    assert len(replies) == len(pairs)  # one pose per frame
    assert all(r["status"] in ("initialized", "tracking") for r in replies)
    assert replies[0]["keyframe"] and sum(r["keyframe"] for r in replies) >= 3
    assert map_events >= 1
    for r in replies:
        T = np.asarray(r["world_from_cam"])
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        assert len(r["tum"]) == 8 and math.isclose(np.linalg.norm(r["tum"][4:]), 1, rel_tol=1e-6)
        assert r["latency_ms"] >= r["process_ms"] > 0

    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["frames_received"] == info["frames_processed"] == len(pairs)
    assert info["frames_dropped"] == 0 and info["last_status"] == "tracking"
    assert info["keyframes"] >= 3 and not info["streaming"]

    gt = read_tum(synthetic_dir / "groundtruth.txt").poses
    for fmt in ("tum", "kitti", "euroc"):
        r = client.get(f"/v1/sessions/{sid}/trajectory", params={"format": fmt})
        assert r.status_code == 200
        assert trajectory_ate(r.text, gt, tmp_path, fmt) < 0.01 * RENDER.radius
    ply = client.get(f"/v1/sessions/{sid}/map.ply")
    (tmp_path / "s.ply").write_bytes(ply.content)
    assert len(read_ply(tmp_path / "s.ply")[0]) > 100

    # The stream can be re-opened later; a frame that goes back in time is an error reply.
    with ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream?token={TOKEN}") as ws:
        json.loads(ws.recv(timeout=30))
        t, left, right = pairs[3]
        ws.send(encode_frame(t, left, right))
        msg = _next_reply(ws)
        assert msg["type"] == "error" and "not after the previous frame" in msg["error"]
        ws.send(encode_frame(99.0, b"not an image", right))
        msg = _next_reply(ws)
        assert msg["type"] == "error" and "left image is not a decodable" in msg["error"]
        ws.send(b"\x00\x00\x00\x05{}")
        msg = json.loads(ws.recv(timeout=30))
        assert msg["type"] == "error" and "header length" in msg["error"]

    assert client.delete(f"/v1/sessions/{sid}").status_code == 204
    assert client.get(f"/v1/sessions/{sid}").status_code == 404
    assert client.delete(f"/v1/sessions/{sid}").status_code == 404


@pytest.mark.slow
def test_a_crashed_session_fails_cleanly(
    client: httpx.Client, server: ServiceProcess, synthetic_dir: Path
) -> None:
    before = set(child_pids(server.proc.pid))
    sid = _open_session(client, synthetic_dir)["id"]
    (pid,) = set(child_pids(server.proc.pid)) - before
    pairs = stereo_pairs(synthetic_dir)
    with ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream", token=TOKEN) as ws:
        json.loads(ws.recv(timeout=30))
        ws.send(encode_frame(*pairs[0]))
        assert _next_reply(ws)["type"] == "pose"
        os.kill(pid, signal.SIGKILL)
        ws.send(encode_frame(*pairs[1]))
        messages = list(ws_messages(ws, timeout=60))  # until the server closes the stream
    assert messages[-1]["type"] == "error" and messages[-1]["fatal"], messages
    assert "exited" in messages[-1]["error"]
    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["state"] == "failed" and "exited" in info["error"]
    r = client.get(f"/v1/sessions/{sid}/trajectory")
    assert r.status_code == 409 and r.json()["code"] == "session_ended"
    assert client.delete(f"/v1/sessions/{sid}").status_code == 204
    assert_healthy(server)


def _pong(ws) -> dict:
    while True:
        msg = json.loads(ws.recv(timeout=30))
        if msg["type"] in ("pong", "error"):
            return msg


@pytest.mark.slow
def test_live_session_backpressure_drops_frames_with_a_counter(
    client: httpx.Client, server: ServiceProcess, synthetic_dir: Path
) -> None:
    bad = calibration(synthetic_dir) | {"fx": -1}
    r = client.post("/v1/sessions", json={"calibration": bad})
    assert r.status_code == 422
    session = _open_session(client, synthetic_dir)
    sid = session["id"]
    other = _open_session(client, synthetic_dir)
    r = client.post("/v1/sessions", json={"calibration": calibration(synthetic_dir)})
    assert r.status_code == 429 and r.json()["code"] == "too_many_sessions"  # limit: 2
    assert int(r.headers["retry-after"]) > 0
    assert client.delete(f"/v1/sessions/{other['id']}").status_code == 204

    pairs = stereo_pairs(synthetic_dir)
    with ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream?token={TOKEN}") as ws:
        json.loads(ws.recv(timeout=30))
        with pytest.raises(InvalidStatus) as info:  # one stream per session
            ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream", token=TOKEN)
        assert info.value.response.status_code == 409
        for i, (t, left, right) in enumerate(pairs):  # as fast as the socket takes them
            ws.send(encode_frame(t, left, right, frame=i))
        accounted: dict[int, dict] = {}
        while len(accounted) < len(pairs):
            msg = _next_reply(ws)
            assert msg["type"] in ("pose", "dropped"), msg
            assert msg["frame"] not in accounted
            accounted[msg["frame"]] = msg
    poses = [m for m in accounted.values() if m["type"] == "pose"]
    dropped = [m for m in accounted.values() if m["type"] == "dropped"]
    assert poses and dropped, (len(poses), len(dropped))
    assert sorted(m["dropped"] for m in dropped) == list(range(1, len(dropped) + 1))
    assert [m["index"] for m in sorted(poses, key=lambda m: m["frame"])] == list(range(len(poses)))
    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["frames_received"] == len(pairs)
    assert info["frames_dropped"] == len(dropped)
    assert info["frames_processed"] == len(poses)
    assert client.delete(f"/v1/sessions/{sid}").status_code == 204
    assert_healthy(server)


# ----------------------------------------------------------------------------- SfM jobs
SFM_OPTIONS = {"mode": "sfm", "max_image_size": 800, "matching": "sequential"}
SFM_IMAGES = 6  # lund_door's first 6 photos register completely at 800 px (~11 s on 2 cores)


def _lund_images(count: int) -> list[Path]:
    images = sorted((require_data("lund_door") / "images").glob("*.JPG"))
    assert len(images) >= count
    return images[:count]


def _sfm_zip(files: dict[str, bytes]) -> bytes:
    return zip_members(files)


def _job_events(server: ServiceProcess, job_id: str, timeout: float = 120.0) -> list[dict]:
    with ws_connect(f"{server.ws_url}/v1/jobs/{job_id}/events", token=TOKEN) as ws:
        return list(ws_messages(ws, timeout=timeout))


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip() and not line.startswith("#")]


@pytest.mark.data
@pytest.mark.slow
def test_sfm_job_registers_every_image(client: httpx.Client, server, tmp_path: Path) -> None:
    """6 door photos nested inside one top-level folder: a complete SfM job, every result."""
    images = _lund_images(SFM_IMAGES)
    data = _sfm_zip({f"lund_door/images/{p.name}": p.read_bytes() for p in images})
    t0 = time.monotonic()
    r = submit(client, data, SFM_OPTIONS, name="lund_door.zip")
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["mode"] == "sfm" and job["layout"] == "images" and job["preset"] is None
    assert job["options"] == SFM_OPTIONS
    assert job["progress"]["frames_total"] == SFM_IMAGES and job["results"] is None

    events = _job_events(server, job["id"])
    run_s = time.monotonic() - t0
    assert events[-1]["type"] == "state" and events[-1]["job"]["state"] == "succeeded", events[-1]
    progress = [e for e in events if e["type"] == "progress"]
    fractions = [e["fraction"] for e in progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert {"extract", "match", "map"} <= {e["stage"] for e in progress}
    assert all(e["frames_total"] == SFM_IMAGES for e in progress)
    logging.getLogger(__name__).info("SfM job of %d images: %.1f s", SFM_IMAGES, run_s)

    job = get_job(client, job["id"])
    assert job["state"] == "succeeded" and job["error"] is None and job["results"] == "complete"
    assert job["progress"] == {
        "frames_done": SFM_IMAGES,
        "frames_total": SFM_IMAGES,
        "fraction": 1.0,
    }
    assert job["stage"] == "done" and job["landmarks"] > 100
    base = f"/v1/jobs/{job['id']}"
    assert {"trajectory", "map", "summary", "results"} <= set(job["links"])

    summary = client.get(f"{base}/summary").json()
    assert summary["status"] == "complete" and summary["complete"] is True
    assert summary["registered_images"] == summary["total_images"] == SFM_IMAGES
    assert summary["unregistered_images"] == []
    assert summary["mean_reprojection_error_px"] < 2.0
    assert summary["images"] == [f"images/{p.name}" for p in images]
    assert summary["images_dir"] == "lund_door" and summary["sequence"] == "lund_door.zip"
    assert str(server.data_dir) not in json.dumps(summary)  # no server paths

    tum = client.get(f"{base}/trajectory", params={"format": "tum"})
    assert tum.status_code == 200, tum.text
    assert len(_lines(tum.text)) == summary["registered_images"]
    (tmp_path / "traj.txt").write_text(tum.text)
    assert len(read_tum(tmp_path / "traj.txt").poses) == SFM_IMAGES
    for fmt in ("kitti", "euroc"):
        r = client.get(f"{base}/trajectory", params={"format": fmt})
        assert r.status_code == 200, (fmt, r.text)
        assert len(_lines(r.text)) == SFM_IMAGES, fmt  # (EuRoC's header is a # comment)
    r = client.get(f"{base}/trajectory", params={"keyframes": "true"})
    assert r.status_code == 404 and "has no keyframes" in r.json()["detail"]

    ply = client.get(f"{base}/map.ply")
    assert ply.status_code == 200
    (tmp_path / "map.ply").write_bytes(ply.content)
    points, colors = read_ply(tmp_path / "map.ply")
    assert len(points) == summary["points3D"] == job["landmarks"] and colors is not None

    zipped = client.get(f"{base}/results.zip")
    assert zipped.status_code == 200 and zipped.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(zipped.content)) as zf:
        names = set(zf.namelist())
        assert {"trajectory_tum.txt", "trajectory_kitti.txt", "trajectory_euroc.csv"} <= names
        assert {"map.ply", "summary.json"} <= names
        assert {"sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin"} <= names
        assert json.loads(zf.read("summary.json")) == summary
        assert not [n for n in names if n.startswith(".") or "/." in n]

    viewer = client.get(f"{base}/viewer")
    assert viewer.status_code == 200, viewer.text
    page = httpx.get(viewer.json()["url"], timeout=30, trust_env=False)
    assert page.status_code == 200 and "<html" in page.text.lower()

    sfm_ids = {j["id"] for j in client.get("/v1/jobs", params={"mode": "sfm"}).json()["items"]}
    slam_ids = {j["id"] for j in client.get("/v1/jobs", params={"mode": "slam"}).json()["items"]}
    assert job["id"] in sfm_ids and job["id"] not in slam_ids


@pytest.mark.data
@pytest.mark.slow
def test_sfm_job_with_the_global_mapper(client: httpx.Client, server: ServiceProcess) -> None:
    """mapper "global" (GLOMAP) in a job: every image registered, the summary says so; progress
    reaches the end although GLOMAP reports none while it runs."""
    images = _lund_images(SFM_IMAGES)
    options = {
        **SFM_OPTIONS,
        "max_image_size": 640,
        "mapper": "global",
        "refine_principal_point": True,
    }
    r = submit(client, _sfm_zip({p.name: p.read_bytes() for p in images}), options)
    assert r.status_code == 202, r.text
    assert r.json()["options"] == options
    events = _job_events(server, r.json()["id"])
    assert events[-1]["job"]["state"] == "succeeded", events[-1]
    assert [e["fraction"] for e in events if e["type"] == "progress"][-1] == 1.0
    summary = client.get(f"/v1/jobs/{r.json()['id']}/summary").json()
    assert summary["registered_images"] == summary["total_images"] == SFM_IMAGES
    assert summary["mapper"] == "global" and summary["timings_s"]["map"] > 0
    assert summary["camera"]["mode"] == "single" and summary["camera"]["num_cameras"] == 1
    assert summary["camera"]["source"] == "estimated"
    assert summary["camera"]["refine_principal_point"] is True


@pytest.mark.data
def test_sfm_uploads_are_validated_before_queueing(
    client: httpx.Client, server: ServiceProcess
) -> None:
    """Too few images, a corrupt image, wrong options: 422 naming the file or the option."""
    first, second = (p.read_bytes() for p in _lund_images(2))
    corrupt = b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"garbage" * 100
    small = cv2.imencode(".jpg", cv2.resize(cv2.imdecode(np.frombuffer(second, np.uint8), 1),
                                             (648, 968)))[1].tobytes()  # fmt: skip
    cases = [
        (_sfm_zip({"only/DSC_0001.JPG": first}), SFM_OPTIONS, 422, "invalid_images",
         ["at least 2 images", "holds 1 (DSC_0001.JPG)"]),
        (_sfm_zip({"notes.txt": b"no images here"}), SFM_OPTIONS, 422, "invalid_images",
         ["at least 2 images", "holds 0"]),
        (_sfm_zip({"set/a.jpg": first, "set/b.jpg": second, "set/sub/broken.jpg": corrupt}),
         SFM_OPTIONS, 422, "invalid_images", ["set/sub/broken.jpg: unreadable or corrupt image"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}), {"mode": "sfm", "preset": "kitti"},
         422, "bad_options", ["preset only apply to mode 'slam'"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}), {"matching": "exhaustive"},
         422, "bad_options", ["matching only apply to mode 'sfm'"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}), {"mode": "sfm", "camera_model": "NOPE"},
         422, "bad_options", ["camera_model"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}), {"mode": "sfm", "max_image_size": 1},
         422, "bad_options", ["max_image_size"]),
        (_sfm_zip({"a.jpg": first, "../evil.txt": b"owned"}), SFM_OPTIONS, 400, "unsafe_path",
         ["points outside the archive"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}), {"mode": "sfm", "mapper": "magic"},
         422, "bad_options", ["mapper", "'incremental' or 'global'"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}), {"mapper": "global"},
         422, "bad_options", ["mapper only apply to mode 'sfm'"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}),
         {"mode": "sfm", "camera_params": [-1.0, 1000.0, 648.0, 968.0]},
         422, "bad_options", ["focal lengths must be > 0 px, got fx=-1"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}),
         {"mode": "sfm", "camera_params": [1000.0, 1000.0, 648.0]},
         422, "bad_options", ["camera params must be 4 numbers fx,fy,cx,cy, got 3"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}),
         {"mode": "sfm", "camera_params": [1000.0, 1000.0, 5000.0, 968.0]},
         422, "bad_options", ["principal point (5000, 968) lies outside the 1296x1936 image"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}),
         {"mode": "sfm", "camera_params": [1000.0, 1010.0, 648.0, 968.0],
          "camera_model": "SIMPLE_RADIAL"},
         422, "bad_options", ["SIMPLE_RADIAL has one focal length"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}), {"mode": "sfm", "intrinsics": "fixed"},
         422, "bad_options", ["intrinsics applies to known camera_params"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}),
         {"mode": "sfm", "camera_params": [1000.0, 1000.0, 648.0, 968.0],
          "refine_principal_point": True},
         422, "bad_options", ["refine_principal_point contradicts fixed known intrinsics"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": second}), {"refine_principal_point": True},
         422, "bad_options", ["refine_principal_point only apply to mode 'sfm'"]),
        (_sfm_zip({"a.jpg": first, "b.jpg": small}),
         {"mode": "sfm", "camera_params": [1000.0, 1000.0, 648.0, 968.0]}, 422, "bad_options",
         ["images come from 2 cameras (1 x 1296x1936 NIKON CORPORATION NIKON D60 29 mm; "
          "1 x 648x968)"]),
    ]  # fmt: skip
    before = {j["id"] for j in client.get("/v1/jobs", params={"limit": 500}).json()["items"]}
    for data, options, status, code, fragments in cases:
        r = submit(client, data, options, name="bad-sfm.zip")
        assert r.status_code == status, (options, r.text)
        body = r.json()
        assert body["code"] == code, body
        for fragment in fragments:
            assert fragment in body["detail"], body
        assert str(server.data_dir) not in body["detail"]
    after = {j["id"] for j in client.get("/v1/jobs", params={"limit": 500}).json()["items"]}
    assert after == before
    assert list((server.data_dir / "uploads").iterdir()) == []
    assert not (server.data_dir / "evil.txt").exists()
    assert_healthy(server)


def test_sfm_camera_models_match_pycolmap() -> None:
    from typing import get_args

    from server.options import CameraModel
    from vslam.sfm import CAMERA_MODELS

    assert set(get_args(CameraModel)) == set(CAMERA_MODELS)


@pytest.mark.data
@pytest.mark.slow
def test_sfm_job_of_identical_images_fails_with_its_summary(client: httpx.Client) -> None:
    """3 copies of one photo cannot be reconstructed: the job fails (never succeeds), with the
    reason; summary.json (complete=false) stays downloadable, no trajectory."""
    photo = _lund_images(1)[0].read_bytes()
    data = _sfm_zip({f"copy_{i}.jpg": photo for i in range(3)})
    r = submit(client, data, SFM_OPTIONS, name="copies.zip")
    assert r.status_code == 202, r.text
    job = wait_state(client, r.json()["id"], TERMINAL)
    assert job["state"] == "failed", job
    assert job["error"].startswith("SfM failed: pycolmap could not reconstruct any of the 3")
    assert job["results"] == "partial"
    assert job["progress"]["frames_done"] == 0 and job["progress"]["frames_total"] == 3
    assert "trajectory" not in job["links"] and "summary" in job["links"]
    base = f"/v1/jobs/{job['id']}"
    summary = client.get(f"{base}/summary").json()
    assert summary["complete"] is False and summary["status"] == "failed"
    assert summary["registered_images"] == 0 and summary["total_images"] == 3
    assert summary["unregistered_images"] == ["copy_0.jpg", "copy_1.jpg", "copy_2.jpg"]
    r = client.get(f"{base}/trajectory")
    assert r.status_code == 404 and "trajectory_tum.txt" in r.json()["detail"]
    assert client.get(f"{base}/viewer").status_code == 404
    zipped = client.get(f"{base}/results.zip")
    with zipfile.ZipFile(io.BytesIO(zipped.content)) as zf:
        assert zf.namelist() == ["summary.json"]


@pytest.mark.data
@pytest.mark.slow
def test_sfm_partial_model_fails_the_job_but_is_kept(
    client: httpx.Client, synthetic_dir: Path
) -> None:
    """4 door photos and one unrelated image: 4 of 5 register. The job is failed, its message
    names the unregistered image; the partial model is downloadable and marked incomplete."""
    members = {p.name: p.read_bytes() for p in _lund_images(4)}
    members["unrelated.png"] = (synthetic_dir / "left" / "000000.png").read_bytes()
    r = submit(client, _sfm_zip(members), SFM_OPTIONS, name="partial.zip")
    assert r.status_code == 202, r.text
    job = wait_state(client, r.json()["id"], TERMINAL)
    assert job["state"] == "failed", job
    assert job["error"].startswith(
        "SfM registered only 4 of 5 images (unregistered: unrelated.png)"
    ), job["error"]
    assert job["results"] == "partial"
    assert job["progress"] == {"frames_done": 4, "frames_total": 5, "fraction": 1.0}
    base = f"/v1/jobs/{job['id']}"
    summary = client.get(f"{base}/summary").json()
    assert summary["complete"] is False and summary["status"] == "incomplete"
    assert summary["registered_images"] == 4 and summary["unregistered_images"] == ["unrelated.png"]
    tum = client.get(f"{base}/trajectory")
    assert tum.status_code == 200 and len(_lines(tum.text)) == 4
    with zipfile.ZipFile(io.BytesIO(client.get(f"{base}/results.zip").content)) as zf:
        assert "sparse/0/images.bin" in zf.namelist()
        assert json.loads(zf.read("summary.json"))["complete"] is False


@pytest.mark.data
@pytest.mark.slow
def test_sfm_job_can_be_canceled(client: httpx.Client) -> None:
    images = _lund_images(SFM_IMAGES)
    data = _sfm_zip({p.name: p.read_bytes() for p in images})
    job_id = submit(client, data, {"mode": "sfm"}, name="cancel-sfm.zip").json()["id"]
    wait_for(
        lambda: (j := get_job(client, job_id))["state"] == "running" and j["stage"] and j,
        120,
        "the SfM job to report a stage",
    )
    r = client.post(f"/v1/jobs/{job_id}/cancel")
    assert r.status_code in (200, 202), r.text
    job = wait_state(client, job_id, TERMINAL, timeout=90)
    assert job["state"] == "canceled" and job["results"] is None, job
    assert client.get(f"/v1/jobs/{job_id}/summary").status_code == 409


def test_job_store_migrates_a_schema_1_database(tmp_path: Path) -> None:
    """A job store written before the `mode` column existed opens, and its jobs are SLAM jobs."""
    import sqlite3

    from server.db import SCHEMA_VERSION, JobStore

    path = tmp_path / "vslam.db"
    conn = sqlite3.connect(path)
    conn.executescript(
        """
        CREATE TABLE jobs (
            id TEXT PRIMARY KEY, state TEXT NOT NULL, created_at REAL NOT NULL,
            updated_at REAL NOT NULL, started_at REAL, finished_at REAL, name TEXT, layout TEXT,
            preset TEXT, options TEXT NOT NULL DEFAULT '{}', sequence_path TEXT,
            input_bytes INTEGER, input_files INTEGER, ignored_files INTEGER,
            frames_total INTEGER NOT NULL DEFAULT 0, frames_done INTEGER NOT NULL DEFAULT 0,
            fps REAL, keyframes INTEGER, landmarks INTEGER, lost_frames INTEGER, error TEXT,
            cancel_requested INTEGER NOT NULL DEFAULT 0, attempt INTEGER NOT NULL DEFAULT 0,
            summary TEXT
        );
        INSERT INTO jobs (id, state, created_at, updated_at, frames_total, frames_done)
            VALUES ('old', 'succeeded', 1.0, 2.0, 10, 10);
        PRAGMA user_version = 1;
        """
    )
    conn.close()
    for _ in range(2):  # the migration is idempotent
        store = JobStore(path)
        job = store.get("old")
        assert job is not None and job["mode"] == "slam" and job["partial_results"] is False
        assert store.list_jobs(mode="slam")[1] == 1 and store.list_jobs(mode="sfm")[1] == 0
        store.close()
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    conn.close()
