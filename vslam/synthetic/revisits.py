"""Closed paths and front-end-like landmark ids for loop-closure tests and benchmarks.

A front end that tracks features frame to frame gives a landmark a new id whenever it loses the
track: after a gap, after a tracking loss, and when it comes back to a place it has seen. The
landmark-level scenes of `vslam.synthetic.scenes` give every physical point one id; `split_tracks`
turns them into the ids such a front end would report, and says which new id duplicates which
earlier one (the correspondences a loop detector should find).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from vslam.synthetic.scenes import FrameObservations, Scene
from vslam.types import FloatArray


def circle_path(num_keyframes: int, radius: float = 30.0) -> FloatArray:
    """(N, 4, 4) world_from_cam of a car-like camera driving once round a circle.

    The camera looks along the path (OpenCV axes: x right, y down, z forward), turning right;
    the world frame is the first camera's. The last pose is one step before the first, so the
    path closes on itself (a revisit of the start).

    Args:
        num_keyframes: N >= 3 poses, evenly spaced.
        radius: circle radius, metres.
    """
    if num_keyframes < 3 or not radius > 0:
        raise ValueError(f"circle_path needs >= 3 poses and a positive radius, got {num_keyframes}")
    theta = np.linspace(0.0, 2 * np.pi, num_keyframes, endpoint=False)
    poses = np.tile(np.eye(4), (num_keyframes, 1, 1))
    s, c = np.sin(theta), np.cos(theta)
    poses[:, :3, 0] = np.stack([c, np.zeros_like(c), -s], axis=1)  # right
    poses[:, :3, 1] = [0.0, 1.0, 0.0]  # down
    poses[:, :3, 2] = np.stack([s, np.zeros_like(s), c], axis=1)  # forward
    poses[:, :3, 3] = np.stack([radius * (1 - c), np.zeros_like(c), radius * s], axis=1)
    return poses


def split_tracks(
    scene: Scene, max_gap: int = 3, cuts: tuple[int, ...] = ()
) -> tuple[Scene, dict[int, int]]:
    """The scene with the landmark ids a frame-to-frame tracker would report.

    A landmark's sightings split into runs wherever `max_gap` or more keyframes in a row miss it,
    and at every keyframe index in `cuts` (a tracking loss: every track restarts there). The
    first run keeps the landmark's id; each later run gets a new id (above every scene id).

    Args:
        scene: the scene, one id per physical landmark.
        max_gap: keyframes a track may miss and continue.
        cuts: keyframe indices where every track restarts.
    Returns:
        The scene with renamed sightings (same poses, landmarks and measurements), and
        new id -> original id for every renamed run.
    """
    if max_gap < 1:
        raise ValueError(f"max_gap must be >= 1 keyframes, got {max_gap}")
    cut_set = set(cuts)
    next_id = len(scene.landmarks)
    last_seen: dict[int, int] = {}
    current: dict[int, int] = {}
    duplicates: dict[int, int] = {}
    frames: list[FrameObservations] = []
    for k, obs in enumerate(scene.frames):
        ids = obs.landmark_ids.copy()
        for i, lid in enumerate(obs.landmark_ids.tolist()):
            prev = last_seen.get(lid)
            if prev is not None and (k - prev > max_gap or any(prev < c <= k for c in cut_set)):
                current[lid] = next_id
                duplicates[next_id] = lid
                next_id += 1
            last_seen[lid] = k
            ids[i] = current.get(lid, lid)
        frames.append(replace(obs, landmark_ids=ids))
    return replace(scene, frames=frames), duplicates
