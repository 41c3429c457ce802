"""The one module that talks to Ray: connecting to a cluster, remote functions with declared
resources, and what a failed task means.

Ray is an optional extra (`pip install "vslam[ray]"`); nothing imports it until `connect` or
`remote` is called. Inputs and results travel as bytes through Ray's object store (see
`vslam.cluster.archive`), so the nodes need no shared folder.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

log = logging.getLogger(__name__)

#: The Ray namespace vslam's drivers and actors use.
NAMESPACE = "vslam"
MiB = 1024 * 1024


class RayUnavailable(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached; the message says what to do."""


def import_ray() -> Any:
    """The `ray` module, or RayUnavailable when the extra is not installed."""
    try:
        import ray
    except ImportError:
        raise RayUnavailable(
            "Ray is not installed: install the extra with pip install 'vslam[ray]'"
        ) from None
    return ray


def connect(address: str, node_ip: str | None = None) -> Any:
    """Join the Ray cluster at `address` ("auto", "HOST:PORT" of the head's GCS) as a driver;
    returns the `ray` module. Calling it again in a connected process does nothing.

    `node_ip`: the IP of this machine's Ray node, when Ray cannot tell it (a node started with
    `ray start --node-ip-address`). The cluster's token, when it has token authentication, is
    Ray's own setting (`RAY_AUTH_TOKEN` or `ray get-auth-token`).

    Raises:
        RayUnavailable: Ray is missing, or no cluster answers at `address`.
    """
    ray = import_ray()
    if ray.is_initialized():
        return ray
    _check_reachable(address)
    kwargs: dict[str, Any] = {
        "address": address,
        "namespace": NAMESPACE,
        "logging_level": logging.WARNING,
        "log_to_driver": False,
    }
    if node_ip:
        kwargs["_node_ip_address"] = node_ip
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:
        raise RayUnavailable(
            f"cannot join the Ray cluster at {address!r}: {exc} (start one with "
            "`ray start --head`, and check the address and the cluster's auth token)"
        ) from None
    resources = ray.cluster_resources()
    log.info(
        "joined the Ray cluster at %s: %d node(s), %.0f CPU(s)",
        address,
        len([n for n in ray.nodes() if n.get("Alive")]),
        resources.get("CPU", 0.0),
    )
    return ray


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast when nothing listens at a HOST:PORT address (`ray.init` would retry for
    minutes)."""
    if address == "auto" or "://" in address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise RayUnavailable(f"Ray address {address!r} is not 'auto' or HOST:PORT")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise RayUnavailable(
            f"no Ray cluster answers at {address}: {exc.strerror or exc} (start one with "
            "`ray start --head`, or check VSLAM_RAY_ADDRESS)"
        ) from None


def current_node() -> tuple[str, str]:
    """(IP, id) of the Ray node this process runs on."""
    ray = import_ray()
    return ray.util.get_node_ip_address(), ray.get_runtime_context().get_node_id()


def shutdown() -> None:
    """Leave the cluster (nothing when not connected or Ray is missing)."""
    try:
        import ray
    except ImportError:
        return
    if ray.is_initialized():
        ray.shutdown()


def cluster_cpus() -> float:
    """The CPUs of the live nodes of the connected cluster."""
    return float(import_ray().cluster_resources().get("CPU", 0.0))


def largest_node() -> tuple[float, float]:
    """(CPUs, memory in MiB) of the biggest live node of the connected cluster: a task that
    declares more than that can never be scheduled."""
    nodes = [n.get("Resources", {}) for n in import_ray().nodes() if n.get("Alive")]
    return (
        max((float(r.get("CPU", 0.0)) for r in nodes), default=0.0),
        max((float(r.get("memory", 0.0)) / MiB for r in nodes), default=0.0),
    )


def task_location() -> str:
    """Where the calling Ray task runs: "ray node ID8 (IP) pid N" (call it inside a task)."""
    ip, node_id = current_node()
    return f"ray node {node_id[:8]} ({ip}) pid {os.getpid()}"


def remote(
    fn: Callable[..., Any], num_cpus: float, memory_mb: float, fresh_worker: bool = False
) -> Any:
    """`fn` as a Ray remote function that declares `num_cpus` and `memory_mb` MiB of memory
    and is never retried by Ray (callers count attempts themselves, so a job's record says
    how many it had). `fresh_worker`: every call gets a new worker process, so nothing a call
    leaves behind (one stopped by `ray.cancel`'s interrupt, say) reaches the next."""
    ray = import_ray()
    options: dict[str, Any] = {"max_calls": 1} if fresh_worker else {}
    return ray.remote(
        num_cpus=num_cpus,
        memory=int(memory_mb * MiB),
        max_retries=0,
        retry_exceptions=False,
        **options,
    )(fn)


def local_actor(cls: type, *args: Any) -> Any:
    """An instance of `cls` as a Ray actor on this driver's node, taking no CPU: a mailbox next
    to the process that reads it.

    The affinity is strict: with a soft one Ray may place the actor on another node even when
    this one has room (it did, on a fresh cluster), and the mailbox then dies with a node
    that has nothing to do with the driver, taking every later event with it.
    """
    ray = import_ray()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    node = ray.get_runtime_context().get_node_id()
    strategy = NodeAffinitySchedulingStrategy(node_id=node, soft=False)
    return ray.remote(num_cpus=0, scheduling_strategy=strategy)(cls).remote(*args)


@dataclass(frozen=True)
class TaskFailure:
    """Why a Ray task gave no result.

    kind: "canceled" (`ray.cancel`), "lost" (its worker process or node died, or its objects
    were lost: worth another attempt) or "error" (it raised).
    """

    kind: Literal["canceled", "lost", "error"]
    message: str


def task_failure(exc: BaseException) -> TaskFailure | None:
    """What a `ray.get` exception says about the task; None if it is not one of Ray's."""
    ray = import_ray()
    errors = ray.exceptions
    if isinstance(exc, errors.TaskCancelledError):
        return TaskFailure("canceled", "canceled")
    if isinstance(exc, errors.NodeDiedError):
        return TaskFailure("lost", f"the Ray node running the job was lost: {_first_line(exc)}")
    if isinstance(exc, errors.OutOfMemoryError):
        return TaskFailure("lost", f"Ray stopped the job for lack of memory: {_first_line(exc)}")
    if isinstance(exc, errors.WorkerCrashedError):
        return TaskFailure("lost", "the Ray worker process running the job died")
    if isinstance(exc, (errors.ObjectLostError, errors.RaySystemError)):
        return TaskFailure("lost", f"Ray lost the job: {_first_line(exc)}")
    if isinstance(exc, errors.RayTaskError):
        cause = exc.cause if isinstance(exc.cause, BaseException) else exc
        return TaskFailure("error", f"{type(cause).__name__}: {_first_line(cause)}")
    if isinstance(exc, errors.RayError):
        return TaskFailure("lost", f"{type(exc).__name__}: {_first_line(exc)}")
    return None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
