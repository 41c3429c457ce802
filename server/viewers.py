"""Browser viewers for finished jobs: one viser server per job, at most a few at once (LRU)."""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


class ViewerRegistry:
    """Starts `vslam.viewer.replay_viewer` for a job's results on demand and caches it.

    Viewers bind to `host` (loopback by default: viser has no authentication, so exposing it is
    a deliberate setting) on a free port; the least recently used one is closed beyond `limit`.
    """

    def __init__(self, host: str = "127.0.0.1", limit: int = 4) -> None:
        self.host = host
        self.limit = max(1, limit)
        self._viewers: OrderedDict[str, Any] = OrderedDict()
        self._lock = threading.Lock()

    def url_for(self, job_id: str, results_dir: Path) -> str:
        """URL of the viewer showing `results_dir`; starts it on first use."""
        from vslam.viewer import replay_viewer

        with self._lock:
            viewer = self._viewers.get(job_id)
            if viewer is not None:
                self._viewers.move_to_end(job_id)
                return str(viewer.url)
            viewer = replay_viewer(results_dir, host=self.host, port=0)
            self._viewers[job_id] = viewer
            while len(self._viewers) > self.limit:
                old_id, old = self._viewers.popitem(last=False)
                log.info("closing the viewer of job %s (limit %d)", old_id, self.limit)
                old.close()
            log.info("viewer for job %s at %s", job_id, viewer.url)
            return str(viewer.url)

    def close(self, job_id: str) -> None:
        with self._lock:
            viewer = self._viewers.pop(job_id, None)
        if viewer is not None:
            viewer.close()

    def close_all(self) -> None:
        with self._lock:
            viewers = list(self._viewers.values())
            self._viewers.clear()
        for viewer in viewers:
            viewer.close()
