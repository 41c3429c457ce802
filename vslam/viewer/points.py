"""Point-cloud capping (voxel downsampling) and the viewer's colour schemes."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.types import FloatArray

Rgb = tuple[int, int, int]

TRAJECTORY_RGB: Rgb = (255, 140, 0)  # estimated trajectory: orange
GROUND_TRUTH_RGB: Rgb = (0, 160, 60)  # ground truth: green
CURRENT_RGB: Rgb = (230, 0, 90)  # current camera: magenta
LOST_RGB: Rgb = (200, 0, 0)  # current camera while tracking is lost: red
LOOP_RGB: Rgb = (0, 190, 220)  # loop edges between the keyframes a loop closure joined: cyan
RELOCALIZED_RGB: Rgb = (150, 60, 220)  # frames relocalised in the map: purple
NEW_KEYFRAME_RGB = np.array([255.0, 190.0, 0.0])  # newest keyframe: amber
OLD_KEYFRAME_RGB = np.array([60.0, 90.0, 190.0])  # keyframes older than age_span: blue


def voxel_downsample(
    points: np.ndarray, values: np.ndarray, max_points: int
) -> tuple[FloatArray, FloatArray, float]:
    """Average points (and per-point values) over voxels until at most `max_points` remain.

    Args:
        points: (N, 3) metres. values: (N,) or (N, C) per-point values (grey levels, ...).
        max_points: cap on the output size.
    Returns:
        (points (M, 3), values (M,) or (M, C) float64 means, voxel size metres; 0 when the
        input was already small enough and is returned unchanged). M <= max_points.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(values, dtype=np.float64)
    if len(p) <= max_points:
        return p, v, 0.0
    lo = p.min(axis=0)
    extent = np.maximum(p.max(axis=0) - lo, 1e-6)
    # Landmarks lie on surfaces, so the count falls roughly as 1 / voxel^2: start from the
    # volume estimate / 4 and rescale from the observed count (a few np.unique passes).
    voxel = float(np.prod(extent) / max_points) ** (1.0 / 3.0) / 4.0
    for _ in range(30):
        dims = np.floor(extent / voxel).astype(np.int64) + 1
        cells = np.floor((p - lo) / voxel).astype(np.int64)
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        uniq, inverse = np.unique(keys, return_inverse=True)
        if len(uniq) <= max_points:
            break
        voxel *= max(1.05, float(np.sqrt(len(uniq) / max_points)) * 1.02)
    counts = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)

    def voxel_mean(column: np.ndarray) -> FloatArray:
        return np.bincount(inverse, weights=column, minlength=len(uniq)) / counts

    out_p = np.stack([voxel_mean(p[:, d]) for d in range(3)], axis=1)
    v2 = v.reshape(len(p), -1)
    out_v = np.stack([voxel_mean(v2[:, c]) for c in range(v2.shape[1])], axis=1)
    return out_p, out_v.reshape((len(uniq),) + v.shape[1:]), voxel


def colormap(values01: np.ndarray) -> NDArray[np.uint8]:
    """(N, 3) uint8 RGB viridis colours of values in [0, 1] (clipped)."""
    v = np.clip(np.nan_to_num(np.asarray(values01, dtype=np.float64).ravel()), 0.0, 1.0)
    lut = cv2.applyColorMap((v * 255.0).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)
    return lut[:, 0, ::-1].copy()


def height_colors(points: np.ndarray, up: np.ndarray) -> NDArray[np.uint8]:
    """(N, 3) uint8 colours of points by height along `up` (2nd..98th percentile stretched)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(p):
        return np.zeros((0, 3), np.uint8)
    h = p @ np.asarray(up, dtype=np.float64)
    lo, hi = np.percentile(h, [2.0, 98.0])
    return colormap((h - lo) / max(hi - lo, 1e-9))


def intensity_colors(gray: np.ndarray) -> NDArray[np.uint8]:
    """(N, 3) uint8 grey RGB of (N,) grey levels 0..255."""
    g = np.clip(np.asarray(gray, dtype=np.float64).ravel(), 0, 255).astype(np.uint8)
    return np.repeat(g[:, None], 3, axis=1)


def age_color(age: int, age_span: int) -> Rgb:
    """RGB of a keyframe `age` keyframes old: amber (newest) to blue (age_span and older)."""
    t = min(max(age, 0) / max(age_span, 1), 1.0)
    rgb = (1.0 - t) * NEW_KEYFRAME_RGB + t * OLD_KEYFRAME_RGB
    return (int(rgb[0]), int(rgb[1]), int(rgb[2]))


def mover_color(object_id: int) -> Rgb:
    """RGB of moving object `object_id`: a saturated hue stepped by the golden ratio per id, so
    objects with nearby ids get clearly different colours."""
    hue = (0.13 + 0.618033988749895 * int(object_id)) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.9, 1.0)
    return (round(255 * r), round(255 * g), round(255 * b))
