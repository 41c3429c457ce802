"""Temporal feature tracking: KLT from the previous left image with a pose-predicted initial flow.

Each landmark is projected through the constant-velocity-predicted pose to get the initial guess
(``cv2.OPTFLOW_USE_INITIAL_FLOW``), so a shallow pyramid suffices even for ~1 m/frame forward
motion; a forward-backward check rejects drifting tracks.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from vslam.frontend.config import FrontendConfig
from vslam.frontend.stereo import klt, klt_options
from vslam.geometry.camera import PinholeCamera
from vslam.geometry.se3 import invert_se3, transform_points


def predict_pixels(
    camera: PinholeCamera,
    world_from_cam: np.ndarray,
    points_world: np.ndarray,
    margin: float = 0.0,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Project world points through a predicted pose.

    Args:
        camera: left intrinsics (width/height set).
        world_from_cam: (4, 4) predicted pose.
        points_world: (N, 3) metres.
        margin: px inside the border required for ``visible``.
    Returns:
        (N, 2) float32 pixels (NaN behind the camera) and (N,) bool visible (in front, in image).
    """
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    pc = transform_points(invert_se3(world_from_cam), pts)
    uv = camera.project(pc)
    visible = (pc[:, 2] > 1e-3) & camera.in_image(uv, margin)
    return uv.astype(np.float32), visible


def track_features(
    prev_img: NDArray[np.uint8],
    cur_img: NDArray[np.uint8],
    prev_pts: np.ndarray,
    config: FrontendConfig,
    predicted_pts: np.ndarray | None = None,
    levels: int | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Track points from ``prev_img`` into ``cur_img``.

    Args:
        prev_img, cur_img: (H, W) uint8 left images.
        prev_pts: (N, 2) px positions in ``prev_img``.
        config: ``klt_win``, ``klt_levels``, ``klt_iterations``, ``klt_epsilon``, ``klt_min_eig``,
            ``fb_threshold``.
        predicted_pts: optional (N, 2) px initial guesses in ``cur_img`` (NaN rows fall back to
            ``prev_pts``).
        levels: pyramid levels (default ``config.klt_levels``).
    Returns:
        (N, 2) float32 positions in ``cur_img`` and (N,) bool status (tracked and FB-consistent).
    """
    p0 = np.asarray(prev_pts, dtype=np.float32).reshape(-1, 2)
    n = p0.shape[0]
    if n == 0 or prev_img.shape != cur_img.shape:
        return np.zeros((n, 2), np.float32), np.zeros(n, bool)
    init = None
    if predicted_pts is not None:
        init = np.asarray(predicted_pts, dtype=np.float32).reshape(-1, 2).copy()
        bad = ~np.isfinite(init).all(axis=1)
        init[bad] = p0[bad]
    opts = klt_options(config)
    lev = config.klt_levels if levels is None else int(levels)
    p1, ok = klt(prev_img, cur_img, p0, init, config.klt_win, lev, **opts)
    if config.fb_threshold > 0:
        idx = np.flatnonzero(ok)
        if idx.size:
            # Start the backward pass at the reverse of the *predicted* flow (not at p0, which
            # would make the check nearly vacuous).
            back_init = p1[idx] if init is None else p1[idx] + (p0[idx] - init[idx])
            back, ok_b = klt(cur_img, prev_img, p1[idx], back_init, config.klt_win, lev, **opts)
            err = np.linalg.norm(back - p0[idx], axis=1)
            ok[idx] = ok_b & (err <= config.fb_threshold)
    return p1, ok
