"""Response models of the API (they document the JSON in /docs) and the job-record serialiser."""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

from server.options import Calibration

JobState = Literal["queued", "running", "succeeded", "failed", "canceled"]
JobMode = Literal["slam", "sfm"]


class ErrorBody(BaseModel):
    detail: str = Field(description="What is wrong, naming the offending file when there is one.")
    code: str = Field(description="Stable machine-readable reason, e.g. `zip_bomb`.")


class Progress(BaseModel):
    frames_done: int = Field(
        description="SLAM: frames processed. SfM: images registered (set when the job ends)."
    )
    frames_total: int = Field(description="SLAM: frames to process. SfM: images uploaded.")
    fraction: float = Field(
        description="0..1. SLAM: frames_done / frames_total. SfM: overall progress over the "
        "stages (1.0 once the reconstruction has ended, whatever its outcome)."
    )


class Timing(BaseModel):
    queued_s: float | None = Field(description="Seconds from submission to start (or now).")
    run_s: float | None = Field(description="Seconds from start to end (or now).")


class JobOut(BaseModel):
    id: str
    owner: str = Field(description="Tenant (API key name) that submitted the job.")
    mode: JobMode = Field(description="'slam' (stereo sequence) or 'sfm' (monocular image set).")
    state: JobState
    results: Literal["complete", "partial"] | None = Field(
        description="'complete': the job succeeded and its results are downloadable. "
        "'partial': the job failed (an SfM job that did not register every image) but what it "
        "produced is kept and downloadable; its summary says complete=false. null: no results."
    )
    name: str | None = Field(description="File name of the uploaded zip.")
    layout: str | None
    preset: str | None
    options: dict[str, Any]
    created_at: str
    started_at: str | None
    finished_at: str | None
    progress: Progress
    stage: str | None = Field(
        description="SfM: the current stage, extract, match, map, write or done (null for SLAM)."
    )
    fps: float | None
    keyframes: int | None
    landmarks: int | None
    lost_frames: int | None
    loops: list[dict[str, Any]] | None = Field(
        description="SLAM jobs that succeeded: the loop closures of summary.json (query_frame, "
        "match_frame, inliers, fused, correction_m, correction_deg, keyframes_moved, update_ms, "
        "method); null before the job ends and for SfM jobs."
    )
    relocalization: dict[str, Any] | None = Field(
        description="SLAM jobs that succeeded: the relocalisation record of summary.json "
        "(attempts, successes [{frame, match_frame, inliers, attempts}], failures, "
        "failure_reasons, stayed_lost, lost_at_end); null before the job ends and for SfM jobs."
    )
    moving_objects: dict[str, Any] | None = Field(
        description="SLAM jobs that succeeded: the moving-object record of summary.json "
        "(frames_with_objects, tracks, per_track [{id, first_frame, last_frame, frames, "
        "mean_speed_mps, max_points}], per_frame [{frame, ids}]); every frame's objects are in "
        "`links.moving_objects`. null before the job ends and for SfM jobs."
    )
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
    owner: str = Field(description="Tenant (API key name) that created the session.")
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
    loops: int = Field(description="Loop closures so far (`loop_closed` messages).")
    relocalized: int = Field(description="Frames relocalised in the map so far.")
    moving_objects: int = Field(
        description="Distinct moving objects (track ids) seen so far (`moving_objects` messages)."
    )
    last_status: str | None
    last_pose: list[list[float]] | None
    error: str | None
    limit_reached: str | None = Field(
        None,
        description="Why the session takes no more frames (`VSLAM_SESSION_MAX_FRAMES` or "
        "`VSLAM_SESSION_MAX_MEMORY_MB` reached); its trajectory and map can still be "
        "downloaded. Null while it takes frames.",
    )
    queue_size: int
    links: dict[str, str]


def iso(ts: float | None) -> str | None:
    if ts is None:
        return None
    return datetime.fromtimestamp(ts, tz=UTC).isoformat(timespec="milliseconds")


def results_kind(job: dict[str, Any]) -> Literal["complete", "partial"] | None:
    """'complete' (succeeded), 'partial' (failed, partial results kept) or None (no results)."""
    if job["state"] == "succeeded":
        return "complete"
    if job["state"] == "failed" and job.get("partial_results"):
        return "partial"
    return None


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
    results = results_kind(job)
    if results is not None:
        if results == "complete" or done > 0:  # a partial SfM model with registered images
            links.update(trajectory=f"{base}/trajectory?format=tum", map=f"{base}/map.ply")
        links.update(summary=f"{base}/summary", results=f"{base}/results.zip")
        if (job.get("mode") or "slam") == "slam":
            links["moving_objects"] = f"{base}/moving_objects.json"
    summary = job.get("summary") if isinstance(job.get("summary"), dict) else {}
    fraction = job.get("fraction")
    if fraction is None:
        fraction = done / total if total else 0.0
    return {
        "id": job["id"],
        "owner": job["owner"],
        "mode": job.get("mode") or "slam",
        "state": job["state"],
        "results": results,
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
            "fraction": round(float(fraction), 4),
        },
        "stage": job.get("stage"),
        "fps": job["fps"],
        "keyframes": job["keyframes"],
        "landmarks": job["landmarks"],
        "lost_frames": job["lost_frames"],
        "loops": summary.get("loops"),
        "relocalization": summary.get("relocalization"),
        "moving_objects": summary.get("moving_objects"),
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
