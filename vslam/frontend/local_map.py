"""Track the local map: find landmarks KLT lost again, by projection and descriptor.

At a keyframe, the landmarks of the keyframes covisible with the reference keyframe (supplied by
the map) are projected through the new pose. Each is matched to the keyframe's fresh corners
within a search radius by Hamming distance with a ratio test, and checked against the corner's
stereo measurement (uL, uR, v): a re-found landmark must reproject within a few pixels in both
images, so a wrong depth or a look-alike corner is refused. A matched corner then carries the old
landmark's id instead of a new one (ORB-SLAM's "track local map"), so landmarks survive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vslam.config import Config, ConfigError
from vslam.frontend.descriptors import hamming
from vslam.frontend.landmark_table import LandmarkTable
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3, transform_points
from vslam.map.landmarks import MapPoints
from vslam.types import FloatArray

__all__ = ["LocalMapConfig", "match_local_map", "refind_landmarks"]


@dataclass(frozen=True)
class LocalMapConfig(Config):
    """Local-map tracking parameters.

    Attributes:
        enabled: search the local map at keyframes.
        radius: search radius around the projected landmark, px.
        max_hamming: largest accepted descriptor distance, bits (of 256).
        ratio: best / second-best distance must be below this (Lowe's test among the corners in
            the radius).
        max_residual: largest reprojection error of the re-found landmark in uL, uR and v, px.
        keyframes: covisible keyframes whose landmarks form the local map (the reference
            keyframe included).
    """

    enabled: bool = True
    radius: float = 10.0
    max_hamming: int = 50
    ratio: float = 0.8
    max_residual: float = 3.0
    keyframes: int = 10

    def __post_init__(self) -> None:
        if self.radius <= 0:
            raise ConfigError(f"local map radius must be > 0 px, got {self.radius}")
        if not 0 < self.max_hamming <= 256:
            raise ConfigError(f"local map max_hamming must be in (0, 256], got {self.max_hamming}")
        if not 0 < self.ratio <= 1:
            raise ConfigError(f"local map ratio must be in (0, 1], got {self.ratio}")
        if self.max_residual <= 0:
            raise ConfigError(f"local map max_residual must be > 0 px, got {self.max_residual}")
        if self.keyframes < 1:
            raise ConfigError(f"local map keyframes must be >= 1, got {self.keyframes}")


def match_local_map(
    world_from_cam: FloatArray,
    camera: StereoCamera,
    map_positions: FloatArray,
    map_descriptors: NDArray[np.uint8],
    corner_meas: FloatArray,
    corner_descriptors: NDArray[np.uint8],
    config: LocalMapConfig,
    max_depth: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Match projected map landmarks to a keyframe's corners.

    Args:
        world_from_cam: (4, 4) pose of the keyframe's left camera.
        camera: the stereo rig.
        map_positions: (M, 3) world metres; map_descriptors: (M, 32) uint8.
        corner_meas: (C, 3) stereo measurements (uL, uR, v) px of the corners; a NaN uR skips
            the right-image check for that corner.
        corner_descriptors: (C, 32) uint8.
        config: search parameters.
        max_depth: landmarks farther than this (metres) are not searched.
    Returns:
        (corner rows, map rows), both (P,) int64: each corner and each landmark at most once.
    """
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(map_positions) == 0 or len(corner_meas) == 0:
        return none
    pc = transform_points(invert_se3(world_from_cam), map_positions)
    z = pc[:, 2]
    front = (z > 0.1) & (z < max_depth)
    if not front.any():
        return none
    proj = np.full((len(pc), 3), np.nan)
    proj[front] = camera.project(pc[front])
    visible = front & camera.left.in_image(proj[:, [0, 2]])
    rows = np.flatnonzero(visible)
    if rows.size == 0:
        return none
    tree = cKDTree(corner_meas[:, [0, 2]])
    near = tree.query_ball_point(proj[rows][:, [0, 2]], r=config.radius)
    best_corner, best_row, best_dist = [], [], []
    for row, cand in zip(rows.tolist(), near, strict=True):
        if not cand:
            continue
        cand_arr = np.asarray(cand, dtype=np.int64)
        d = hamming(corner_descriptors[cand_arr], map_descriptors[row])
        order = np.argsort(d, kind="stable")
        d0 = int(d[order[0]])
        if d0 > config.max_hamming:
            continue
        if order.size > 1 and d0 >= config.ratio * int(d[order[1]]):
            continue
        c = int(cand_arr[order[0]])
        res = np.abs(corner_meas[c] - proj[row])
        if res[0] > config.max_residual or res[2] > config.max_residual:
            continue
        if np.isfinite(res[1]) and res[1] > config.max_residual:
            continue
        best_corner.append(c)
        best_row.append(row)
        best_dist.append(d0)
    if not best_corner:
        return none
    corner = np.asarray(best_corner, dtype=np.int64)
    row_arr = np.asarray(best_row, dtype=np.int64)
    # One landmark per corner: the closest descriptor wins.
    order = np.lexsort((np.asarray(best_dist), corner))
    first = np.ones(order.size, bool)
    first[1:] = corner[order][1:] != corner[order][:-1]
    keep = order[first]
    return corner[keep], row_arr[keep]


def refind_landmarks(
    points: MapPoints,
    active: NDArray[np.int64],
    world_from_cam: FloatArray,
    camera: StereoCamera,
    new_lm: LandmarkTable,
    new_meas: FloatArray,
    new_desc: NDArray[np.uint8],
    config: LocalMapConfig,
    max_depth: float,
) -> NDArray[np.bool_]:
    """Relabel a keyframe's new landmarks that re-find local-map landmarks, in place.

    Args:
        points: the local map (ids, world positions, descriptors).
        active: (A,) ids the tracker holds already (not searched).
        world_from_cam: (4, 4) the keyframe's pose.
        camera: the stereo rig.
        new_lm: the keyframe's new landmarks (corners); re-found rows take the old id, the map
            position and born = -1.
        new_meas: (M, 3) their (uL, uR, v) px; new_desc: (M, 32) their descriptors.
        config: search parameters (`enabled` False: nothing is searched).
        max_depth: metres; farther landmarks are not searched.
    Returns:
        (M,) bool, the re-found rows.
    """
    refound = np.zeros(len(new_lm), bool)
    if not config.enabled or not len(points) or not len(new_lm):
        return refound
    free = ~np.isin(points.ids, active)
    ids, pos = points.ids[free], points.positions[free]
    c_rows, m_rows = match_local_map(
        world_from_cam, camera, pos, points.descriptors[free], new_meas, new_desc, config, max_depth
    )
    if c_rows.size:
        new_lm.ids[c_rows] = ids[m_rows]
        new_lm.pos[c_rows] = pos[m_rows]
        new_lm.born[c_rows] = -1
        refound[c_rows] = True
    return refound
