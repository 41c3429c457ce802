"""Response models of the API (they document the JSON in /docs) and the job-record serialiser."""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

from server.options import Calibration

JobState = Literal["queued", "running", "succeeded", "failed", "canceled"]


class ErrorBody(BaseModel):
    detail: str = Field(description="What is wrong, naming the offending file when there is one.")
    code: str = Field(description="Stable machine-readable reason, e.g. `zip_bomb`.")


class Progress(BaseModel):
    frames_done: int
    frames_total: int
    fraction: float


class Timing(BaseModel):
    queued_s: float | None = Field(description="Seconds from submission to start (or now).")
    run_s: float | None = Field(description="Seconds from start to end (or now).")


class JobOut(BaseModel):
    id: str
    state: JobState
    name: str | None = Field(description="File name of the uploaded zip.")
    layout: str | None
    preset: str | None
    options: dict[str, Any]
    created_at: str
    started_at: str | None
    finished_at: str | None
    progress: Progress
    fps: float | None
    keyframes: int | None
    landmarks: int | None
    lost_frames: int | None
    timing: Timing
    error: str | None
    cancel_requested: bool
    attempt: int
    input: dict[str, int | None]
    links: dict[str, str]


class JobList(BaseModel):
    items: list[JobOut]
    total: int
    limit: int
    offset: int
    next_offset: int | None


class SessionOut(BaseModel):
    id: str
    state: Literal["starting", "ready", "streaming", "failed", "closed"]
    preset: str
    calibration: Calibration
    created_at: str
    streaming: bool
    frames_received: int
    frames_processed: int
    frames_dropped: int
    frames_failed: int
    keyframes: int
    landmarks: int
    last_status: str | None
    last_pose: list[list[float]] | None
    error: str | None
    queue_size: int
    links: dict[str, str]


def iso(ts: float | None) -> str | None:
    if ts is None:
        return None
    return datetime.fromtimestamp(ts, tz=UTC).isoformat(timespec="milliseconds")


def job_out(job: dict[str, Any]) -> dict[str, Any]:
    """The public JSON of a job record (see JobOut)."""
    now = time.time()
    created, started, finished = job["created_at"], job["started_at"], job["finished_at"]
    total = int(job["frames_total"] or 0)
    done = int(job["frames_done"] or 0)
    queued_s = (started or finished or now) - created
    run_s = None if started is None else (finished or now) - started
    base = f"/v1/jobs/{job['id']}"
    links = {"self": base, "events": f"{base}/events", "cancel": f"{base}/cancel"}
    if job["state"] == "succeeded":
        links.update(
            trajectory=f"{base}/trajectory?format=tum",
            map=f"{base}/map.ply",
            summary=f"{base}/summary",
            results=f"{base}/results.zip",
        )
    return {
        "id": job["id"],
        "state": job["state"],
        "name": job["name"],
        "layout": job["layout"],
        "preset": job["preset"],
        "options": job["options"],
        "created_at": iso(created),
        "started_at": iso(started),
        "finished_at": iso(finished),
        "progress": {
            "frames_done": done,
            "frames_total": total,
            "fraction": round(done / total, 4) if total else 0.0,
        },
        "fps": job["fps"],
        "keyframes": job["keyframes"],
        "landmarks": job["landmarks"],
        "lost_frames": job["lost_frames"],
        "timing": {
            "queued_s": round(max(queued_s, 0.0), 3),
            "run_s": None if run_s is None else round(max(run_s, 0.0), 3),
        },
        "error": job["error"],
        "cancel_requested": job["cancel_requested"],
        "attempt": job["attempt"],
        "input": {
            "bytes": job["input_bytes"],
            "files": job["input_files"],
            "ignored_files": job["ignored_files"],
        },
        "links": links,
    }
