"""A real local Ray cluster for tests and benchmarks: `ray start --head` and one more worker
node, both on the loopback address 127.0.0.2, with token authentication, started and stopped
by the caller.

127.0.0.2 rather than 127.0.0.1: Ray swaps 127.0.0.1 for the machine's network address (so
that other machines could join), while any other loopback address is kept as given, and all
traffic stays on this machine.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from service_helpers import free_port, pid_alive, wait_for

#: The loopback address the cluster's nodes and drivers use.
NODE_IP = "127.0.0.2"
#: What `LocalRayCluster.query` prints before its value.
_MARK = "vslam-query-result="


def ray_cli() -> str:
    """The `ray` command of this interpreter's environment."""
    path = Path(sys.executable).with_name("ray")
    return str(path) if path.exists() else (shutil.which("ray") or "ray")


class LocalRayCluster:
    """A head node and `worker_nodes` worker nodes (`ray start --block` processes).

    `env` holds what a driver of this cluster needs (address, token, node IP; the service's
    VSLAM_ settings included); it is also given to the nodes, so their workers import this
    checkout's code.
    """

    def __init__(self, head_cpus: int = 1, worker_cpus: int = 1, worker_nodes: int = 1) -> None:
        self.head_cpus = head_cpus
        self.worker_cpus = worker_cpus
        self.worker_count = worker_nodes
        self.port = 0
        # Short: Ray's socket paths must stay under the Unix limit of 107 characters.
        self.temp_dir = Path(tempfile.mkdtemp(prefix="vray", dir="/tmp"))
        self.token = secrets.token_hex(32)
        self.head: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []
        self.log_path = self.temp_dir / "nodes.log"

    @property
    def address(self) -> str:
        return f"{NODE_IP}:{self.port}"

    @property
    def env(self) -> dict[str, str]:
        """Environment of a process that joins the cluster (RAY_* plus VSLAM_RAY_*)."""
        return {
            "RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN": self.token,
            "RAY_USAGE_STATS_ENABLED": "0",
            "VSLAM_RAY_ADDRESS": self.address,
            "VSLAM_RAY_NODE_IP": NODE_IP,
        }

    def _node_env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(self.env)
        # The checkout's code, and this folder (Ray imports test-defined task functions).
        tests = Path(__file__).resolve().parent
        paths = (str(tests.parent), str(tests), env.get("PYTHONPATH"))
        env["PYTHONPATH"] = os.pathsep.join(p for p in paths if p)
        return env

    def _start_node(self, args: list[str]) -> subprocess.Popen:
        log = self.log_path.open("ab")
        try:
            return subprocess.Popen(
                [ray_cli(), "start", "--block", "--disable-usage-stats", *args],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=self._node_env(),
                start_new_session=True,
            )
        finally:
            log.close()

    def start(self, timeout: float = 120.0) -> LocalRayCluster:
        self.port = free_port()
        self.head = self._start_node(
            [
                "--head",
                f"--node-ip-address={NODE_IP}",
                f"--port={self.port}",
                f"--num-cpus={self.head_cpus}",
                "--include-dashboard=false",
                f"--temp-dir={self.temp_dir}",
            ]
        )
        wait_for(lambda: self.nodes_alive() >= 1, timeout, "the Ray head node", interval=0.5)
        for _ in range(self.worker_count):
            self.add_worker()
        wait_for(
            lambda: self.nodes_alive() >= 1 + self.worker_count,
            timeout,
            "the Ray worker node(s)",
            interval=0.5,
        )
        return self

    def add_worker(self) -> subprocess.Popen:
        proc = self._start_node(
            [
                f"--address={self.address}",
                f"--node-ip-address={NODE_IP}",
                f"--num-cpus={self.worker_cpus}",
            ]
        )
        self.workers.append(proc)
        return proc

    def query(self, expression: str) -> str | None:
        """`expression` evaluated in a short driver of this cluster (`ray` imported), as text;
        None when it failed or timed out. The value is printed behind a marker, since Ray may
        print lines of its own (a busy machine's "raylet has lagging heartbeats ...")."""
        code = (
            f"import ray; ray.init(address={self.address!r}, _node_ip_address={NODE_IP!r}, "
            f"logging_level='error'); print({_MARK!r} + str({expression}))"
        )
        try:
            out = subprocess.run(
                [sys.executable, "-c", code],
                env=self._node_env(),
                capture_output=True,
                text=True,
                timeout=60,
            )
        except subprocess.TimeoutExpired:
            return None
        values = [line[len(_MARK) :] for line in out.stdout.splitlines() if line.startswith(_MARK)]
        return values[-1] if out.returncode == 0 and values else None

    def nodes_alive(self) -> int:
        """Live nodes, as the GCS says."""
        if self.head is not None and self.head.poll() is not None:
            raise AssertionError(f"the Ray head exited with {self.head.returncode}:\n{self.log()}")
        count = self.query("sum(1 for n in ray.nodes() if n['Alive'])")
        return int(count) if count is not None else 0

    def head_node_id(self) -> str:
        node = self.query(
            "[n['NodeID'] for n in ray.nodes() "
            "if n['Alive'] and n['Resources'].get('node:__internal_head__')][0]"
        )
        assert node, "no live head node"
        return node

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-6000:]
        except OSError:
            return ""

    def stop(self) -> None:
        """Stop every node (SIGTERM to each `ray start --block`, which stops its processes;
        SIGKILL of their process groups after 20 s) and remove the temporary folder."""
        procs = [p for p in (*self.workers, self.head) if p is not None]
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 20
        for proc in procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            if proc.poll() is None:
                proc.wait(timeout=10)
        self.workers, self.head = [], None
        shutil.rmtree(self.temp_dir, ignore_errors=True)

    def __enter__(self) -> LocalRayCluster:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def ray_worker_pids() -> list[int]:
    """PIDs of Ray worker processes running a vslam task (`ray::` process titles)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if args.startswith("ray::run_") and pid_alive(int(entry.name)):
            pids.append(int(entry.name))
    return pids


def run_stubborn_job(
    task: dict, inputs: bytes, start_map: bytes | None, relay: object, log_level: str = "info"
) -> dict:
    """A stand-in for `server.workers.ray_task.run_ray_job` that ignores `ray.cancel`'s
    KeyboardInterrupt, as a job inside one long C++ call does: it reports where it runs, then
    sleeps for two minutes."""
    from vslam.cluster.ray_adapter import current_node

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    node_ip, node_id = current_node()
    message = ("placement", task["job_id"], task["attempt"], node_ip, node_id, os.getpid())
    relay.push.remote([message])  # type: ignore[attr-defined]
    time.sleep(120)
    return {"state": "succeeded", "error": None, "fields": {}, "results": None}


class NodeProbe:
    """A Ray actor that says which node it lives on."""

    def node_id(self) -> str:
        import ray

        return ray.get_runtime_context().get_node_id()
