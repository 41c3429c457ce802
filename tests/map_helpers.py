"""A real SLAM map for the map-reuse tests: a `SlamMap` built through its public API from a
finished run (keyframe poses, observations and landmark positions) with upright ORB descriptors
computed at the observed pixels in the real images, and a run folder holding it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vslam.frames import StereoSequence
from vslam.frontend.descriptors import OrbDescriber
from vslam.map import MapKeyframe, SlamMap
from vslam.map.codec import SLAM_ENTRIES
from vslam.outputs import write_outputs
from vslam.pipeline import PipelineResult

#: Every this-many-th observation is made monocular (NaN uR), so the files carry both kinds.
MONOCULAR_EVERY = 7


def slam_map_of(result: PipelineResult, seq: StereoSequence) -> SlamMap:
    """The SlamMap of `result`: its keyframes in order, each with its observations, their ORB
    descriptors in the keyframe's left image, and the landmarks it was first to observe."""
    describer = OrbDescriber()
    position = dict(zip(result.landmark_ids.tolist(), result.landmarks, strict=True))
    slam_map = SlamMap()
    frame_ids = sorted(result.keyframe_observations)
    for row, frame in zip(result.keyframe_indices.tolist(), frame_ids, strict=True):
        ids, meas = result.keyframe_observations[frame]
        ids = np.asarray(ids, np.int64).copy()
        meas = np.asarray(meas, np.float64).copy()
        meas[::MONOCULAR_EVERY, 1] = np.nan
        image = seq.frame(frame).left
        new = {
            i: position[i] for i in ids.tolist() if i in position and i not in slam_map.landmarks
        }
        keyframe = MapKeyframe(
            id=frame,
            timestamp=float(result.timestamps[row]),
            world_from_cam=result.world_from_cam[row].copy(),
            landmark_ids=ids,
            measurements=meas,
            descriptors=describer.compute(image, meas[:, [0, 2]]),
        )
        slam_map.add_keyframe(keyframe, new_landmarks=new)
    return slam_map


def with_slam_map(result: PipelineResult, slam_map: SlamMap | None) -> PipelineResult:
    """A copy of `result` that carries `slam_map` (None: a run that kept no map)."""
    import dataclasses

    return dataclasses.replace(result, slam_map=slam_map)


def write_map_run(result: PipelineResult, seq: StereoSequence, out: Path) -> Path:
    """What `vslam run` leaves in `out` once the pipeline keeps its map: every output file, and
    a version-2 map.npz holding `result` with its SlamMap. Returns `out`."""
    extra = {"sequence": "seq", "layout": "folder", "preset": "synthetic", "backend": True}
    full = with_slam_map(result, slam_map_of(result, seq))
    write_outputs(full, out, groundtruth=seq.groundtruth, extra=extra)
    return out


def write_version_1(src: Path, dest: Path) -> Path:
    """The map file `src` (version 2) as a version-1 writer left it, written to `dest`: version
    2 is version 1 plus the slam_* entries and the `slam_map` metadata, so dropping those gives
    the older file."""
    with np.load(src) as z:
        data = {k: z[k] for k in z.files if k not in SLAM_ENTRIES}
    meta = json.loads(data["meta"].tobytes().decode())
    meta["format_version"] = 1
    del meta["slam_map"]
    data["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    data["format_version"] = np.asarray(1, np.int64)
    dest.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(dest, **data)
    return dest
