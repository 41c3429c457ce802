"""Every class of hostile input of issues 28 and the earlier rounds, replayed against one real
`vslam serve` on 127.0.0.1: zips, maps, YAML, PNGs, session frames, options with NaN and
Infinity, tenants crowding each other.

Each refusal is checked for its status, a body under 4 KB that names the field or the file,
nothing left on disk; the server's memory is checked to stay bounded over the whole module.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import struct
import subprocess
import sys
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from hostile_inputs import bomb_map, hostile_maps, yaml_bomb
from service_helpers import (  # noqa: F401 (fixtures)
    CALIBRATION,
    ServiceProcess,
    child_pids,
    long_zip_fixture,
    submit,
    synthetic_dir_fixture,
    synthetic_zip_fixture,
    wait_for,
    wait_running,
    ws_connect,
    zip_folder,
    zip_members,
)

from server.keys import hash_key
from server.sessions import encode_frame

KEYS = {"alice": "vsk_alice_hostile_28", "bob": "vsk_bob_hostile_28", "carol": "vsk_carol_h_28"}
SAMPLE = Path(__file__).resolve().parents[1] / "sample_sequences" / "synthetic_circle"
#: The server's peak memory may grow by this much over the whole module (the 256 MiB map bomb
#: alone, read, would exceed it).
MEMORY_BUDGET_MB = 150


def _rss_peak_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    root = tmp_path_factory.mktemp("hostile_server")
    env = {
        "VSLAM_API_KEYS": ",".join(f"{n}:{hash_key(k)}:user" for n, k in KEYS.items()),
        "VSLAM_MAX_SESSIONS": "2",
        "VSLAM_MAX_SESSIONS_PER_TENANT": "1",
        "VSLAM_MAX_QUEUED_JOBS_PER_TENANT": "1",
        "VSLAM_LIVE_VIEWER": "false",
        "VSLAM_MAX_UNCOMPRESSED_MB": "64",
        "VSLAM_SESSION_MAX_MEMORY_MB": "100",  # below any session's: the first frame hits it
    }
    svc = ServiceProcess(root / "data", workers=1, env=env).start()
    svc.peak_at_start = _rss_peak_mb(svc.proc.pid)  # type: ignore[attr-defined]
    yield svc
    grown = _rss_peak_mb(svc.proc.pid) - svc.peak_at_start  # type: ignore[attr-defined]
    svc.stop()
    assert grown < MEMORY_BUDGET_MB, f"the server's peak memory grew {grown:.0f} MB"


def client_of(server: ServiceProcess, tenant: str) -> httpx.Client:
    return httpx.Client(
        base_url=server.url,
        headers={"Authorization": f"Bearer {KEYS[tenant]}"},
        timeout=120,
        trust_env=False,
    )


@pytest.fixture
def client(server: ServiceProcess) -> Iterator[httpx.Client]:
    with client_of(server, "alice") as c:
        yield c


def refused(r: httpx.Response, status: int, code: str | None, *names: str) -> dict:
    """The refusal's body, after checking its status, code, size and that it names `names`."""
    assert r.status_code == status, r.text[:2000]
    assert len(r.content) < 4096, f"{len(r.content)}-byte body: {r.text[:300]}"
    body = r.json()
    if code is not None:
        assert body["code"] == code, body
    for name in names:
        assert name in body["detail"], body
    for internal in ("Traceback", "/tmp/", "/work/", "np.float64"):
        assert internal not in r.text, r.text
    return body


def nothing_left(server: ServiceProcess) -> None:
    """No upload staging folder and no job folder remain, and no job record was made."""
    data = server.data_dir
    assert not list((data / "uploads").iterdir())
    assert not list((data / "jobs").iterdir()) if (data / "jobs").is_dir() else True


# ---------------------------------------------------------------------------- zips
def _zip_raw(name: str, data: bytes, mode: int | None = None, flags: int = 0) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        info = zipfile.ZipInfo(name)
        if mode is not None:
            info.external_attr = mode << 16
        zf.writestr(info, data)
    raw = bytearray(buf.getvalue())
    if flags:
        struct.pack_into("<H", raw, 6, flags)
        at = raw.find(b"PK\x01\x02")
        struct.pack_into("<H", raw, at + 8, flags)
    return bytes(raw)


def _zip_bomb() -> bytes:
    """96 MiB of zeros deflated to about 100 KB: over the module's 64 MiB limit."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("left/000000.png", "w") as out:
            chunk = bytes(1 << 22)
            for _ in range(24):
                out.write(chunk)
    return buf.getvalue()


ZIPS = {
    "zip_slip": (_zip_raw("../evil.png", b"x"), 400, "unsafe_path", "../evil.png"),
    "absolute": (_zip_raw("/etc/evil.png", b"x"), 400, "unsafe_path", "/etc/evil.png"),
    "symlink": (_zip_raw("link.png", b"/etc/passwd", mode=0o120777), 400, "symlink", "link.png"),
    "encrypted": (_zip_raw("a.png", b"xx", flags=0x1), 400, "encrypted", "a.png"),
    "not_a_zip": (b"not a zip at all", 400, "not_a_zip", "zip"),
}


@pytest.mark.parametrize("name", sorted(ZIPS))
def test_hostile_zips(server: ServiceProcess, client: httpx.Client, name: str) -> None:
    data, status, code, named = ZIPS[name]
    refused(submit(client, data), status, code, named)
    nothing_left(server)


def test_a_zip_bomb_is_refused_from_its_directory(
    server: ServiceProcess, client: httpx.Client
) -> None:
    refused(submit(client, _zip_bomb()), 413, "zip_bomb", "uncompressed")
    nothing_left(server)


# ---------------------------------------------------------------------------- YAML, PNG
def test_a_yaml_alias_bomb_in_calib_yaml(
    server: ServiceProcess, client: httpx.Client, synthetic_dir: Path
) -> None:
    calib = (synthetic_dir / "calib.yaml").read_text().replace("fx:", "fx_was:")
    members = {p.relative_to(synthetic_dir).as_posix(): p.read_bytes() for p in
               sorted(synthetic_dir.rglob("*")) if p.is_file()}  # fmt: skip
    members["calib.yaml"] = (calib + yaml_bomb(8)).encode()
    body = refused(submit(client, zip_members(members)), 422, "invalid_sequence", "calib.yaml")
    assert "alias" in body["detail"]
    nothing_left(server)


def test_a_yaml_alias_bomb_in_euroc_sensor_yaml(
    server: ServiceProcess, client: httpx.Client
) -> None:
    bomb = ("%YAML:1.0\n" + yaml_bomb(8, key="intrinsics")).encode()
    members = {"mav0/cam0/sensor.yaml": bomb, "mav0/cam1/sensor.yaml": bomb}
    body = refused(submit(client, zip_members(members)), 422, None, "sensor.yaml")
    assert "alias" in body["detail"]
    nothing_left(server)


def _png_bomb(side: int = 60_000) -> bytes:
    """A grey PNG declaring `side` x `side` pixels (3.6 gigapixels) with a few rows of data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    rows = zlib.compress(bytes(side + 1) * 4)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", rows) + chunk(b"IEND", b"")


def test_a_png_bomb_in_a_sequence(
    server: ServiceProcess, client: httpx.Client, synthetic_dir: Path
) -> None:
    members = {p.relative_to(synthetic_dir).as_posix(): p.read_bytes() for p in
               sorted(synthetic_dir.rglob("*")) if p.is_file()}  # fmt: skip
    first = sorted(n for n in members if n.startswith("left/"))[0]
    members[first] = _png_bomb()
    refused(submit(client, zip_members(members)), 422, "invalid_sequence", first)
    nothing_left(server)


# ---------------------------------------------------------------------------- maps
@pytest.fixture(scope="module")
def real_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("hostile_map_run") / "run"
    r = subprocess.run(
        [sys.executable, "-m", "vslam.cli", "run", str(SAMPLE), "--out", str(out),
         "--max-frames", "12", "--no-progress"],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out / "map.npz"


@pytest.fixture(scope="module")
def sample_zip() -> bytes:
    return zip_folder(SAMPLE)


def submit_map(client: httpx.Client, sequence: bytes, map_bytes: bytes, name: str):
    files = {
        "file": ("s.zip", sequence, "application/zip"),
        "map": (name, map_bytes, "application/octet-stream"),
    }
    return client.post("/v1/jobs", files=files)


def test_hostile_maps(
    server: ServiceProcess,
    client: httpx.Client,
    real_map: Path,
    sample_zip: bytes,
    tmp_path: Path,
) -> None:
    variants = hostile_maps(real_map, tmp_path / "maps")
    variants["bomb"] = bomb_map(real_map, tmp_path / "maps" / "bomb.npz")
    for name, path in variants.items():
        r = submit_map(client, sample_zip, path.read_bytes(), f"{name}.npz")
        refused(r, 422, "invalid_map", f"{name}.npz")
        nothing_left(server)
    assert client.get("/v1/jobs").json()["total"] == 0


# ---------------------------------------------------------------------------- options
@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"keyframes": {"max_translation_m": float("inf")}}, "max_translation_m"),
        ({"keyframes": {"min_tracked_ratio": float("nan")}}, "min_tracked_ratio"),
        ({"mode": "sfm", "camera_params": [1e308, 1e308, 10, 10]}, "camera_params"),
        ({"mode": "sfm", "camera_params": [float("inf"), 1, 1, 1]}, "camera_params"),
    ],
)
def test_options_with_nan_infinity_or_absurd_values(
    server: ServiceProcess, client: httpx.Client, sample_zip: bytes, options: dict, field: str
) -> None:
    r = submit(client, sample_zip, options)  # json.dumps writes NaN / Infinity literals
    refused(r, 422, "bad_options", field)
    nothing_left(server)
    assert client.get("/v1/jobs").json()["total"] == 0


@pytest.mark.parametrize("value", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_a_session_calibration_with_nan_or_infinity(client: httpx.Client, value: str) -> None:
    text = json.dumps({"calibration": CALIBRATION}).replace("300.0", value, 1)
    r = client.post("/v1/sessions", content=text, headers={"Content-Type": "application/json"})
    body = refused(r, 422, "invalid_request", "fx")
    assert body["errors"][0]["loc"][-1] == "fx"


def test_a_huge_validation_input_is_not_echoed(client: httpx.Client) -> None:
    body = {"calibration": {**CALIBRATION, "fx": "x" * 100_000}}
    refused(client.post("/v1/sessions", json=body), 422, "invalid_request", "fx")


# ---------------------------------------------------------------------------- sessions
def _header_frame(header_text: str) -> bytes:
    raw = header_text.encode()
    return len(raw).to_bytes(4, "big") + raw + b"LR"


def test_hostile_session_frame_headers_get_an_error_and_the_stream_stays_up(
    server: ServiceProcess, client: httpx.Client
) -> None:
    r = client.post("/v1/sessions", json={"calibration": CALIBRATION})
    assert r.status_code == 201, r.text
    session_id = r.json()["id"]
    try:
        url = f"{server.ws_url}/v1/sessions/{session_id}/stream"
        with ws_connect(url, token=KEYS["alice"]) as ws:
            assert json.loads(ws.recv(timeout=60))["type"] == "hello"
            hostile = [
                '{"frame": ' + "9" * 5000 + ', "timestamp": 1, "left": 1, "right": 1}',
                '{"timestamp": 1' + "0" * 400 + ', "left": 1, "right": 1}',
                '{"frame": 99999999999999999999999, "timestamp": 1, "left": 1, "right": 1}',
                "[" * 20_000 + "]" * 20_000,
            ]
            for text in hostile:
                ws.send(_header_frame(text))
                reply = json.loads(ws.recv(timeout=60))
                assert reply["type"] == "error" and len(json.dumps(reply)) < 1000, reply
            ws.send("[" * 50_000 + "]" * 50_000)  # a text control message, as deep
            assert json.loads(ws.recv(timeout=60))["type"] == "error"
            ws.send(json.dumps({"type": "ping"}))
            assert json.loads(ws.recv(timeout=60))["type"] == "pong"
            ws.send(encode_frame(0.0, b"not a png", b"nor this"))
            reply = json.loads(ws.recv(timeout=60))
            assert reply["type"] == "error" and "left image" in reply["error"], reply
        assert "Traceback" not in server.log()
    finally:
        client.delete(f"/v1/sessions/{session_id}")


def _session_pid(server: ServiceProcess, before: set[int]) -> int:
    new = set(child_pids(server.proc.pid)) - before
    assert len(new) == 1, new
    return new.pop()


def test_a_session_over_its_memory_cap_takes_no_more_frames_but_keeps_its_map(
    server: ServiceProcess, client: httpx.Client, synthetic_dir: Path
) -> None:
    before = set(child_pids(server.proc.pid))
    r = client.post("/v1/sessions", json={"calibration": CALIBRATION})
    assert r.status_code == 201, r.text
    session_id = r.json()["id"]
    pid = _session_pid(server, before)
    lefts = sorted((synthetic_dir / "left").iterdir())
    rights = sorted((synthetic_dir / "right").iterdir())
    try:
        url = f"{server.ws_url}/v1/sessions/{session_id}/stream"
        with ws_connect(url, token=KEYS["alice"]) as ws:
            assert json.loads(ws.recv(timeout=60))["type"] == "hello"
            replies = []
            for i in range(3):
                ws.send(encode_frame(0.1 * i, lefts[i].read_bytes(), rights[i].read_bytes(), i))
                while (reply := json.loads(ws.recv(timeout=120)))["type"] not in (
                    "pose", "error", "dropped"
                ):  # fmt: skip
                    pass
                replies.append(reply)
        assert replies[0]["type"] == "pose", replies[0]
        assert all(r["type"] == "error" and r.get("limit") for r in replies[1:]), replies
        assert "VSLAM_SESSION_MAX_MEMORY_MB" in replies[1]["error"]
        info = client.get(f"/v1/sessions/{session_id}").json()
        assert info["limit_reached"] and info["frames_processed"] == 1, info
        r = client.get(f"/v1/sessions/{session_id}/trajectory")
        rows = [line for line in r.text.splitlines() if not line.startswith("#")]
        assert r.status_code == 200 and len(rows) == 1, r.text
        # A killed worker is reported with its exit code, never "exit code None".
        os.kill(pid, signal.SIGKILL)
        r = client.get(f"/v1/sessions/{session_id}/trajectory")
        refused(r, 409, "session_failed", "exit code -9")
    finally:
        client.delete(f"/v1/sessions/{session_id}")


# ---------------------------------------------------------------------------- tenants
def test_session_limits_per_tenant_tell_no_other_tenants_count(server: ServiceProcess) -> None:
    with (
        client_of(server, "bob") as bob,
        client_of(server, "alice") as alice,
        client_of(server, "carol") as carol,
    ):
        opened = []
        try:
            r = bob.post("/v1/sessions", json={"calibration": CALIBRATION})
            assert r.status_code == 201, r.text
            opened.append((bob, r.json()["id"]))
            r = bob.post("/v1/sessions", json={"calibration": CALIBRATION})
            body = refused(r, 429, "too_many_sessions", "your tenant has 1")
            r = alice.post("/v1/sessions", json={"calibration": CALIBRATION})
            assert r.status_code == 201, r.text  # bob's session does not lock alice out
            opened.append((alice, r.json()["id"]))
            r = carol.post("/v1/sessions", json={"calibration": CALIBRATION})
            body = refused(r, 429, "too_many_sessions")
            assert not any(ch.isdigit() for ch in body["detail"]), body  # no count of others
        finally:
            for who, session_id in opened:
                who.delete(f"/v1/sessions/{session_id}")


def test_the_queue_limit_is_per_tenant(
    server: ServiceProcess, sample_zip: bytes, long_zip: bytes
) -> None:
    with client_of(server, "bob") as bob, client_of(server, "carol") as carol:
        ids = []
        try:
            # The one worker runs bob's long job, his second queues, a third is one too many.
            for data in (long_zip, sample_zip):
                r = submit(bob, data, {"sync_backend": True})
                assert r.status_code == 202, r.text
                ids.append((bob, r.json()["id"]))
                if data is long_zip:  # running, no longer queued (a busy machine takes a while)
                    wait_running(bob, ids[0][1])
            r = submit(bob, sample_zip, {"sync_backend": True})
            refused(r, 429, "queue_full", "1 of your jobs")
            r = submit(carol, sample_zip, {"sync_backend": True})
            assert r.status_code == 202, r.text  # bob's queue does not lock carol out
            ids.append((carol, r.json()["id"]))
        finally:
            for who, job_id in ids:
                who.delete(f"/v1/jobs/{job_id}")


def test_the_name_admin_is_reserved(tmp_path: Path) -> None:
    for name in ("admin", "Admin"):
        r = subprocess.run(
            [sys.executable, "-m", "vslam.cli", "keys", "add", name, "--data-dir", str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2 and "reserved" in r.stderr and not r.stdout, r.stderr
    assert not (tmp_path / "api_keys.jsonl").exists()


# ---------------------------------------------------------------------------- faults
def test_a_back_end_that_keeps_dying_fails_the_job_with_that_reason(
    server: ServiceProcess, client: httpx.Client, long_zip: bytes
) -> None:
    """The job's back-end process is killed until its restarts run out: the job fails with
    the back end's reason, not "internal error"."""
    r = submit(client, long_zip, {"preset": "synthetic"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    workers = child_pids(server.proc.pid)
    assert len(workers) == 1, workers
    killed: set[int] = set()

    def kill_the_back_end() -> dict | None:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in ("succeeded", "failed", "canceled"):
            return job
        for pid in set(child_pids(workers[0], "vslam.pipeline.backend_process")) - killed:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            killed.add(pid)
        return None

    try:
        job = wait_for(kill_the_back_end, 300, "the job to end", interval=0.1)
        assert job["state"] == "failed", (job, killed)
        assert job["error"].startswith("the back end failed: "), job["error"]
        assert "internal error" not in job["error"] and "restarts" in job["error"], job["error"]
    finally:
        client.delete(f"/v1/jobs/{job_id}")
