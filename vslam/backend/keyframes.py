"""Keyframes: their order and clock, the estimates of those that left the window, and the
refinement of a new keyframe's pose guess against the solved map."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from gtsam.symbol_shorthand import X
from numpy.typing import NDArray

from vslam.backend.config import BackendConfig
from vslam.backend.landmarks import LandmarkBook
from vslam.backend.solver import Solver
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.gtsam_adapter import matrix_from_pose3
from vslam.geometry.resection import refine_pose, stereo_residuals
from vslam.geometry.se3 import invert_se3
from vslam.types import FloatArray


class KeyframeBook:
    """Keyframe ids and what the back end knows of each.

    Attributes:
        order: every keyframe id added, in order (ids increase).
        clock: id -> fixed-lag clock (the keyframe's ordinal: the window counts keyframes).
        in_graph: ids that reached the solver (as of the last update).
        frozen: world_from_cam (4, 4) of keyframes marginalised out of the fixed-lag window.
        links: measurements of already known landmarks each keyframe had when it was added.
        removed: measurements of each that the outlier test has removed since.
        last_timestamp: the newest caller timestamp (s), to refuse one that goes back.
    """

    def __init__(self) -> None:
        self.order: list[int] = []
        self.clock: dict[int, float] = {}
        self.in_graph: set[int] = set()
        self.frozen: dict[int, FloatArray] = {}
        self.links: dict[int, int] = {}
        self.removed: dict[int, int] = {}
        self.last_timestamp = -math.inf

    def check_id(self, kf_id: int) -> None:
        """Refuse (ValueError) an id that was added already or does not increase."""
        if kf_id in self.clock:
            raise ValueError(f"keyframe {kf_id} was already added")
        if self.order and kf_id <= self.order[-1]:
            raise ValueError(f"keyframe ids must increase: {kf_id} after {self.order[-1]}")

    def check_timestamp(self, kf_id: int, timestamp: float | None) -> None:
        """Refuse (ValueError) a timestamp (s) that is not finite or goes back; record it."""
        if timestamp is None:
            return
        stamp = float(timestamp)
        if not math.isfinite(stamp) or stamp < self.last_timestamp:
            raise ValueError(
                f"keyframe {kf_id} timestamp {timestamp} must be finite and not before the "
                f"previous keyframe's ({self.last_timestamp})"
            )
        self.last_timestamp = stamp

    def append(self, kf_id: int) -> None:
        self.order.append(kf_id)
        self.clock[kf_id] = float(len(self.order) - 1)

    def previous_of(self, kf_id: int, present: set[int]) -> int | None:
        """The last keyframe before `kf_id` whose pose key X(k) is in `present`."""
        earlier = [k for k in self.order if k < kf_id and X(k) in present]
        return earlier[-1] if earlier else None

    @property
    def ids(self) -> list[int]:
        """Ids of every keyframe that reached the graph, in order."""
        return [k for k in self.order if k in self.in_graph or k in self.frozen]


def refine_pose_guess(
    config: BackendConfig,
    camera: StereoCamera | PinholeCamera,
    world_from_cam: FloatArray,
    points: list[FloatArray],
    rows: list[tuple[float, float, float]],
    only_if_poor: bool = False,
    fallback: FloatArray | None = None,
) -> FloatArray:
    """The pose guess refined against known landmarks (pose only, robust), or the guess itself
    when too few are seen or no refinement fits them better.

    With `only_if_poor`, a guess whose residuals are within `max_init_reprojection` (the gate
    sightings pass at staging) for at least half of the landmarks is kept as it is: iSAM2's
    own step places such a pose well, and the gate would refuse a poorer one's sightings.
    A guess that still fits fewer than half after its refinement is refined from `fallback`
    too (the previous keyframe's pose): a guess metres off is out of the refinement's reach,
    and left there it would drag what it is tied to.

    Args:
        config: the back end's configuration (pixel sigma, kernel, minimum observations).
        camera: the stereo rig, or a pinhole (monocular rows then have uR = NaN).
        world_from_cam: (4, 4) the guess.
        points: (N,) world positions (3,) of known landmarks seen by the keyframe.
        rows: (N,) their measurements (uL, uR, v) px, uR NaN for a monocular sighting.
        only_if_poor: refine only a guess that fits poorly.
        fallback: (4, 4) another start for the refinement, or None.
    """
    if len(points) < max(10, config.min_pose_observations):
        return world_from_cam
    pts, meas3 = np.asarray(points), np.asarray(rows)
    rig = camera if isinstance(camera, StereoCamera) else StereoCamera(camera, 1.0)
    delta = config.robust_k * config.pixel_sigma

    def residuals(pose: FloatArray) -> FloatArray:
        """(N,) largest absolute residual (px) of each sighting at `pose` (inf where none)."""
        res, _ = stereo_residuals(invert_se3(pose), pts, meas3, rig)
        return np.nan_to_num(np.abs(res), nan=np.inf).max(axis=1)

    def score(pose: FloatArray) -> tuple[float, int]:
        """Huber cost and inlier count (every residual within 3 deltas) of `pose`."""
        res, _ = stereo_residuals(invert_se3(pose), pts, meas3, rig)
        a = np.abs(res)
        inliers = int(np.sum(a.max(axis=1) <= 3 * delta))
        a = np.where(np.isfinite(a), a, 1e6)
        cost = np.sum(np.where(a <= delta, 0.5 * a * a, delta * (a - 0.5 * delta)))
        return float(cost), inliers

    gated_in = int(np.sum(residuals(world_from_cam) <= config.max_init_reprojection))
    if only_if_poor and 2 * gated_in >= len(pts):
        return world_from_cam  # the gate keeps most sightings: iSAM2's step places it
    best = world_from_cam
    best_cost, best_inliers = score(world_from_cam)
    for start in (world_from_cam, fallback):
        if start is None or (start is fallback and 2 * best_inliers >= len(pts)):
            continue
        refined = refine_pose(start, pts, meas3, rig, iterations=10, huber_delta=delta)
        if not np.isfinite(refined).all():
            continue
        cost, inliers = score(refined)
        # A lower cost alone is not enough: from a guess that puts the map behind the camera,
        # the cheapest pose can be one far away that sees every point at the image centre,
        # which fits none of them. A pose from the fallback must explain most sightings: on
        # a keyframe whose sightings are mostly wrong it could otherwise fit the wrong ones.
        enough = max(config.min_pose_observations, best_inliers)
        if start is fallback:
            enough = max(enough, (len(pts) + 1) // 2)
        if cost < best_cost and inliers >= enough:
            best, best_cost, best_inliers = refined, cost, inliers
    return best


def known_sightings(
    ids: NDArray[np.int64] | None,
    meas: FloatArray | None,
    stereo_rows: bool,
    position: Callable[[int], FloatArray | None],
) -> tuple[list[FloatArray], list[tuple[float, float, float]]]:
    """The (3,) positions and (uL, uR, v) rows of the finite sightings of known landmarks.

    `position(lid)` gives a known (solved or staged) landmark's position or None; monocular
    (u, v) sightings get uR = NaN."""
    points: list[FloatArray] = []
    rows: list[tuple[float, float, float]] = []
    if ids is None or meas is None:
        return points, rows
    for lid, z in zip(ids.tolist(), meas, strict=True):
        if not np.isfinite(z).all():
            continue
        pos = position(lid)
        if pos is None:
            continue
        points.append(pos)
        rows.append((z[0], z[1], z[2]) if stereo_rows else (z[0], np.nan, z[1]))
    return points, rows


def freeze_leaving_window(
    solver: Solver,
    keyframes: KeyframeBook,
    landmarks: LandmarkBook,
    kfs: tuple[int, ...],
    lag: int | None,
) -> int:
    """Record the estimates of the variables the fixed-lag smoother is about to marginalise
    when keyframes `kfs` enter a window of `lag` keyframes (None: full smoothing, nothing
    leaves); returns how many leave."""
    if not kfs or lag is None:
        return 0
    cutoff = max(keyframes.clock[k] for k in kfs) - float(lag)
    leaving = {int(k) for k, stamp in solver.timestamps().items() if stamp < cutoff}
    if not leaving:
        return 0
    for kf in list(keyframes.in_graph):
        if X(kf) in leaving:
            keyframes.frozen[kf] = matrix_from_pose3(solver.pose(X(kf)))
            keyframes.in_graph.discard(kf)
    for lid in list(landmarks.in_graph):
        key = landmarks.key(lid)
        if key in leaving and lid not in landmarks.stamp:
            landmarks.frozen[lid] = solver.point(key)
            landmarks.in_graph.discard(lid)
            # A later sighting starts a new variable: its counts start from zero.
            landmarks.stereo_count.pop(lid, None)
            landmarks.mono_count.pop(lid, None)
    return len(leaving)
