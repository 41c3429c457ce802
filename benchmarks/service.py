"""Service benchmark: job overhead and throughput vs `vslam run`, live-session latency.

Starts a real `vslam serve` (127.0.0.1, free port, temporary data folder) and measures, on the
same sequence (kitti_seqA when ../shared/data is present, else the bundled synthetic sample):

* `vslam run` wall time (a fresh process per run, like a job that pays its own start-up);
* one job at a time: wall time from the start of the upload to `succeeded` (upload + full
  validation + queue + run + results), its parts, and the overhead ratio job / `vslam run`;
* throughput: `--jobs` jobs submitted at once to `--workers` workers, jobs/min and frames/s,
  vs the same number of `vslam run`s one after the other;
* a live session fed one pair at a time (send, wait for the pose): client round trip, the
  server's latency and the pipeline's own time per frame (median, p95), then the same frames
  sent as fast as possible (how many are dropped by backpressure).

Prints `name = value unit` lines. Not a test: nothing here asserts timings.

    python benchmarks/service.py [--repeats 3] [--workers 2] [--jobs 4] [--sequence DIR]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from service_helpers import ServiceProcess, zip_folder  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from server.sessions import encode_frame  # noqa: E402
from vslam.config import layout_preset  # noqa: E402
from vslam.io import detect_layout, open_sequence  # noqa: E402

KITTI_SEQ = ROOT.parent / "shared" / "data" / "kitti_seqA"
SAMPLE = ROOT / "sample_sequences" / "synthetic_circle"


def report(name: str, value: float | int | str, unit: str = "") -> None:
    if isinstance(value, float):
        text = f"{value:.4g}"
    else:
        text = str(value)
    print(f"{name} = {text}{(' ' + unit) if unit else ''}", flush=True)


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def vslam_run(sequence: Path, out: Path, preset: str) -> float:
    cmd = [sys.executable, "-m", "vslam.cli", "run", str(sequence), "--out", str(out)]
    cmd += ["--preset", preset, "--no-progress"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def wait_done(client: httpx.Client, job_id: str, timeout: float = 600) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in ("succeeded", "failed", "canceled"):
            if job["state"] != "succeeded":
                raise RuntimeError(f"job {job_id} {job['state']}: {job['error']}")
            return job
        time.sleep(0.01)
    raise TimeoutError(job_id)


def submit(client: httpx.Client, data: bytes, preset: str) -> str:
    r = client.post(
        "/v1/jobs",
        files={"file": ("seq.zip", data, "application/zip")},
        data={"options": json.dumps({"preset": preset})},
    )
    r.raise_for_status()
    return r.json()["id"]


def bench_jobs(svc: ServiceProcess, seq_dir: Path, preset: str, n_frames: int, args) -> None:
    data = zip_folder(seq_dir)
    report("upload_size", len(data) / 2**20, "MiB")
    with tempfile.TemporaryDirectory() as tmp:
        runs = [vslam_run(seq_dir, Path(tmp) / f"run{i}", preset) for i in range(args.repeats)]
    run_s = statistics.median(runs)
    report("vslam_run_wall_s", run_s, "s")
    report("vslam_run_fps", n_frames / run_s, "frames/s")

    with svc.client(trust_env=False) as client:
        walls, posts, runs_s, queued_s = [], [], [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            job_id = submit(client, data, preset)
            posts.append(time.perf_counter() - t0)
            job = wait_done(client, job_id)
            walls.append(time.perf_counter() - t0)
            runs_s.append(job["timing"]["run_s"])
            queued_s.append(job["timing"]["queued_s"])
        wall = statistics.median(walls)
        report("job_wall_s", wall, "s")
        report("job_upload_and_validate_s", statistics.median(posts), "s")
        report("job_queue_wait_s", statistics.median(queued_s), "s")
        report("job_run_s", statistics.median(runs_s), "s")
        report("job_fps", n_frames / wall, "frames/s")
        report("job_overhead_ratio", wall / run_s, "x (job wall / vslam run wall)")

        t0 = time.perf_counter()
        ids = [submit(client, data, preset) for _ in range(args.jobs)]
        for job_id in ids:
            wait_done(client, job_id)
        batch = time.perf_counter() - t0
        report("throughput_jobs", args.jobs)
        report("throughput_workers", args.workers)
        report("throughput_wall_s", batch, "s")
        report("throughput_jobs_per_min", 60 * args.jobs / batch, "jobs/min")
        report("throughput_fps", args.jobs * n_frames / batch, "frames/s")
        report("throughput_vs_sequential_vslam_run", args.jobs * run_s / batch, "x")
        for job_id in ids:
            client.delete(f"/v1/jobs/{job_id}")


def bench_session(svc: ServiceProcess, seq_dir: Path, preset: str) -> None:
    seq = open_sequence(seq_dir)
    cam = seq.camera
    cal = {
        "fx": cam.left.fx,
        "fy": cam.left.fy,
        "cx": cam.left.cx,
        "cy": cam.left.cy,
        "baseline": cam.baseline,
        "width": cam.width,
        "height": cam.height,
    }
    pairs = [
        (float(t), a.read_bytes(), b.read_bytes())
        for t, a, b in zip(seq.timestamps, seq.left_paths, seq.right_paths, strict=True)
    ]
    with svc.client(trust_env=False) as client:
        for mode in ("one_at_a_time", "burst"):
            r = client.post("/v1/sessions", json={"calibration": cal, "preset": preset})
            r.raise_for_status()
            sid = r.json()["id"]
            rtt, server, process = [], [], []
            url = f"{svc.ws_url}/v1/sessions/{sid}/stream"
            with connect(url, proxy=None, max_size=None, compression=None) as ws:
                json.loads(ws.recv(timeout=60))
                if mode == "one_at_a_time":
                    for i, (t, left, right) in enumerate(pairs):
                        t0 = time.perf_counter()
                        ws.send(encode_frame(t, left, right, frame=i))
                        while (msg := json.loads(ws.recv(timeout=120)))["type"] not in (
                            "pose",
                            "error",
                            "dropped",
                        ):
                            pass
                        rtt.append(1e3 * (time.perf_counter() - t0))
                        if msg["type"] == "pose":
                            server.append(msg["latency_ms"])
                            process.append(msg["process_ms"])
                else:
                    t0 = time.perf_counter()
                    for i, (t, left, right) in enumerate(pairs):
                        ws.send(encode_frame(t, left, right, frame=i))
                    seen = 0
                    while seen < len(pairs):
                        msg = json.loads(ws.recv(timeout=120))
                        if msg["type"] in ("pose", "error", "dropped"):
                            seen += 1
                    burst_s = time.perf_counter() - t0
            info = client.get(f"/v1/sessions/{sid}").json()
            client.delete(f"/v1/sessions/{sid}")
            if mode == "one_at_a_time":
                report("session_frames", len(pairs))
                report("session_rtt_ms_median", statistics.median(rtt), "ms")
                report("session_rtt_ms_p95", pct(rtt, 95), "ms")
                report("session_server_latency_ms_median", statistics.median(server), "ms")
                report("session_server_latency_ms_p95", pct(server, 95), "ms")
                report("session_pipeline_ms_median", statistics.median(process), "ms")
                report("session_pipeline_ms_p95", pct(process, 95), "ms")
                report("session_fps_one_at_a_time", 1e3 / statistics.mean(rtt), "frames/s")
                report("session_dropped_one_at_a_time", info["frames_dropped"])
            else:
                report("session_burst_sent", len(pairs))
                report("session_burst_processed", info["frames_processed"])
                report("session_burst_dropped", info["frames_dropped"])
                report("session_burst_wall_s", burst_s, "s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--jobs", type=int, default=4)
    parser.add_argument("--sequence", type=Path, default=None)
    args = parser.parse_args()
    seq_dir = args.sequence or (KITTI_SEQ if KITTI_SEQ.exists() else SAMPLE)
    layout = detect_layout(seq_dir)
    preset = layout_preset(layout)
    n_frames = len(open_sequence(seq_dir))
    print(f"# sequence {seq_dir} ({layout}, {n_frames} frames, preset {preset})", flush=True)
    report("sequence", seq_dir.name)
    report("frames", n_frames)
    with tempfile.TemporaryDirectory(prefix="vslam-bench-") as tmp:
        svc = ServiceProcess(Path(tmp) / "data", workers=args.workers)
        t0 = time.perf_counter()
        svc.start()
        report("server_startup_s", time.perf_counter() - t0, "s (until /healthz, workers up)")
        try:
            bench_jobs(svc, seq_dir, preset, n_frames, args)
            bench_session(svc, seq_dir, preset)
        finally:
            svc.stop()


if __name__ == "__main__":
    main()
