"""Service benchmark: job overhead and throughput vs `vslam run`, local executor vs Ray,
live-session latency.

Starts a real `vslam serve` (127.0.0.1, free port, temporary data folder) once per executor
(`--executors local,ray`; for ray, a real local Ray cluster of two nodes on loopback with as
many CPUs in all as the local executor has workers) and measures, on the same sequence
(kitti_seqA when ../shared/data is present, else the bundled synthetic sample):

* `vslam run` wall time (a fresh process per run, like a job that pays its own start-up);
* one job at a time: wall time from the start of the upload to `succeeded` (upload + full
  validation + queue + run + results), its parts, and the overhead ratio job / `vslam run`;
* throughput: `--jobs` jobs submitted at once to `--workers` workers, jobs/min and frames/s,
  vs the same number of `vslam run`s one after the other;
* small jobs (`--small-jobs` of the bundled sample's first `--small-frames` frames) submitted
  at once: jobs/min, and the overhead per job: wall time from upload to `succeeded` minus the
  job's own run time (one at a time, the first job apart: it may start a cold worker);
* per figure, the ratio Ray / local measured in the same run;
* (local executor only) a live session fed one pair at a time (send, wait for the pose):
  client round trip, the server's latency and the pipeline's own time per frame (median,
  p95), then the same frames sent as fast as possible (how many are dropped by backpressure).

Prints `name = value unit` lines. Not a test: nothing here asserts timings.

    python benchmarks/service.py [--repeats 3] [--workers 2] [--jobs 4] [--sequence DIR]
        [--executors local,ray] [--small-jobs 8] [--small-frames 10]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from ray_helpers import LocalRayCluster  # noqa: E402
from service_helpers import ServiceProcess, zip_folder  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from server.sessions import encode_frame  # noqa: E402
from vslam.config import layout_preset  # noqa: E402
from vslam.io import detect_layout, open_sequence  # noqa: E402

KITTI_SEQ = ROOT.parent / "shared" / "data" / "kitti_seqA"
SAMPLE = ROOT / "sample_sequences" / "synthetic_circle"


FIGURES: dict[str, float] = {}


def report(name: str, value: float | int | str, unit: str = "") -> None:
    if isinstance(value, (int, float)):
        FIGURES[name] = float(value)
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


def submit(client: httpx.Client, data: bytes, preset: str, **options: object) -> str:
    r = client.post(
        "/v1/jobs",
        files={"file": ("seq.zip", data, "application/zip")},
        data={"options": json.dumps({"preset": preset, **options})},
    )
    r.raise_for_status()
    return r.json()["id"]


def bench_baseline(seq_dir: Path, preset: str, n_frames: int, repeats: int) -> float:
    """Median wall time of `vslam run` (a fresh process each) on the sequence."""
    with tempfile.TemporaryDirectory() as tmp:
        runs = [vslam_run(seq_dir, Path(tmp) / f"run{i}", preset) for i in range(repeats)]
    run_s = statistics.median(runs)
    report("vslam_run_wall_s", run_s, "s")
    report("vslam_run_fps", n_frames / run_s, "frames/s")
    return run_s


def bench_jobs(
    svc: ServiceProcess, seq_dir: Path, preset: str, n_frames: int, run_s: float, args, tag: str
) -> None:
    data = zip_folder(seq_dir)
    report(f"{tag}.upload_size", len(data) / 2**20, "MiB")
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
        report(f"{tag}.job_wall_s", wall, "s")
        report(f"{tag}.job_upload_and_validate_s", statistics.median(posts), "s")
        report(f"{tag}.job_queue_wait_s", statistics.median(queued_s), "s")
        report(f"{tag}.job_run_s", statistics.median(runs_s), "s")
        report(f"{tag}.job_fps", n_frames / wall, "frames/s")
        report(f"{tag}.job_overhead_ratio", wall / run_s, "x (job wall / vslam run wall)")

        t0 = time.perf_counter()
        ids = [submit(client, data, preset) for _ in range(args.jobs)]
        for job_id in ids:
            wait_done(client, job_id)
        batch = time.perf_counter() - t0
        report(f"{tag}.throughput_jobs", args.jobs)
        report(f"{tag}.throughput_wall_s", batch, "s")
        report(f"{tag}.throughput_jobs_per_min", 60 * args.jobs / batch, "jobs/min")
        report(f"{tag}.throughput_fps", args.jobs * n_frames / batch, "frames/s")
        report(f"{tag}.throughput_vs_sequential_vslam_run", args.jobs * run_s / batch, "x")
        for job_id in ids:
            client.delete(f"/v1/jobs/{job_id}")


def bench_small_jobs(svc: ServiceProcess, args, tag: str) -> None:
    """Overhead per job and throughput of many small jobs (the sample's first frames)."""
    data = zip_folder(SAMPLE)
    options = {"max_frames": args.small_frames}
    preset = layout_preset(detect_layout(SAMPLE))
    with svc.client(trust_env=False) as client:
        overheads, runs = [], []
        for i in range(args.repeats + 1):
            t0 = time.perf_counter()
            job = wait_done(client, submit(client, data, preset, **options))
            wall = time.perf_counter() - t0
            if i == 0:
                report(f"{tag}.small_job_first_wall_s", wall, "s (may start a cold worker)")
                continue
            runs.append(job["timing"]["run_s"])
            overheads.append(wall - job["timing"]["run_s"])
        report(f"{tag}.small_job_run_s", statistics.median(runs), "s")
        report(f"{tag}.small_job_overhead_s", statistics.median(overheads), "s (wall - run)")
        t0 = time.perf_counter()
        ids = [submit(client, data, preset, **options) for _ in range(args.small_jobs)]
        for job_id in ids:
            wait_done(client, job_id)
        wall = time.perf_counter() - t0
        report(f"{tag}.small_jobs", args.small_jobs)
        report(f"{tag}.small_jobs_wall_s", wall, "s")
        report(f"{tag}.small_jobs_per_min", 60 * args.small_jobs / wall, "jobs/min")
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


def bench_api_node(seq_dir: Path, ray_cluster: LocalRayCluster | None) -> None:
    """What the API node does for every job, alone: pack its inputs for the object store, write
    progress to SQLite (synchronous=FULL, as the service), and carry events through the relay
    actor (with a cluster)."""
    from server.db import JobStore
    from vslam.cluster.archive import pack_folder

    t0 = time.perf_counter()
    size = len(pack_folder(seq_dir))
    pack_s = time.perf_counter() - t0
    report("api.pack_inputs_mib_per_s", size / 2**20 / pack_s, "MiB/s (one thread)")
    with tempfile.TemporaryDirectory() as tmp:
        store = JobStore(Path(tmp) / "vslam.db")
        fields = dict(layout="folder", preset="kitti", options={}, sequence_path="s")
        store.create(
            "j",
            name="j.zip",
            frames_total=1,
            input_bytes=1,
            input_files=1,
            ignored_files=0,
            **fields,
        )
        store.claim_next()
        n = 300
        t0 = time.perf_counter()
        for i in range(n):
            store.update_progress("j", 1, frames_done=i)
        report("api.sqlite_progress_writes_per_s", n / (time.perf_counter() - t0), "commits/s")
        store.close()
    if ray_cluster is None:
        return
    from server.workers.ray_task import EventRelay
    from vslam.cluster import ray_adapter

    os.environ.update(ray_cluster.env)  # the cluster's token, for this process as a driver
    ray = ray_adapter.connect(ray_cluster.address, "127.0.0.2")
    relay = ray_adapter.local_actor(EventRelay)
    event = {"type": "pose", "index": 1, "world_from_cam": np.eye(4).tolist(), "fps": 30.0}
    batch = [("event", "j", 1, event)] * 100
    ray.get(relay.drain.remote())
    t0 = time.perf_counter()
    rounds = 50
    for _ in range(rounds):
        relay.push.remote(batch)
        ray.get(relay.drain.remote())
    rate = rounds * len(batch) / (time.perf_counter() - t0)
    report("api.relay_events_per_s", rate, "events/s (batches of 100, pushed and drained)")
    ray_adapter.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--jobs", type=int, default=4)
    parser.add_argument("--sequence", type=Path, default=None)
    parser.add_argument("--executors", default="local,ray", help="comma-separated: local, ray")
    parser.add_argument("--small-jobs", type=int, default=8)
    parser.add_argument("--small-frames", type=int, default=10)
    parser.add_argument("--no-session", action="store_true", help="skip the live session")
    args = parser.parse_args()
    seq_dir = args.sequence or (KITTI_SEQ if KITTI_SEQ.exists() else SAMPLE)
    layout = detect_layout(seq_dir)
    preset = layout_preset(layout)
    n_frames = len(open_sequence(seq_dir))
    print(f"# sequence {seq_dir} ({layout}, {n_frames} frames, preset {preset})", flush=True)
    report("sequence", seq_dir.name)
    report("frames", n_frames)
    report("workers", args.workers, "jobs at once (local workers; Ray CPUs in all)")
    run_s = bench_baseline(seq_dir, preset, n_frames, args.repeats)
    executors = [e.strip() for e in args.executors.split(",") if e.strip()]
    for tag in executors:
        with tempfile.TemporaryDirectory(prefix="vslam-bench-") as tmp, ExitStack() as stack:
            env: dict[str, str] = {}
            if tag == "ray":
                # Two nodes with the local executor's CPUs between them; 1 CPU per job.
                head = max(1, args.workers // 2)
                cluster = LocalRayCluster(head_cpus=head, worker_cpus=args.workers - head)
                t0 = time.perf_counter()
                stack.enter_context(cluster)
                report("ray.cluster_startup_s", time.perf_counter() - t0, "s (2 nodes)")
                bench_api_node(seq_dir, cluster)
                env = {
                    **cluster.env,
                    "VSLAM_EXECUTOR": "ray",
                    "VSLAM_RAY_NUM_CPUS": "1",
                    "VSLAM_RAY_MAX_JOBS": str(args.workers),
                }
            svc = ServiceProcess(Path(tmp) / "data", workers=args.workers, env=env)
            t0 = time.perf_counter()
            svc.start(timeout=180)
            report(f"{tag}.server_startup_s", time.perf_counter() - t0, "s (until /healthz)")
            try:
                bench_jobs(svc, seq_dir, preset, n_frames, run_s, args, tag)
                bench_small_jobs(svc, args, tag)
                if tag == "local" and not args.no_session:
                    bench_session(svc, seq_dir, preset)
            finally:
                svc.stop()
    if {"local", "ray"} <= set(executors):
        for name in (
            "job_wall_s",
            "small_job_overhead_s",
            "small_jobs_per_min",
            "throughput_jobs_per_min",
        ):
            ratio = FIGURES[f"ray.{name}"] / FIGURES[f"local.{name}"]
            report(f"ray_vs_local.{name}", ratio, "x")
        extra = FIGURES["ray.small_job_overhead_s"] - FIGURES["local.small_job_overhead_s"]
        report("ray_minus_local.small_job_overhead_s", extra, "s per job")


if __name__ == "__main__":
    main()
