"""Replaying a finished run folder (what `vslam run` / `write_outputs` wrote) in the viewer."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam.frontend.mover_tracks import MovingObject
from vslam.geometry.camera import StereoCamera
from vslam.io import SequenceError, nearest_timestamps, open_sequence, read_ply, read_tum
from vslam.mapio import MAP_FILENAME, MapFormatError, load_map
from vslam.pipeline.movers import MOVING_OBJECTS_FILE, tracks_last_seen
from vslam.types import FloatArray
from vslam.viewer.config import ViewerConfig
from vslam.viewer.timeline import ReplayTimeline
from vslam.viewer.uncertainty import show_uncertainty
from vslam.viewer.viewer import SlamViewer

log = logging.getLogger(__name__)

TIMESTAMP_TOL_S = 1e-4


@dataclass(frozen=True)
class RunRecord:
    """A finished run read back from its output folder.

    Attributes:
        frame_indices: (N,) frame index of each trajectory row (0..N-1).
        timestamps: (N,) seconds. world_from_cam: (N, 4, 4) poses.
        keyframe_indices: (K,) frame indices of the keyframes.
        landmarks: (L, 3) metres. landmark_grey: (L,) uint8 grey levels, or None.
        summary: summary.json contents ({} when absent).
        groundtruth: (M, 4, 4) per frame index from the run's sequence, or None.
        camera: the sequence's calibration, or None.
        last_image: (frame index, (H, W) uint8 left image) of the last frame, or None.
        loops: (query, match) keyframe rows of the loop closures in summary.json.
        relocalized: (frame, match keyframe) rows of the relocalised frames in summary.json.
        moving_objects: every moving object of moving_objects.json as last seen ([] without
            the file).
        keyframe_covariances: {frame index: (6, 6)} marginal covariances from map.npz ({}
            without the file or the entry).
    """

    frame_indices: NDArray[np.int64]
    timestamps: FloatArray
    world_from_cam: FloatArray
    keyframe_indices: NDArray[np.int64]
    landmarks: FloatArray
    landmark_grey: NDArray[np.uint8] | None
    summary: dict[str, Any]
    groundtruth: FloatArray | None
    camera: StereoCamera | None
    last_image: tuple[int, NDArray[np.uint8]] | None
    loops: list[tuple[int, int]]
    relocalized: list[tuple[int, int]]
    moving_objects: list[MovingObject]
    keyframe_covariances: dict[int, FloatArray]


def _read_movers(path: Path) -> list[MovingObject]:
    """Every track of a moving_objects.json as last seen ([] when the file is missing).

    Raises:
        ValueError: the file is not valid JSON or an entry is malformed (naming the file).
    """
    if not path.is_file():
        return []
    try:
        document = json.loads(path.read_text())
        return tracks_last_seen(document["frames"])
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"{path}: malformed moving objects ({exc!r})") from None


def _read_covariances(path: Path) -> dict[int, FloatArray]:
    """{frame index: (6, 6)} keyframe covariances of a run's map.npz ({} without one; a map
    that does not load is reported and skipped: the replay does not need it)."""
    if not path.is_file():
        return {}
    try:
        return load_map(path).result.keyframe_covariances
    except MapFormatError as exc:
        log.warning("%s: no keyframe uncertainty shown (%s)", path, exc)
        return {}


def _match_keyframes(timestamps: FloatArray, kf_timestamps: FloatArray, path: Path) -> np.ndarray:
    """Rows of `timestamps` nearest to each keyframe timestamp (ValueError if none is close)."""
    if not len(kf_timestamps):
        return np.zeros(0, np.int64)
    rows, gap = nearest_timestamps(timestamps, kf_timestamps)
    far = gap > TIMESTAMP_TOL_S
    if far.any():
        raise ValueError(
            f"{path}: {int(far.sum())} keyframe timestamps match no trajectory_tum.txt row"
        )
    return rows


def _open_run_sequence(summary: dict[str, Any], sequence: str | Path | None) -> Any:
    source = sequence if sequence is not None else summary.get("sequence")
    if not source:
        return None
    try:
        return open_sequence(Path(source))
    except (SequenceError, OSError, ValueError) as exc:
        log.warning("sequence %s not available for ground truth / images: %s", source, exc)
        return None


def summary_marks(summary: dict[str, Any]) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """(loop (query, match) pairs, relocalised (frame, match) pairs) of a summary.json, as rows
    of its trajectory (what `read_run` numbers the frames by); TypeError / ValueError when an
    entry is malformed.

    The summary names pipeline frame indices; the trajectory has no row for the frames before
    the map started (`uninitialized_frames`), so later frames move up by that many rows.
    """
    skipped = sorted(int(i) for i in summary.get("uninitialized_frames") or [])

    def row(frame: Any) -> int:
        return int(frame) - int(np.searchsorted(skipped, int(frame)))

    loops = [
        (row(lp["query_frame"]), row(lp["match_frame"]))
        for lp in summary.get("loops") or []
        if isinstance(lp, dict) and {"query_frame", "match_frame"} <= lp.keys()
    ]
    reloc = summary.get("relocalization") or {}
    relocalized = [
        (row(s["frame"]), row(s["match_frame"]))
        for s in reloc.get("successes") or []
        if isinstance(s, dict) and {"frame", "match_frame"} <= s.keys()
    ]
    return loops, relocalized


def read_run(output_dir: str | Path, sequence: str | Path | None = None) -> RunRecord:
    """Read a run folder: trajectory_tum.txt (required), keyframes_tum.txt, map.ply, summary.json,
    moving_objects.json.

    Ground truth, calibration and the last left image come from the run's sequence (the
    `sequence` argument, else summary.json's "sequence" entry) when it can still be opened.

    Raises:
        FileNotFoundError: the folder or trajectory_tum.txt is missing.
        ValueError: a file is malformed (the message names it).
    """
    out = Path(output_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: run folder does not exist")
    traj_path = out / "trajectory_tum.txt"
    if not traj_path.is_file():
        raise FileNotFoundError(f"{traj_path}: missing (is {out} the output folder of a run?)")
    traj = read_tum(traj_path)
    n = len(traj.poses)
    kf_path = out / "keyframes_tum.txt"
    if kf_path.is_file():
        kf_rows = _match_keyframes(traj.timestamps, read_tum(kf_path).timestamps, kf_path)
    else:
        log.warning("%s: missing; no keyframes shown", kf_path)
        kf_rows = np.zeros(0, np.int64)
    ply_path = out / "map.ply"
    landmarks, grey = np.zeros((0, 3)), None
    if ply_path.is_file():
        landmarks, colors = read_ply(ply_path)
        finite = np.isfinite(landmarks).all(axis=1)
        if not finite.all():
            log.warning("%s: %d non-finite point(s) not shown", ply_path, int((~finite).sum()))
            landmarks = landmarks[finite]
            colors = None if colors is None else colors[finite]
        if colors is not None:
            grey = colors.astype(np.float64).mean(axis=1).round().astype(np.uint8)
    else:
        log.warning("%s: missing; no points shown", ply_path)
    summary: dict[str, Any] = {}
    summary_path = out / "summary.json"
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{summary_path}: not valid JSON ({exc})") from None
    try:
        loops, relocalized = summary_marks(summary)
    except (TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"{summary_path}: malformed loops or relocalization ({exc})") from None
    movers = _read_movers(out / MOVING_OBJECTS_FILE)
    seq = _open_run_sequence(summary, sequence)
    groundtruth = camera = last_image = None
    if seq is not None:
        groundtruth = seq.groundtruth
        camera = seq.camera
        if 0 < n <= len(seq):
            try:
                last_image = (n - 1, seq.frame(n - 1).left)
            except (SequenceError, OSError, ValueError) as exc:
                log.warning("cannot read the last left image: %s", exc)
    return RunRecord(
        frame_indices=np.arange(n, dtype=np.int64),
        timestamps=traj.timestamps,
        world_from_cam=traj.poses,
        keyframe_indices=kf_rows,
        landmarks=landmarks,
        landmark_grey=grey,
        summary=summary,
        groundtruth=groundtruth,
        camera=camera,
        last_image=last_image,
        loops=loops,
        relocalized=relocalized,
        moving_objects=movers,
        keyframe_covariances=_read_covariances(out / MAP_FILENAME),
    )


def replay_viewer(
    output_dir: str | Path,
    host: str = "127.0.0.1",
    port: int = 8080,
    config: ViewerConfig | None = None,
    sequence: str | Path | None = None,
) -> SlamViewer:
    """Serve a finished run folder in a browser viewer; returns it already populated.

    Args:
        output_dir: folder written by `vslam run` / `write_outputs`.
        host, port: where to bind (override `config.host` / `config.port`); port 0 = any free.
        config: other viewer settings.
        sequence: the run's sequence folder, for ground truth and images (default: the one
            named in summary.json, when it still exists).
    Returns:
        A running SlamViewer (`.url`, `.close()`); the scene is complete when it returns.
    Raises:
        FileNotFoundError, ValueError: see `read_run`.
    """
    record = read_run(output_dir, sequence)
    cfg = (config or ViewerConfig()).with_(host=host, port=port)
    viewer = SlamViewer(cfg, camera=record.camera)
    try:
        lost = record.summary.get("lost_frames")
        viewer.load_run(
            record.frame_indices,
            record.world_from_cam,
            record.keyframe_indices,
            record.landmarks,
            record.landmark_grey,
            groundtruth=record.groundtruth,
            image=record.last_image,
            fps=record.summary.get("fps"),
            lost=len(lost) if isinstance(lost, list) else None,
        )
        viewer.add_marks(record.loops, record.relocalized)
        viewer.show_moving_objects(record.moving_objects)
        viewer.sync()
        if len(record.frame_indices) >= 2:
            viewer.timeline = ReplayTimeline(viewer, record.frame_indices, record.world_from_cam)
        show_uncertainty(
            viewer,
            record.frame_indices,
            record.world_from_cam,
            record.keyframe_indices,
            record.keyframe_covariances,
        )
    except BaseException:
        viewer.close()
        raise
    log.info(
        "replaying %s: %d frames, %d keyframes, %d points at %s",
        output_dir,
        len(record.frame_indices),
        len(record.keyframe_indices),
        len(record.landmarks),
        viewer.url,
    )
    return viewer
