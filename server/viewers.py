"""Browser viewers for finished jobs: one viser server per job, at most a few at once, and a few
per tenant (the tenant's least recently used one is closed beyond; a tenant never closes
another tenant's viewer: when the server's limit is reached, `ViewerLimit`)."""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


class ViewerLimit(RuntimeError):
    """The server has `limit` viewers open, none of them the tenant's (nothing to close)."""


class ViewerRegistry:
    """Starts `vslam.viewer.replay_viewer` for a job's results on demand and caches it.

    Viewers bind to `host` (loopback by default: viser has no authentication, so exposing it is
    a deliberate setting) on a free port. A tenant has at most `per_tenant` open (its least
    recently used one is closed beyond), the server at most `limit`: at that limit a tenant's
    new viewer replaces its own least recently used one, and a tenant with none open gets
    `ViewerLimit`.
    """

    def __init__(self, host: str = "127.0.0.1", limit: int = 4, per_tenant: int = 2) -> None:
        self.host = host
        self.limit = max(1, limit)
        self.per_tenant = max(1, min(per_tenant, self.limit))
        self._viewers: OrderedDict[str, tuple[str, Any]] = OrderedDict()  # id -> (owner, viewer)
        self._lock = threading.Lock()

    def _oldest_of(self, owner: str) -> str | None:
        return next((job for job, (o, _) in self._viewers.items() if o == owner), None)

    def url_for(self, job_id: str, results_dir: Path, owner: str = "admin") -> str:
        """URL of the viewer showing `results_dir` (a job of tenant `owner`); starts it on
        first use.

        Raises:
            ViewerLimit: the server's limit is reached and `owner` has no viewer to give up.
        """
        from vslam.viewer import replay_viewer

        with self._lock:
            entry = self._viewers.get(job_id)
            if entry is not None:
                self._viewers.move_to_end(job_id)
                return str(entry[1].url)
            mine = sum(1 for o, _ in self._viewers.values() if o == owner)
            if not mine and len(self._viewers) >= self.limit:
                raise ViewerLimit(
                    "the server has as many job viewers open as it allows; try again later"
                )
            viewer = replay_viewer(results_dir, host=self.host, port=0)
            self._viewers[job_id] = (owner, viewer)
            mine += 1
            while mine > self.per_tenant or len(self._viewers) > self.limit:
                old_id = self._oldest_of(owner)
                assert old_id is not None  # the new viewer is the tenant's
                _, old = self._viewers.pop(old_id)
                mine -= 1
                log.info("closing the viewer of job %s (tenant %s's limit)", old_id, owner)
                old.close()
            log.info("viewer for job %s at %s", job_id, viewer.url)
            return str(viewer.url)

    def close(self, job_id: str) -> None:
        with self._lock:
            entry = self._viewers.pop(job_id, None)
        if entry is not None:
            entry[1].close()

    def close_all(self) -> None:
        with self._lock:
            viewers = [viewer for _, viewer in self._viewers.values()]
            self._viewers.clear()
        for viewer in viewers:
            viewer.close()
