"""Service soak: clients submit, poll, cancel and delete jobs and stream live sessions for a
bounded time against a real `vslam serve` on 127.0.0.1, while one job worker is killed with
SIGKILL (at a third of the run) and the server is restarted (at half of it).

Prints `name = value unit` lines: jobs submitted, succeeded, failed, canceled, deleted and lost
(a job answered 202 that was never deleted but is missing, or has not ended, once the queue
has drained; must be 0), the records and results that survived, p50/p95 latency of the API
calls (status reads, lists, cancels and deletes; uploads and session starts apart), session
frames, and the RSS of the server process (and of its workers and sessions) over time. Not a
test: nothing is asserted.

    python benchmarks/soak.py [--duration-s 240] [--clients 3] [--workers 2] [--max-jobs 300]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from service_helpers import ServiceProcess, child_pids, zip_folder  # noqa: E402
from websockets.exceptions import WebSocketException  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from server.sessions import encode_frame  # noqa: E402
from vslam.synthetic.render import RenderConfig, write_sequence  # noqa: E402

log = logging.getLogger("soak")
TOKEN = "soak-token"
TERMINAL = ("succeeded", "failed", "canceled")
SESSION_FRAMES = 12


def report(name: str, value: float | int | str, unit: str = "") -> None:
    text = f"{value:.4g}" if isinstance(value, float) else str(value)
    print(f"{name} = {text}{(' ' + unit) if unit else ''}", flush=True)


@dataclass
class Ledger:
    """What the clients did and saw (shared by the client threads, under `lock`)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    accepted: dict[str, str] = field(default_factory=dict)  # job id -> client
    deleted: set[str] = field(default_factory=set)
    refused: dict[int, int] = field(default_factory=dict)  # status -> count
    unavailable: int = 0  # calls that found no server (restart)
    latency_s: dict[str, list[float]] = field(
        default_factory=lambda: {"api": [], "upload": [], "session_start": []}
    )
    frames_sent: int = 0
    poses: int = 0
    frame_errors: int = 0
    sessions: int = 0
    server_errors: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Inputs:
    """What the clients send: zips of a short and a long sequence, a calibration and the
    stereo pairs (timestamp s, left PNG, right PNG) of a session."""

    short: bytes
    long: bytes
    calibration: dict[str, float]
    pairs: list[tuple[float, bytes, bytes]]


class Client:
    """One simulated user: a random mix of uploads, status reads, cancels, deletes and live
    sessions (seeded), tolerant of a server that is restarting."""

    def __init__(
        self, name: str, svc: ServiceProcess, ledger: Ledger, data: Inputs, seed: int
    ) -> None:
        self.name, self.svc, self.ledger, self.data = name, svc, ledger, data
        self.rng = np.random.default_rng(seed)
        self.mine: list[str] = []
        self.http = httpx.Client(
            base_url=svc.url, headers=svc.headers, timeout=60.0, trust_env=False
        )

    def call(
        self, method: str, path: str, kind: str = "api", **kwargs: object
    ) -> httpx.Response | None:
        """One request (None when no server answered); its latency is filed under `kind`."""
        t0 = time.perf_counter()
        try:
            r = self.http.request(method, path, **kwargs)  # type: ignore[arg-type]
        except httpx.TransportError:
            with self.ledger.lock:
                self.ledger.unavailable += 1
            time.sleep(0.5)
            return None
        elapsed = time.perf_counter() - t0
        with self.ledger.lock:
            self.ledger.latency_s[kind].append(elapsed)
            if r.status_code >= 500:
                self.ledger.server_errors.append(f"{method} {path}: {r.status_code} {r.text}")
        return r

    def submit(self) -> None:
        long = self.rng.random() < 0.3
        zipped = self.data.long if long else self.data.short
        files = {"file": ("long.zip" if long else "short.zip", zipped, "application/zip")}
        r = self.call("POST", "/v1/jobs", kind="upload", files=files)
        if r is None:
            return
        if r.status_code == 202:
            job_id = r.json()["id"]
            self.mine.append(job_id)
            with self.ledger.lock:
                self.ledger.accepted[job_id] = self.name
            return
        with self.ledger.lock:
            self.ledger.refused[r.status_code] = self.ledger.refused.get(r.status_code, 0) + 1
        if r.status_code == 429:
            time.sleep(min(2.0, float(r.headers.get("retry-after", "1"))))

    def poll(self) -> None:
        if self.mine:
            self.call("GET", f"/v1/jobs/{self.rng.choice(self.mine)}")
        self.call("GET", "/v1/jobs", params={"limit": 20})

    def cancel(self) -> None:
        if self.mine:
            self.call("POST", f"/v1/jobs/{self.rng.choice(self.mine)}/cancel")

    def delete(self) -> None:
        if not self.mine:
            return
        job_id = str(self.rng.choice(self.mine))
        r = self.call("DELETE", f"/v1/jobs/{job_id}")
        if r is not None and r.status_code == 204:
            self.mine.remove(job_id)
            with self.ledger.lock:
                self.ledger.deleted.add(job_id)

    def session(self) -> None:
        r = self.call(
            "POST",
            "/v1/sessions",
            kind="session_start",
            json={"calibration": self.data.calibration},
        )
        if r is None or r.status_code != 201:
            return
        sid = r.json()["id"]
        sent = poses = errors = 0
        try:
            url = f"{self.svc.ws_url}/v1/sessions/{sid}/stream"
            with connect(url, additional_headers=self.svc.headers, proxy=None) as ws:
                json.loads(ws.recv(timeout=60))  # hello
                for k, (t, left, right) in enumerate(self.data.pairs[:SESSION_FRAMES]):
                    ws.send(encode_frame(t, left, right, k))
                    sent += 1
                    reply = json.loads(ws.recv(timeout=60))
                    while reply["type"] in ("map", "keyframe", "lost"):
                        reply = json.loads(ws.recv(timeout=60))
                    poses += reply["type"] == "pose"
                    errors += reply["type"] == "error"
        except (WebSocketException, OSError, TimeoutError):
            pass  # the server restarted under the session
        self.call("DELETE", f"/v1/sessions/{sid}")
        with self.ledger.lock:
            self.ledger.sessions += 1
            self.ledger.frames_sent += sent
            self.ledger.poses += poses
            self.ledger.frame_errors += errors

    def run(self, until: float, max_jobs: int) -> None:
        actions = [self.submit, self.poll, self.poll, self.cancel, self.delete, self.session]
        weights = np.array([0.35, 0.25, 0.2, 0.05, 0.1, 0.05])
        while time.monotonic() < until:
            action = actions[self.rng.choice(len(actions), p=weights)]
            with self.ledger.lock:
                full = len(self.ledger.accepted) >= max_jobs
            if action is self.submit and full:
                action = self.poll
            action()
            time.sleep(float(self.rng.uniform(0.05, 0.3)))
        self.http.close()


def rss_mb(pid: int) -> float:
    """Resident set size of `pid` in MiB (0 when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def cpu_ticks(pid: int) -> int:
    """User + system CPU time of `pid` so far, in clock ticks (0 when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0
    return int(fields[11]) + int(fields[12])


def sample_rss(svc: ServiceProcess, t0: float, stop: threading.Event, out: list) -> None:
    """(seconds since t0, server pid, server RSS MiB, sum of its children's RSS MiB: job
    workers and session processes) every 5 s."""
    while not stop.wait(5.0):
        proc = svc.proc
        if proc is None or proc.poll() is not None:
            continue
        children = sum(rss_mb(p) for p in child_pids(proc.pid))
        out.append((time.monotonic() - t0, proc.pid, rss_mb(proc.pid), children))


def faults(svc: ServiceProcess, t0: float, duration: float, notes: list[str]) -> None:
    """SIGKILL one job worker at duration/3, restart the server (SIGTERM, start) at /2."""
    time.sleep(duration / 3)
    # The server's children are its job workers and its sessions' processes; a job worker
    # lives all along, so it has used far more CPU than any session.
    children = child_pids(svc.proc.pid) if svc.proc else []
    if children:
        worker = max(children, key=cpu_ticks)
        os.kill(worker, signal.SIGKILL)
        notes.append(f"t={time.monotonic() - t0:.0f} s: SIGKILL job worker {worker}")
    time.sleep(max(0.0, t0 + duration / 2 - time.monotonic()))
    code = svc.stop(timeout=60)
    t_down = time.monotonic()
    svc.start(timeout=120, same_port=True)
    notes.append(
        f"t={t_down - t0:.0f} s: server restarted (exit {code}, down "
        f"{time.monotonic() - t_down:.1f} s)"
    )


def drain(svc: ServiceProcess, timeout: float) -> float:
    """Wait until no job is queued or running; returns the seconds it took."""
    t0 = time.monotonic()
    with svc.client(trust_env=False) as client:
        while time.monotonic() - t0 < timeout:
            busy = sum(
                client.get("/v1/jobs", params={"state": s, "limit": 1}).json()["total"]
                for s in ("queued", "running")
            )
            if busy == 0:
                break
            time.sleep(1.0)
    return time.monotonic() - t0


def audit(svc: ServiceProcess, ledger: Ledger) -> tuple[dict[str, int], Counter[str]]:
    """Counts of the final state of every accepted job, `lost` included, and what survived;
    the errors of the failed jobs."""
    counts = {s: 0 for s in (*TERMINAL, "deleted", "lost", "results_ok", "results_missing")}
    counts["run_again"] = 0
    reasons: Counter[str] = Counter()
    with svc.client(trust_env=False) as client:
        for job_id in ledger.accepted:
            r = client.get(f"/v1/jobs/{job_id}")
            if job_id in ledger.deleted:
                counts["deleted"] += 1
                if r.status_code != 404:
                    counts["lost"] += 1  # a deleted job came back
                continue
            if r.status_code != 200 or r.json()["state"] not in TERMINAL:
                counts["lost"] += 1
                log.warning("lost job %s: %s %s", job_id, r.status_code, r.text[:200])
                continue
            job = r.json()
            counts[job["state"]] += 1
            counts["run_again"] += job["attempt"] > 1  # interrupted by the restart, re-queued
            if job["state"] == "failed":
                reasons[job["error"]] += 1
            if job["state"] == "succeeded":
                ok = client.get(f"/v1/jobs/{job_id}/trajectory").status_code == 200
                counts["results_ok" if ok else "results_missing"] += 1
        counts["records"] = client.get("/v1/jobs", params={"limit": 1}).json()["total"]
    return counts, reasons


def inputs(tmp: Path) -> Inputs:
    """A short (12 frames) and a long (48 frames) rendered sequence, 320x240."""
    import yaml

    short = write_sequence(RenderConfig(num_frames=12, turns=0.1).resized(320, 240), tmp / "s")
    long = write_sequence(RenderConfig(num_frames=48, turns=0.3).resized(320, 240), tmp / "l")
    cal = yaml.safe_load((short / "calib.yaml").read_text())
    times = [float(t) for t in (long / "times.txt").read_text().split()]
    lefts, rights = sorted((long / "left").iterdir()), sorted((long / "right").iterdir())
    return Inputs(
        short=zip_folder(short),
        long=zip_folder(long),
        calibration={k: cal[k] for k in ("fx", "fy", "cx", "cy", "baseline", "width", "height")},
        pairs=[
            (t, a.read_bytes(), b.read_bytes())
            for t, a, b in zip(times, lefts, rights, strict=True)
        ],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration-s", type=float, default=240.0)
    parser.add_argument("--clients", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-jobs", type=int, default=300)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--drain-timeout-s", type=float, default=600.0)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)

    with tempfile.TemporaryDirectory(prefix="vslam-soak-") as tmp_name:
        tmp = Path(tmp_name)
        data = inputs(tmp)
        env = {"VSLAM_LIVE_VIEWER": "false", "VSLAM_MAX_QUEUED_JOBS": "12"}
        env["VSLAM_MAX_SESSIONS"] = "2"
        svc = ServiceProcess(tmp / "data", token=TOKEN, workers=args.workers, env=env).start()
        ledger, notes, rss = Ledger(), [], []
        stop = threading.Event()
        t0 = time.monotonic()
        until = t0 + args.duration_s
        try:
            sampler = threading.Thread(target=sample_rss, args=(svc, t0, stop, rss), daemon=True)
            sampler.start()
            chaos = threading.Thread(target=faults, args=(svc, t0, args.duration_s, notes))
            chaos.start()
            clients = [
                Client(f"c{i}", svc, ledger, data, args.seed + i) for i in range(args.clients)
            ]
            threads = [threading.Thread(target=c.run, args=(until, args.max_jobs)) for c in clients]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            chaos.join()
            drained = drain(svc, args.drain_timeout_s)
            stop.set()
            counts, reasons = audit(svc, ledger)
        finally:
            stop.set()
            svc.stop()

    report("duration", args.duration_s, "s")
    report("clients", args.clients)
    report("workers", args.workers)
    for note in notes:
        report("fault", note)
    report("jobs_submitted", len(ledger.accepted))
    for key in ("succeeded", "failed", "canceled", "deleted", "lost"):
        report(f"jobs_{key}", counts[key])
    report("jobs_run_again_after_the_restart", counts["run_again"])
    for reason, n in reasons.items():
        report("failed_because", f"{n} x {reason}")
    report("uploads_refused", json.dumps(ledger.refused))
    report("calls_without_server", ledger.unavailable)
    report("server_errors_5xx", len(ledger.server_errors))
    report("records_surviving", counts["records"])
    report("results_surviving", f"{counts['results_ok']} of {counts['succeeded']} succeeded")
    report("drain", drained, "s")
    for kind, values in ledger.latency_s.items():  # api: reads, lists, cancels, deletes
        if values:
            ms = np.asarray(values) * 1e3
            report(f"{kind}_calls", len(ms))
            report(f"{kind}_latency_p50", float(np.percentile(ms, 50)), "ms")
            report(f"{kind}_latency_p95", float(np.percentile(ms, 95)), "ms")
    report("sessions", ledger.sessions)
    report(
        "session_frames",
        f"{ledger.poses} poses, {ledger.frame_errors} errors of {ledger.frames_sent} sent",
    )
    for t, pid, server, children in rss[:: max(1, len(rss) // 16)]:
        report(
            f"rss_t{t:.0f}s",
            f"server {server:.0f} MiB (pid {pid}), workers and sessions {children:.0f} MiB",
        )
    for error in ledger.server_errors[:5]:
        report("server_error", error[:300])


if __name__ == "__main__":
    main()
