"""The service with `VSLAM_EXECUTOR=ray` on a real local Ray cluster (a head and a worker node
on loopback, started and stopped here): jobs run as Ray tasks and give the local executor's
results, events reach the WebSocket, cancel works, and a killed Ray worker fails the job within
the restart policy's attempts while the next job runs.

Ray is a test dependency (the `[ray]` extra that `make test` installs): these tests fail, not
skip, without it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from ray_helpers import LocalRayCluster
from service_helpers import (
    ServiceProcess,
    free_port,
    get_job,
    pid_alive,
    ping_pong_sequence,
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
)

pytestmark = pytest.mark.slow

TERMINAL = {"succeeded", "failed", "canceled"}
RAY_JOBS = 2  # one job per node: each declares 1 CPU, each node has 1
#: Frames of this file's long jobs: twice the other service tests' (a job of 120 frames ended
#: before the lost-node test could kill its node). They are killed or cancelled mid-run.
RAY_LONG_FRAMES = 240


@pytest.fixture(scope="module", name="long_zip")
def ray_long_zip(synthetic_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """RAY_LONG_FRAMES frames (the rendered ones back and forth, JPEG)."""
    seq = ping_pong_sequence(
        synthetic_dir, tmp_path_factory.mktemp("ray") / "long", RAY_LONG_FRAMES
    )
    return zip_folder(seq, top="long_sequence")


@pytest.fixture(scope="module", name="cluster")
def cluster_fixture() -> Iterator[LocalRayCluster]:
    with LocalRayCluster(head_cpus=1, worker_cpus=1, worker_nodes=1) as cluster:
        yield cluster


@pytest.fixture(scope="module", name="ray_service")
def ray_service_fixture(
    cluster: LocalRayCluster, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServiceProcess]:
    env = {
        **cluster.env,
        "VSLAM_EXECUTOR": "ray",
        "VSLAM_RAY_NUM_CPUS": "1",
        "VSLAM_RAY_MAX_JOBS": str(RAY_JOBS),
        "VSLAM_MAX_ATTEMPTS": "2",
        "VSLAM_CANCEL_GRACE_S": "5",
    }
    svc = ServiceProcess(tmp_path_factory.mktemp("ray") / "data", workers=RAY_JOBS, env=env)
    svc.start(timeout=180)
    yield svc
    svc.stop()


def _run_to_end(svc: ServiceProcess, data: bytes, options: dict) -> tuple[dict, list[dict]]:
    with svc.client(trust_env=False) as client:
        r = submit(client, data, options)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        with ws_connect(f"{svc.ws_url}/v1/jobs/{job_id}/events") as ws:
            events = list(ws_messages(ws, timeout=300))
        return wait_state(client, job_id, TERMINAL, timeout=60), events


def _trajectory(svc: ServiceProcess, job_id: str) -> np.ndarray:
    with svc.client(trust_env=False) as client:
        r = client.get(f"/v1/jobs/{job_id}/trajectory", params={"format": "tum"})
        assert r.status_code == 200, r.text
    return np.loadtxt(r.text.splitlines(), comments="#")


def test_a_job_on_ray_gives_the_local_executors_results_and_events(
    ray_service: ServiceProcess, synthetic_zip: bytes, tmp_path: Path
) -> None:
    local = ServiceProcess(tmp_path / "local", workers=1, env={"VSLAM_LIVE_VIEWER": "false"})
    local.start()
    try:
        options = {"sync_backend": True}  # deterministic, so both must agree to rounding
        local_job, local_events = _run_to_end(local, synthetic_zip, options)
        ray_job, ray_events = _run_to_end(ray_service, synthetic_zip, options)
        assert local_job["state"] == ray_job["state"] == "succeeded", (local_job, ray_job)
        ours, theirs = _trajectory(ray_service, ray_job["id"]), _trajectory(local, local_job["id"])
        assert ours.shape == theirs.shape and ours.shape[0] == 30
        np.testing.assert_allclose(ours, theirs, atol=1e-9)
        assert ray_job["progress"]["frames_done"] == local_job["progress"]["frames_done"] == 30
        for key in ("keyframes", "landmarks", "lost_frames"):
            assert ray_job[key] == local_job[key], key
        with ray_service.client(trust_env=False) as client:
            names = client.get(f"/v1/jobs/{ray_job['id']}/results.zip")
            assert names.status_code == 200 and names.content[:2] == b"PK"
            summary = client.get(f"/v1/jobs/{ray_job['id']}/summary").json()
        assert summary["complete"] is True
    finally:
        local.stop()
    kinds, local_kinds = (
        Counter(e["type"] for e in ray_events),
        Counter(e["type"] for e in local_events),
    )
    for kind in ("pose", "keyframe", "map", "progress"):
        assert kinds[kind] == local_kinds[kind] > 0, (kind, kinds, local_kinds)
    placement = [e for e in ray_events if e["type"] == "placement"]
    assert placement and all(p == placement[0] for p in placement), placement  # may come twice
    assert placement[0]["executor"] == "ray" and placement[0]["node_ip"] == "127.0.0.2"
    assert placement[0]["pid"] > 0
    assert ray_events[-1]["type"] == "state" and ray_events[-1]["job"]["state"] == "succeeded"


def test_a_killed_ray_worker_retries_then_fails_the_job_and_the_next_job_runs(
    ray_service: ServiceProcess, long_zip: bytes, synthetic_zip: bytes
) -> None:
    with ray_service.client(trust_env=False) as client:
        job_id = submit_long(client, long_zip).json()["id"]
        with ws_connect(f"{ray_service.ws_url}/v1/jobs/{job_id}/events") as ws:
            for attempt in (1, 2):
                pid = None
                for event in ws_messages(ws, timeout=120):
                    if event["type"] == "placement":
                        pid = event["pid"]
                    if event["type"] == "progress" and pid is not None:
                        break
                assert pid is not None, f"no placement event in attempt {attempt}"
                assert get_job(client, job_id)["attempt"] == attempt
                os.kill(pid, signal.SIGKILL)
            job = wait_state(client, job_id, TERMINAL, timeout=60)
        assert job["state"] == "failed", job
        assert job["error"] == ("the Ray worker process running the job died (attempt 2 of 2)"), (
            job["error"]
        )
        assert client.get(f"/v1/jobs/{job_id}/results.zip").status_code in (404, 409)
        folder = ray_service.data_dir / "jobs" / job_id
        wait_for(lambda: not folder.exists(), 60, "the failed job's folder to go")
        after = submit(client, synthetic_zip, {"sync_backend": True}).json()["id"]
        assert wait_state(client, after, TERMINAL, timeout=180)["state"] == "succeeded"


def test_cancel_stops_a_running_ray_task_and_a_queued_job(
    ray_service: ServiceProcess, long_zip: bytes
) -> None:
    with ray_service.client(trust_env=False) as client:
        running = [submit_long(client, long_zip).json()["id"] for _ in range(RAY_JOBS)]
        queued = submit_long(client, long_zip).json()["id"]
        for job_id in running:
            wait_running(client, job_id)
        assert get_job(client, queued)["state"] == "queued"
        assert client.post(f"/v1/jobs/{queued}/cancel").status_code == 200
        for job_id in running:
            assert client.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
        for job_id in running:
            job = wait_state(client, job_id, TERMINAL, timeout=90)
            assert job["state"] == "canceled", job
            assert job["progress"]["frames_done"] < RAY_LONG_FRAMES
        assert get_job(client, queued)["state"] == "canceled"
        # The slots are free again: a new job runs.
        again = submit_long(client, long_zip).json()["id"]
        wait_running(client, again)
        assert client.post(f"/v1/jobs/{again}/cancel").status_code == 202
        assert wait_state(client, again, TERMINAL, timeout=90)["state"] == "canceled"


def test_a_lost_node_re_queues_its_job_which_then_succeeds_on_the_other(
    cluster: LocalRayCluster, ray_service: ServiceProcess, long_zip: bytes
) -> None:
    """The worker node is killed (its `ray start` process group, raylet and workers) while it
    runs a job: the job is re-queued (attempt 2) and succeeds on the head (whose own job is
    canceled to make room); the node is then started again for the tests after this one."""
    with ray_service.client(trust_env=False) as client:
        ids = [submit_long(client, long_zip).json()["id"] for _ in range(RAY_JOBS)]
        placements: dict[str, dict] = {}
        for job_id in ids:
            with ws_connect(f"{ray_service.ws_url}/v1/jobs/{job_id}/events") as ws:
                for event in ws_messages(ws, timeout=120):
                    if event["type"] == "placement":
                        placements[job_id] = event
                        break
            wait_running(client, job_id)
        head_node = cluster.head_node_id()
        on_worker = [j for j, p in placements.items() if p["node_id"] != head_node]
        assert len(on_worker) == 1, placements  # one job per node: 1 CPU each
        os.killpg(cluster.workers[0].pid, signal.SIGKILL)
        cluster.workers[0].wait(timeout=30)
        # The head's own job is not the point: cancel it to give the head to the re-run.
        on_head = next(j for j in ids if j != on_worker[0])
        client.post(f"/v1/jobs/{on_head}/cancel")
        job = wait_state(client, on_worker[0], TERMINAL, timeout=100)
        assert job["state"] == "succeeded", job
        assert job["attempt"] == 2, job
        assert job["progress"]["frames_done"] == RAY_LONG_FRAMES
    cluster.workers.pop(0)
    cluster.add_worker()
    wait_for(lambda: cluster.nodes_alive() == 2, 120, "the worker node to rejoin", interval=1)


def test_serve_with_an_unreachable_cluster_exits_with_a_clear_error(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VSLAM_", "RAY_"))}
    env.update(VSLAM_EXECUTOR="ray", VSLAM_RAY_ADDRESS=f"127.0.0.2:{free_port()}")
    cmd = [sys.executable, "-m", "vslam.cli", "serve", "--port", "0"]
    cmd += ["--data-dir", str(tmp_path / "data")]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out
    assert "no Ray cluster answers at 127.0.0.2:" in out.stderr
    assert "Traceback" not in out.stderr


def test_without_ray_installed_the_executor_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from vslam.cluster import ray_adapter

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ray_adapter.RayUnavailable, match=r"pip install 'vslam\[ray\]'"):
        ray_adapter.connect("auto")


def test_the_compose_file_runs_the_api_beside_a_ray_head_and_workers() -> None:
    import yaml

    from server.settings import Settings

    root = Path(__file__).resolve().parents[1]
    text = (root / "docker" / "compose.yaml").read_text()
    services = yaml.safe_load(text)["services"]
    assert {"ray-head", "ray-worker", "vslam"} <= set(services)
    head = " ".join(services["ray-head"]["command"])
    assert "ray start --head --block --port=6379" in head
    assert "--address=ray-head:6379" in services["ray-worker"]["command"]
    api = services["vslam"]
    assert "ray start --address=ray-head:6379 --num-cpus=0" in " ".join(api["command"])
    fields = set(Settings.model_fields)
    for name in api["environment"]:
        if name.startswith("VSLAM_") and name != "VSLAM_PUBLISH":
            assert name.removeprefix("VSLAM_").lower() in fields, name
    for service in ("ray-head", "ray-worker", "vslam"):
        environment = services[service]["environment"]
        assert environment["RAY_AUTH_MODE"] == "token", service
        assert environment["RAY_AUTH_TOKEN"].startswith("${RAY_AUTH_TOKEN:?"), service
    assert services["vslam"]["environment"]["VSLAM_EXECUTOR"].startswith("${VSLAM_EXECUTOR:-ray")


def test_a_task_that_ignores_cancel_is_forced_after_the_grace_period(
    cluster: LocalRayCluster, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The Ray job manager in this process, its job a task that ignores `ray.cancel`'s
    interrupt: `ray.cancel(force=True)` kills it once `cancel_grace_s` has passed."""
    from ray_helpers import run_stubborn_job

    from server.db import JobStore
    from server.events import EventHub
    from server.ray_jobs import RayJobManager
    from server.settings import Settings
    from vslam.cluster import ray_adapter

    for name, value in cluster.env.items():
        monkeypatch.setenv(name, value)
    settings = Settings(
        data_dir=tmp_path / "data", executor="ray", cancel_grace_s=1.0, ray_max_jobs=1
    )
    settings.jobs_dir.mkdir(parents=True)
    store = JobStore(settings.db_path)
    manager = RayJobManager(settings, store, EventHub())
    manager.start()
    try:
        manager._remote = ray_adapter.remote(run_stubborn_job, 1, 100)
        folder = settings.jobs_dir / "stubborn" / "sequence" / "seq"
        folder.mkdir(parents=True)
        (folder / "times.txt").write_text("0.0\n")
        store.create(
            "stubborn",
            name="s.zip",
            layout="folder",
            preset="synthetic",
            options={},
            sequence_path="sequence/seq",
            frames_total=1,
            input_bytes=4,
            input_files=1,
            ignored_files=0,
        )
        manager.wake()
        placement = wait_for(lambda: manager.placement("stubborn"), 60, "the task to start")
        pid = placement["pid"]
        t0 = time.monotonic()
        assert manager.cancel("stubborn") == "requested"
        wait_for(lambda: store.get("stubborn")["state"] == "canceled", 30, "the cancel")
        waited = time.monotonic() - t0
        assert waited >= settings.cancel_grace_s, waited  # the interrupt alone did not stop it
        wait_for(lambda: not pid_alive(pid), 10, "the stubborn worker process to be killed")
        assert manager.placement("stubborn") is None  # its slot is free
    finally:
        manager.stop()
        store.close()


def test_the_event_relay_lives_on_the_drivers_node(
    cluster: LocalRayCluster, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The relay is a mailbox of the API's process: it must not land on another node, whose
    loss would take every job's events with it (it did, with a soft node affinity, on a fresh
    cluster: the lost-node test then never saw its job again)."""
    from ray_helpers import NodeProbe

    from vslam.cluster import ray_adapter

    for name, value in cluster.env.items():
        monkeypatch.setenv(name, value)
    ray = ray_adapter.connect(cluster.address, cluster.env["VSLAM_RAY_NODE_IP"])
    try:
        driver_node = ray.get_runtime_context().get_node_id()
        probes = [ray_adapter.local_actor(NodeProbe) for _ in range(6)]
        nodes = ray.get([p.node_id.remote() for p in probes], timeout=120)
        assert nodes == [driver_node] * len(probes), (driver_node, nodes)
    finally:
        ray_adapter.shutdown()
