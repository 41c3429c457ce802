"""The live-session worker process: one `Pipeline` fed frame by frame (see `server.workers`)."""

from __future__ import annotations

import logging
import os
import tempfile
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from server.workers.common import event_payload, init_process, next_message

if TYPE_CHECKING:
    from vslam.geometry.camera import StereoCamera
    from vslam.pipeline import Pipeline

log = logging.getLogger(__name__)

#: Event messages sent to the stream besides the frame's own `pose` reply (before it).
FORWARDED = (
    "map",
    "keyframe",
    "lost",
    "loop_closed",
    "relocalized",
    "relocalization_failed",
    "moving_objects",
    "backend_restarted",
)


def _decode(data: bytes, what: str) -> np.ndarray:
    import cv2

    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
    except cv2.error as exc:  # e.g. over OPENCV_IO_MAX_IMAGE_PIXELS
        from vslam.io.base import decode_failure

        raise ValueError(f"{what} image cannot be decoded: {decode_failure(exc, data)}") from None
    if img is None or img.size == 0:
        raise ValueError(f"{what} image is not a decodable PNG or JPEG")
    return img


def _check_size(frame: int, left: np.ndarray, right: np.ndarray, width: int, height: int) -> None:
    """ValueError naming the client's `frame` id unless both grey images are `width` x
    `height` pixels (the pipeline's own check knows only its internal frame index)."""
    for side, img in (("left", left), ("right", right)):
        if img.shape != (height, width):
            raise ValueError(
                f"frame {frame}: {side} image size {img.shape[1]}x{img.shape[0]} differs from "
                f"the session's calibration, {width}x{height}"
            )


def _snapshot(pipeline: Any, what: str, processed: int) -> bytes:
    from vslam.io import trajectory_bytes, write_ply

    if processed == 0:
        poses = np.zeros((0, 4, 4))
        stamps = np.zeros(0)
        points = np.zeros((0, 3))
        grey = np.zeros(0, dtype=np.uint8)
    else:
        result = pipeline.finish(complete=False)
        poses, stamps = result.world_from_cam, result.timestamps
        finite = np.isfinite(result.landmarks).all(axis=1)
        points, grey = result.landmarks[finite], result.landmark_colors[finite]
    if what != "map":
        return trajectory_bytes(what, poses, stamps)  # ValueError for an unknown one
    with tempfile.TemporaryDirectory(prefix="vslam-session-") as tmp:
        path = Path(tmp) / "map.ply"
        write_ply(path, points, np.repeat(grey[:, None], 3, axis=1).astype(np.uint8))
        return path.read_bytes()


def session_worker_main(
    conn: Connection, calibration: dict[str, Any], options: dict[str, Any], log_level: str = "info"
) -> None:
    """Entry point of a live-session process (see the module docstring)."""
    init_process(log_level)
    parent = os.getppid()
    try:
        from server.options import Calibration, pipeline_config
        from vslam.pipeline import Pipeline

        camera = Calibration(**calibration).camera()
        pipeline = Pipeline(camera, pipeline_config(options, options.get("preset") or "default"))
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    # In parallel mode the back end starts in a process of its own: the session is ready when
    # it is (1-3 s of imports), so that the first frames' keyframes are mapped while they stream.
    if not pipeline.wait_ready():
        pipeline.close()
        conn.send(("error", "the back-end process did not start"))
        return
    events: list[dict[str, Any]] = []
    pipeline.subscribe(lambda ev: events.append(event_payload(ev) or {}))
    conn.send(("ready", os.getpid()))
    try:
        _serve(conn, parent, pipeline, camera, events)
    finally:
        pipeline.close()  # the back-end process, in parallel mode


def _serve(
    conn: Connection,
    parent: int,
    pipeline: Pipeline,
    camera: StereoCamera,
    events: list[dict[str, Any]],
) -> None:
    """Answer frame and snapshot messages until told to stop or the parent goes away."""
    from vslam.frames import StereoFrame

    processed = 0
    keyframes = 0
    landmarks = 0
    loops = 0
    relocalized = 0
    tracks: set[int] = set()  # ids of the moving objects seen so far
    last_t: float | None = None
    while True:
        message = next_message(conn, parent)
        if message is None or message[0] == "stop":
            return
        kind = message[0]
        try:
            if kind == "frame":
                _, seq, timestamp, left_bytes, right_bytes = message
                t0 = time.perf_counter()
                try:
                    left = _decode(left_bytes, "left")
                    right = _decode(right_bytes, "right")
                    _check_size(seq, left, right, camera.width, camera.height)
                    if last_t is not None and timestamp <= last_t:
                        raise ValueError(
                            f"timestamp {timestamp} is not after the previous frame's {last_t}"
                        )
                    frame = StereoFrame(
                        index=processed, timestamp=timestamp, left=left, right=right
                    )
                    t_decoded = time.perf_counter()
                    events.clear()
                    pipeline.process(frame)
                except ValueError as exc:
                    error = {"type": "error", "frame": seq, "error": str(exc)}
                    conn.send(("frame", {"reply": error, "events": []}))
                    continue
                processed += 1
                last_t = timestamp
                t1 = time.perf_counter()
                pose = next((e for e in events if e.get("type") == "pose"), None)
                extra = [e for e in events if e.get("type") in FORWARDED]
                keyframes += sum(1 for e in extra if e["type"] == "keyframe")
                landmarks += sum(e.get("new_landmarks", 0) for e in extra)
                loops += sum(1 for e in extra if e["type"] == "loop_closed")
                relocalized += sum(1 for e in extra if e["type"] == "relocalized")
                for e in extra:
                    if e["type"] == "moving_objects":
                        tracks.update(int(o["id"]) for o in e["objects"])
                reply = {
                    "type": "pose",
                    "frame": seq,
                    **(pose or {}),
                    "decode_ms": round(1e3 * (t_decoded - t0), 3),
                    "process_ms": round(1e3 * (t1 - t_decoded), 3),
                    "keyframes": keyframes,
                    "landmarks": landmarks,
                    "loops": loops,
                    "relocalized": relocalized,
                    "moving_objects": len(tracks),
                }
                conn.send(("frame", {"reply": reply, "events": extra}))
            elif kind == "snapshot":
                conn.send(("snapshot", _snapshot(pipeline, message[1], processed)))
        except (BrokenPipeError, EOFError, OSError):
            return
        except Exception as exc:  # a bug must not kill the session silently
            log.error("session worker: %s", traceback.format_exc())
            error = {"type": "error", "error": f"internal error: {type(exc).__name__}: {exc}"}
            try:
                if kind == "frame":
                    error["frame"] = message[1]
                    conn.send(("frame", {"reply": error, "events": []}))
                else:
                    conn.send(("error", error["error"]))
            except OSError:
                return
