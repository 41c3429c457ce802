"""Helpers for tests/test_service.py and benchmarks/service.py: a real `vslam serve` process,
zips of sequences, polling with deadlines."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import pytest
from websockets.sync.client import connect

from vslam.synthetic.render import RenderConfig, write_sequence

#: The rendered sequence the service tests upload: 30 stereo frames, 320x240.
RENDER = RenderConfig(num_frames=30, turns=0.25).resized(320, 240)
#: Frames of a long job (RENDER's frames back and forth, `ping_pong_sequence`): a few seconds.
LONG_FRAMES = 120
#: A plausible rectified stereo calibration (pixels and metres) for sessions, RENDER's size.
CALIBRATION = {
    "fx": 300.0,
    "fy": 300.0,
    "cx": 160.0,
    "cy": 120.0,
    "baseline": 0.1,
    "width": 320,
    "height": 240,
}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], Any], timeout: float, what: str, interval: float = 0.05):
    """Poll `predicate` until it returns something truthy (returned); AssertionError on timeout."""
    deadline = time.monotonic() + timeout
    last: Any = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} (last: {last!r})")


def child_pids(pid: int, cmdline: str = "spawn_main") -> list[int]:
    """PIDs whose parent is `pid` and whose command line contains `cmdline` (Linux /proc).

    The default picks multiprocessing spawn children (the service's workers), not its
    resource-tracker process.
    """
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid ... ; comm may contain spaces, so split after the last ')'.
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) != pid:
            continue
        try:
            args = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if cmdline in args:
            out.append(int(entry.name))
    return out


def pid_alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


class ServiceProcess:
    """`python -m vslam.cli serve` on 127.0.0.1 and a free port, logs in `log_path`."""

    def __init__(
        self,
        data_dir: Path,
        token: str | None = None,
        workers: int = 2,
        env: dict[str, str] | None = None,
        log_path: Path | None = None,
        log_level: str = "warning",
    ) -> None:
        self.data_dir = Path(data_dir)
        self.token = token
        self.workers = workers
        self.extra_env = dict(env or {})
        self.log_path = log_path or self.data_dir.parent / f"{self.data_dir.name}.log"
        self.log_level = log_level
        self.proc: subprocess.Popen | None = None
        self.port = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def client(self, **kwargs: Any) -> httpx.Client:
        kwargs.setdefault("timeout", 120.0)
        return httpx.Client(base_url=self.url, headers=self.headers, **kwargs)

    def start(self, timeout: float = 90.0, same_port: bool = False) -> ServiceProcess:
        """Start the server (again) on a free port, or on the previous one (`same_port`, as a
        restart keeps the clients' URL)."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("VSLAM_")}
        env.update(self.extra_env)
        if self.token:
            env["VSLAM_API_TOKEN"] = self.token
        if os.environ.get("VSLAM_REQUIRE_DATA"):
            env["VSLAM_REQUIRE_DATA"] = os.environ["VSLAM_REQUIRE_DATA"]
        if not (same_port and self.port):
            self.port = free_port()
        cmd = [
            sys.executable,
            "-m",
            "vslam.cli",
            "serve",
            "--port",
            str(self.port),
            "--data-dir",
            str(self.data_dir),
            "--workers",
            str(self.workers),
            "--log-level",
            self.log_level,
        ]
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()

        def healthy() -> bool:
            if self.proc.poll() is not None:
                raise AssertionError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                r = httpx.get(f"{self.url}/healthz", timeout=2)
                return r.status_code == 200 and r.json()["workers_alive"] == self.workers
            except httpx.HTTPError:
                return False

        wait_for(healthy, timeout, "the server to answer /healthz", interval=0.1)
        return self

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-6000:]
        except OSError:
            return ""

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM (graceful shutdown), then SIGKILL if it does not exit in time."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(timeout=10)

    def kill(self) -> None:
        """SIGKILL: the server dies without any chance to clean up."""
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait(timeout=10)


# ---------------------------------------------------------------------------- clients
def submit(client: httpx.Client, data: bytes, options: dict | None = None, name: str = "s.zip"):
    files = {"file": (name, data, "application/zip")}
    form = {"options": json.dumps(options)} if options is not None else None
    return client.post("/v1/jobs", files=files, data=form)


#: Options for a job of the long sequence that a test must catch while it runs (cancel, delete,
#: kill, live events): the back end in-process, so tracking waits for it (~15 fps, as before the
#: parallel back end), which leaves seconds, not a fraction of one, between its first frame and
#: its last.
LONG_OPTIONS = {"sync_backend": True}


def submit_long(
    client: httpx.Client, data: bytes, options: dict | None = None, name: str = "s.zip"
):
    """`submit` with LONG_OPTIONS merged under `options`."""
    return submit(client, data, {**LONG_OPTIONS, **(options or {})}, name)


def get_job(client: httpx.Client, job_id: str) -> dict:
    r = client.get(f"/v1/jobs/{job_id}")
    assert r.status_code == 200, r.text
    return r.json()


def wait_state(client: httpx.Client, job_id: str, states: set[str], timeout: float = 120.0):
    return wait_for(
        lambda: (j := get_job(client, job_id))["state"] in states and j,
        timeout,
        f"job {job_id} to reach {sorted(states)}",
    )


def wait_running(client: httpx.Client, job_id: str, timeout: float = 120.0) -> dict:
    """Until the job runs and has processed at least one frame."""
    return wait_for(
        lambda: (
            (j := get_job(client, job_id))["state"] == "running"
            and j["progress"]["frames_done"] > 0
            and j
        ),
        timeout,
        f"job {job_id} to be running",
    )


def ws_connect(url: str, token: str | None = None, **kwargs):
    headers = {"Authorization": f"Bearer {token}"} if token else None
    return connect(
        url, additional_headers=headers, proxy=None, max_size=None, compression=None, **kwargs
    )


def ws_messages(ws, timeout: float = 120.0) -> Iterator[dict]:
    """JSON messages until the server closes the socket."""
    from websockets.exceptions import ConnectionClosedOK

    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        assert remaining > 0, "no close from the server before the deadline"
        try:
            yield json.loads(ws.recv(timeout=remaining))
        except ConnectionClosedOK:
            return


def run_job(
    client: httpx.Client, server: ServiceProcess, folder: Path, preset: str, token: str
) -> tuple[dict, list[dict]]:
    """(final job record, every events-WebSocket message) of a job with `preset` on `folder`,
    which must succeed."""
    r = submit(client, zip_folder(folder), {"preset": preset}, name=f"{folder.name}.zip")
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    with ws_connect(f"{server.ws_url}/v1/jobs/{job_id}/events", token=token) as ws:
        events = list(ws_messages(ws, timeout=600))
    job = get_job(client, job_id)
    assert job["state"] == "succeeded", job
    return job, events


# ---------------------------------------------------------------------------- zips
def zip_folder(folder: Path, top: str | None = None, stored: bool = True) -> bytes:
    """Zip `folder`'s files, at the root or inside `top/`."""
    buf = io.BytesIO()
    method = zipfile.ZIP_STORED if stored else zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                rel = path.relative_to(folder).as_posix()
                zf.write(path, arcname=f"{top}/{rel}" if top else rel)
    return buf.getvalue()


def zip_members(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def ping_pong_sequence(src: Path, dest: Path, frames: int, quality: int = 85) -> Path:
    """A long vslam-folder sequence: `src`'s frames forward, backward, forward... as JPEG.

    Cheap to make (each distinct image is encoded once) and slow enough to run (a few seconds)
    for tests that must catch a job while it runs.
    """
    if dest.exists():
        shutil.rmtree(dest)
    (dest / "left").mkdir(parents=True)
    (dest / "right").mkdir()
    shutil.copy(src / "calib.yaml", dest / "calib.yaml")
    lefts = sorted((src / "left").iterdir())
    rights = sorted((src / "right").iterdir())
    n = len(lefts)
    cache: dict[tuple[str, int], bytes] = {}
    i, step = 0, 1
    for k in range(frames):
        for side, files in (("left", lefts), ("right", rights)):
            if (side, i) not in cache:
                img = cv2.imread(str(files[i]), cv2.IMREAD_GRAYSCALE)
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
                assert ok
                cache[(side, i)] = buf.tobytes()
            (dest / side / f"{k:06d}.jpg").write_bytes(cache[(side, i)])
        if not 0 <= i + step < n:
            step = -step
        i += step
    (dest / "times.txt").write_text("".join(f"{0.1 * k:.6f}\n" for k in range(frames)))
    return dest


# ---------------------------------------------------------------------------- fixtures
# Imported by the service test modules (each gets its own module-scoped copy).
@pytest.fixture(scope="module", name="synthetic_dir")
def synthetic_dir_fixture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """RENDER's 30 rendered stereo frames, 320x240, exact ground truth (vslam folder format)."""
    return write_sequence(RENDER, tmp_path_factory.mktemp("service") / "synthetic")


@pytest.fixture(scope="module", name="synthetic_zip")
def synthetic_zip_fixture(synthetic_dir: Path) -> bytes:
    return zip_folder(synthetic_dir)


@pytest.fixture(scope="module", name="long_zip")
def long_zip_fixture(synthetic_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """LONG_FRAMES frames (the 30 rendered ones back and forth, JPEG): a job of a few seconds."""
    seq = ping_pong_sequence(
        synthetic_dir, tmp_path_factory.mktemp("service") / "long", LONG_FRAMES
    )
    return zip_folder(seq, top="long_sequence")
