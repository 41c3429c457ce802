"""Reporting the independently moving objects of a run: the `MovingObjects` event of a frame,
its JSON record, the run's compact summary of them and the `moving_objects.json` document.

The pipeline turns each `FrameResult.moving_objects` into a `MovingObjects` event
(`MoverReports`); the service, `summary.json`, `moving_objects.json` and the viewer all read the
same `moving_objects_record`, so every surface reports the same fields.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from vslam.frontend.mover_tracks import MovingObject
from vslam.frontend.result import FrameResult
from vslam.pipeline.events import MovingObjects

__all__ = [
    "MOVING_OBJECTS_FILE",
    "POINTS_PER_OBJECT",
    "MoverReports",
    "moving_objects_document",
    "moving_objects_record",
    "moving_objects_summary",
    "object_from_record",
    "object_record",
    "tracks_last_seen",
]

#: The output file with every frame's objects (next to summary.json).
MOVING_OBJECTS_FILE = "moving_objects.json"
#: Most points of one object in a record (an even subsample of its points): bounds the size of
#: a WebSocket message and of moving_objects.json while leaving the viewer enough to draw.
POINTS_PER_OBJECT = 64
#: Decimals of the coordinates in a record (0.1 mm).
_DECIMALS = 4


def _subsample(points: np.ndarray, limit: int) -> np.ndarray:
    """At most `limit` rows of (N, 3) `points`, evenly spread over them, in order."""
    if len(points) <= limit:
        return points
    keep = np.linspace(0, len(points) - 1, limit).round().astype(np.int64)
    return points[keep]


def object_record(obj: MovingObject, max_points: int = POINTS_PER_OBJECT) -> dict[str, Any]:
    """JSON-ready fields of one object: `MovingObject.as_dict()` (id, centroid, extent,
    velocity, num_points, age), `speed_mps` (norm of the velocity, m/s) and `points`: at most
    `max_points` of its world points (metres, [[x, y, z], ...]), evenly subsampled."""
    pts = np.asarray(obj.points, dtype=np.float64).reshape(-1, 3)
    pts = _subsample(pts[np.isfinite(pts).all(axis=1)], max(int(max_points), 0))
    record = obj.as_dict()
    record["speed_mps"] = round(float(np.linalg.norm(np.asarray(obj.velocity, float))), 6)
    record["points"] = np.round(pts, _DECIMALS).tolist()
    return record


def object_from_record(record: dict[str, Any]) -> MovingObject:
    """The `MovingObject` of an `object_record` (points: the record's subsample; no pixels).

    Raises:
        KeyError, TypeError, ValueError: the record is malformed.
    """
    pts = np.asarray(record.get("points") or np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
    vectors = [np.asarray(record[k], dtype=np.float64).reshape(3) for k in ("centroid", "extent")]
    return MovingObject(
        object_id=int(record["id"]),
        centroid=vectors[0],
        extent=vectors[1],
        velocity=np.asarray(record["velocity"], dtype=np.float64).reshape(3),
        num_points=int(record["num_points"]),
        points=pts,
        age=int(record.get("age", 0)),
    )


def tracks_last_seen(records: Iterable[dict[str, Any]]) -> list[MovingObject]:
    """Every track of a run's `moving_objects_record`s as last seen, in id order.

    Raises:
        KeyError, TypeError, ValueError: a record is malformed.
    """
    last: dict[int, dict[str, Any]] = {}
    for rec in records:
        for o in rec["objects"]:
            last[int(o["id"])] = o
    return [object_from_record(last[k]) for k in sorted(last)]


def moving_objects_record(
    event: MovingObjects, max_points: int = POINTS_PER_OBJECT
) -> dict[str, Any]:
    """JSON-ready fields of a `MovingObjects` event.

    Keys: index (frame index), timestamp (seconds), objects (one `object_record` each, in id
    order), ended (ids of the previous frame's objects that this frame does not have).
    """
    objects = sorted(event.objects, key=lambda o: int(o.object_id))
    return {
        "index": int(event.index),
        "timestamp": float(event.timestamp),
        "objects": [object_record(o, max_points) for o in objects],
        "ended": [int(i) for i in event.ended],
    }


class MoverReports:
    """The pipeline's side: one `MovingObjects` event per frame that has objects, and one for
    the frame after an object was last seen (naming it in `ended`)."""

    def __init__(self) -> None:
        self._previous: set[int] = set()

    def event(self, result: FrameResult, index: int) -> MovingObjects | None:
        """The event of `result` under frame index `index` (None when there is nothing to
        report: no object now and none in the previous frame)."""
        objects = tuple(result.moving_objects)
        ids = {int(o.object_id) for o in objects}
        ended = tuple(sorted(self._previous - ids))
        self._previous = ids
        if not objects and not ended:
            return None
        return MovingObjects(int(index), float(result.timestamp), objects, ended)


def moving_objects_summary(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The compact `moving_objects` record of summary.json from a run's `moving_objects_record`s.

    Keys:
        frames_with_objects: frames with at least one object.
        tracks: distinct object ids.
        per_track: one entry per id, in id order: id, first_frame, last_frame, frames (frames
            it was seen in), mean_speed_mps (mean of its speed over the frames after its
            first, where the velocity is known; null for a track seen once), max_points.
        per_frame: [{"frame": index, "ids": [...]}] for the frames with objects, in order.
    """
    tracks: dict[int, dict[str, Any]] = {}
    per_frame = []
    for rec in records:
        objects = rec.get("objects") or []
        if not objects:
            continue
        frame = int(rec["index"])
        per_frame.append({"frame": frame, "ids": [int(o["id"]) for o in objects]})
        for o in objects:
            t = tracks.setdefault(
                int(o["id"]), {"first": frame, "last": frame, "frames": 0, "speeds": [], "pts": 0}
            )
            t["first"], t["last"] = min(t["first"], frame), max(t["last"], frame)
            t["frames"] += 1
            t["pts"] = max(t["pts"], int(o["num_points"]))
            if int(o.get("age", 0)) > 0:
                t["speeds"].append(float(o["speed_mps"]))
    per_track = [
        {
            "id": oid,
            "first_frame": t["first"],
            "last_frame": t["last"],
            "frames": t["frames"],
            "mean_speed_mps": round(float(np.mean(t["speeds"])), 6) if t["speeds"] else None,
            "max_points": t["pts"],
        }
        for oid, t in sorted(tracks.items())
    ]
    return {
        "frames_with_objects": len(per_frame),
        "tracks": len(tracks),
        "per_track": per_track,
        "per_frame": per_frame,
    }


def moving_objects_document(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """What moving_objects.json holds: {"points_per_object": cap, "frames": the run's
    `moving_objects_record`s in frame order (frames without objects are left out, except the
    one reporting a track's end)}."""
    return {"points_per_object": POINTS_PER_OBJECT, "frames": list(records)}
