"""Geometric verification of a place candidate, and agreement over consecutive keyframes.

A place candidate from `vslam.map.places.PlaceDatabase` is only a hypothesis. `verify_place`
matches the query frame's descriptors to a candidate's map landmarks (OpenCV's brute-force
Hamming matcher, Lowe's ratio test, one query feature per landmark) and localises the query
against those landmarks with the front end's own robust stereo pose (P3P RANSAC on the left
image, then the stereo reprojection refinement of `vslam.geometry.resection`). It accepts the
place only with enough inliers, a large enough inlier fraction and a small reprojection error;
the pose is the query camera's pose in the map's world frame. Relocalisation uses the same call.

`ConsistencyGate` adds ORB-SLAM's temporal check for loops: a verified candidate group must be
seen again, overlapping, at the next `min_consecutive - 1` query keyframes before it counts.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frontend.config import FrontendConfig
from vslam.frontend.pose import estimate_pose
from vslam.geometry.camera import StereoCamera
from vslam.geometry.resection import stereo_residuals
from vslam.geometry.se3 import invert_se3
from vslam.map.places import PlaceConfig, check_descriptors
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = ["ConsistencyGate", "PlaceMatch", "match_descriptors", "verify_place"]


@dataclass(frozen=True)
class PlaceMatch:
    """A query frame localised against map landmarks.

    Attributes:
        world_from_cam: (4, 4) float64 pose of the query's left camera in the map's world frame.
        query_rows: (K,) int64 inlier rows of the query's features.
        map_ids: (K,) int64 landmark ids matched to them (same order).
        num_inliers: K.
        num_matches: descriptor matches that went into RANSAC.
        rms: RMS stereo reprojection error of the inliers at `world_from_cam`, px (over uL, v and
            uR where the query has a right match).
    """

    world_from_cam: FloatArray
    query_rows: NDArray[np.int64]
    map_ids: NDArray[np.int64]
    num_inliers: int
    num_matches: int
    rms: float


def match_descriptors(
    query_desc: np.ndarray, map_desc: np.ndarray, max_hamming: int, ratio: float
) -> NDArray[np.int64]:
    """Nearest-neighbour descriptor matches with Lowe's ratio test, one query row per map row.

    Args:
        query_desc: (N, 32) uint8. map_desc: (M, 32) uint8.
        max_hamming: largest accepted distance of a match, bits.
        ratio: best distance must be below `ratio` x the second best (a single map descriptor
            has no second best and passes).
    Returns:
        (K, 2) int64 (query row, map row) pairs by increasing query row; when several query
        rows pick the same map row only the closest is kept.
    """
    q = check_descriptors(query_desc, "query descriptors")
    m = check_descriptors(map_desc, "map descriptors")
    if len(q) == 0 or len(m) == 0:
        return np.zeros((0, 2), np.int64)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(q, m, k=2)
    rows: list[tuple[int, int, float]] = []
    for pair in knn:
        if not pair:
            continue
        best = pair[0]
        if best.distance > max_hamming:
            continue
        if len(pair) > 1 and best.distance >= ratio * pair[1].distance:
            continue
        rows.append((best.queryIdx, best.trainIdx, best.distance))
    if not rows:
        return np.zeros((0, 2), np.int64)
    arr = np.array(rows, dtype=np.float64)
    # Closest query row per map row (sort by distance, keep the first of each map row).
    order = np.lexsort((arr[:, 0], arr[:, 2]))
    _, first = np.unique(arr[order, 1], return_index=True)
    kept = arr[order[first], :2].astype(np.int64)
    return kept[np.argsort(kept[:, 0], kind="stable")]


def _reprojection_rms(
    world_from_cam: np.ndarray, points: np.ndarray, meas: np.ndarray, camera: StereoCamera
) -> float:
    """RMS over the measured components (uL, v, and uR where finite), px."""
    res, _ = stereo_residuals(invert_se3(world_from_cam), points, meas, camera)
    has_r = np.isfinite(meas[:, 1])
    total = float(np.sum(res[:, [0, 2]] ** 2) + np.sum(res[has_r, 1] ** 2))
    count = 2 * len(res) + int(has_r.sum())
    return float(np.sqrt(total / max(count, 1)))


def verify_place(
    camera: StereoCamera,
    query_meas: np.ndarray,
    query_desc: np.ndarray,
    map_ids: np.ndarray,
    map_points: np.ndarray,
    map_desc: np.ndarray,
    config: PlaceConfig | None = None,
    frontend: FrontendConfig | None = None,
) -> PlaceMatch | None:
    """Localise a query frame against map landmarks; None when the place does not hold.

    Args:
        camera: the rectified stereo camera of the query frame.
        query_meas: (N, 3) float64 (uL, uR, v) px of the query's features; NaN uR where there
            is no right-image match.
        query_desc: (N, 32) uint8 upright ORB descriptors of those features (left image).
        map_ids: (M,) int64 landmark ids.
        map_points: (M, 3) float64 landmark positions, metres, world frame.
        map_desc: (M, 32) uint8 landmark descriptors.
        config: `match_max_hamming`, `match_ratio`, `min_inliers`, `min_inlier_ratio`,
            `ransac_iterations`, `max_rms`.
        frontend: the RANSAC and refinement parameters of `vslam.frontend.pose.estimate_pose`
            (its `min_inliers` and `ransac_iterations` are replaced by `config`'s).
    Returns:
        `PlaceMatch`, or None (the reason is logged at debug level).
    Raises:
        ValueError: arrays of inconsistent shapes.
    """
    cfg = config or PlaceConfig()
    meas = np.asarray(query_meas, dtype=np.float64)
    ids = np.asarray(map_ids).reshape(-1).astype(np.int64)
    pts = np.asarray(map_points, dtype=np.float64)
    if meas.ndim != 2 or meas.shape[1] != 3 or len(meas) != len(query_desc):
        raise ValueError(
            f"query_meas must be (N, 3) with one row per descriptor, got {meas.shape} for "
            f"{len(query_desc)} descriptors"
        )
    if pts.shape != (len(ids), 3) or len(map_desc) != len(ids):
        raise ValueError(
            f"map_points must be (M, 3) and map_desc (M, 32) for M = {len(ids)} ids, got "
            f"{pts.shape} and {np.shape(map_desc)}"
        )
    pairs = match_descriptors(query_desc, map_desc, cfg.match_max_hamming, cfg.match_ratio)
    if len(pairs) < cfg.min_inliers:
        logger.debug(
            "place rejected: %d descriptor matches < min_inliers %d", len(pairs), cfg.min_inliers
        )
        return None
    fc = (frontend or FrontendConfig()).with_(
        min_inliers=cfg.min_inliers, ransac_iterations=cfg.ransac_iterations
    )
    q_rows, m_rows = pairs[:, 0], pairs[:, 1]
    est = estimate_pose(pts[m_rows], meas[q_rows], camera, fc)
    if not est.success:
        logger.debug(
            "place rejected: PnP found %d inliers of %d matches (< %d)",
            est.num_inliers,
            len(pairs),
            cfg.min_inliers,
        )
        return None
    ratio = est.num_inliers / len(pairs)
    if ratio < cfg.min_inlier_ratio:
        logger.debug(
            "place rejected: inlier ratio %.2f (%d / %d) < %.2f",
            ratio,
            est.num_inliers,
            len(pairs),
            cfg.min_inlier_ratio,
        )
        return None
    inl = est.inliers
    rms = _reprojection_rms(est.world_from_cam, pts[m_rows][inl], meas[q_rows][inl], camera)
    if rms > cfg.max_rms:
        logger.debug("place rejected: inlier RMS %.2f px > %.2f px", rms, cfg.max_rms)
        return None
    return PlaceMatch(
        world_from_cam=est.world_from_cam,
        query_rows=q_rows[inl].astype(np.int64),
        map_ids=ids[m_rows[inl]],
        num_inliers=est.num_inliers,
        num_matches=len(pairs),
        rms=rms,
    )


class ConsistencyGate:
    """Confirms a place only when overlapping candidate groups recur at consecutive keyframes.

    A candidate group is a verified candidate keyframe and its covisible neighbours (supplied by
    the caller). The gate remembers, for the previous query keyframe, each group with its run
    length: how many consecutive query keyframes have had an overlapping verified group. A new
    group overlapping a remembered one continues its run (the longest it overlaps), otherwise
    starts at 1; it is confirmed when the run reaches `min_consecutive`. Call `update` once per
    query keyframe, in order, with an empty sequence when nothing was verified: that breaks
    every run, so one frame alone never closes a loop (with `min_consecutive >= 2`).

    Args:
        min_consecutive: query keyframes in a row that must agree (1 confirms at once).
    """

    def __init__(self, min_consecutive: int = 2) -> None:
        if min_consecutive < 1:
            raise ValueError(f"min_consecutive must be >= 1, got {min_consecutive}")
        self.min_consecutive = int(min_consecutive)
        self._groups: list[tuple[frozenset[int], int]] = []
        self._last: int | None = None

    def reset(self) -> None:
        """Forget every run (after a loop was closed, or the map was corrected)."""
        self._groups = []
        self._last = None

    def update(self, query_keyframe_id: int, candidate_groups: Sequence[set[int]]) -> list[int]:
        """Record the verified candidate groups of a query keyframe.

        Args:
            query_keyframe_id: the query keyframe; must increase from call to call.
            candidate_groups: keyframe-id sets, one per verified candidate.
        Returns:
            Indices into `candidate_groups` of the groups confirmed now, in input order.
        Raises:
            ValueError: `query_keyframe_id` does not increase.
        """
        kf = int(query_keyframe_id)
        if self._last is not None and kf <= self._last:
            raise ValueError(f"query keyframe {kf} does not follow the previous one ({self._last})")
        self._last = kf
        current: list[tuple[frozenset[int], int]] = []
        confirmed: list[int] = []
        for i, group in enumerate(candidate_groups):
            g = frozenset(int(x) for x in group)
            run = 1 + max((n for prev, n in self._groups if prev & g), default=0)
            current.append((g, run))
            if run >= self.min_consecutive:
                confirmed.append(i)
        self._groups = current
        if confirmed:
            logger.debug("query keyframe %d: groups %s confirmed", kf, confirmed)
        return confirmed
