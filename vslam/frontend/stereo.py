"""Sparse stereo matching on rectified rows with pyramidal KLT and a left-right check.

For each left corner the right-image position is tracked with ``cv2.calcOpticalFlowPyrLK``
starting on the same row (optionally shifted by a predicted disparity), then the match is kept when
the right row is within ``max_row_diff`` px of the left row, the disparity is within
(``min_disparity``, ``max_disparity``] and tracking the right match back into the left image lands
within ``stereo_lr_threshold`` px of the left corner. KLT is sub-pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frontend.config import FrontendConfig
from vslam.types import FloatArray


@dataclass(frozen=True)
class StereoMatches:
    """Stereo measurements for a set of left keypoints.

    Attributes:
        measurements: (N, 3) float64 (uL, uR, v) px; rows where ``valid`` is False are NaN in uR.
        valid: (N,) bool, the match passed every check.
    """

    measurements: FloatArray
    valid: NDArray[np.bool_]

    @property
    def disparity(self) -> FloatArray:
        """(N,) float64 uL - uR px (NaN where invalid)."""
        return self.measurements[:, 0] - self.measurements[:, 1]


def klt(
    prev_img: NDArray[np.uint8],
    next_img: NDArray[np.uint8],
    prev_pts: NDArray[np.float32],
    init_pts: NDArray[np.float32] | None,
    win: int,
    levels: int,
    iterations: int = 20,
    epsilon: float = 0.03,
    min_eig: float = 1e-4,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Pyramidal Lucas-Kanade wrapper.

    Args:
        prev_img, next_img: (H, W) uint8.
        prev_pts: (N, 2) float32 positions in ``prev_img``.
        init_pts: (N, 2) float32 initial guesses in ``next_img`` or None (= ``prev_pts``).
        win: odd window size, px. levels: pyramid levels above the base (0 = no pyramid).
        iterations, epsilon: termination criteria per level.
        min_eig: minimum-eigenvalue threshold below which a point is rejected.
    Returns:
        (N, 2) float32 tracked positions and (N,) bool status (inside the image, converged).
    """
    n = prev_pts.shape[0]
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(prev_pts, dtype=np.float32).reshape(-1, 1, 2)
    if init_pts is not None:
        p1 = np.array(init_pts, dtype=np.float32).reshape(-1, 1, 2)
    else:
        p1 = p0.copy()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(iterations), float(epsilon))
    p1, status, _err = cv2.calcOpticalFlowPyrLK(
        prev_img,
        next_img,
        p0,
        p1,
        winSize=(win, win),
        maxLevel=int(levels),
        criteria=criteria,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        minEigThreshold=float(min_eig),
    )
    out = p1.reshape(-1, 2)
    ok = status.reshape(-1).astype(bool) & np.isfinite(out).all(axis=1)
    h, w = next_img.shape[:2]
    ok &= (out[:, 0] >= 0) & (out[:, 0] <= w - 1) & (out[:, 1] >= 0) & (out[:, 1] <= h - 1)
    return out, ok


def klt_options(config: FrontendConfig) -> dict[str, Any]:
    """KLT keyword arguments (iterations, epsilon, min_eig) from a config."""
    return {
        "iterations": config.klt_iterations,
        "epsilon": config.klt_epsilon,
        "min_eig": config.klt_min_eig,
    }


def match_stereo(
    left: NDArray[np.uint8],
    right: NDArray[np.uint8],
    keypoints: np.ndarray,
    config: FrontendConfig,
    predicted_disparity: np.ndarray | None = None,
    levels: int | None = None,
    lr_check: bool = True,
) -> StereoMatches:
    """Find the right-image match of left keypoints on rectified rows.

    Args:
        left, right: (H, W) uint8 rectified images.
        keypoints: (N, 2) left positions (uL, vL), px.
        config: ``stereo_win``, ``stereo_levels``, ``max_row_diff``, ``min_disparity``,
            ``max_disparity``, ``stereo_lr_threshold``, ``klt_iterations``, ``klt_epsilon``,
            ``klt_min_eig``.
        predicted_disparity: optional (N,) px initial disparity guesses (e.g. from a landmark's
            predicted depth); NaN entries fall back to 0.
        levels: pyramid levels (default ``config.stereo_levels``; with a good
            ``predicted_disparity`` 1 is enough).
        lr_check: run the left-right consistency check (``config.stereo_lr_threshold > 0``).
    Returns:
        :class:`StereoMatches` with v = vL (rectified rows).
    """
    pts = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
    n = pts.shape[0]
    meas = np.full((n, 3), np.nan)
    if n == 0:
        return StereoMatches(meas, np.zeros(0, bool))
    meas[:, 0] = pts[:, 0]
    meas[:, 2] = pts[:, 1]
    init = pts.copy()
    if predicted_disparity is not None:
        d0 = np.asarray(predicted_disparity, dtype=np.float32).reshape(n)
        d0 = np.where(np.isfinite(d0), np.clip(d0, 0.0, config.max_disparity), 0.0)
        init[:, 0] -= d0
    levels = config.stereo_levels if levels is None else int(levels)
    right_pts, ok = klt(left, right, pts, init, config.stereo_win, levels, **klt_options(config))
    disp = pts[:, 0] - right_pts[:, 0]
    ok &= np.abs(right_pts[:, 1] - pts[:, 1]) <= config.max_row_diff
    ok &= (disp > config.min_disparity) & (disp <= config.max_disparity)
    idx = np.flatnonzero(ok)
    if idx.size and lr_check and config.stereo_lr_threshold > 0:
        # Backward pass from the reverse of the *predicted* disparity (0 without a prediction):
        # starting at the left corner itself would make the check nearly vacuous.
        back_init = right_pts[idx].copy()
        back_init[:, 0] += pts[idx, 0] - init[idx, 0]
        back, ok_b = klt(
            right, left, right_pts[idx], back_init, config.stereo_win, levels, **klt_options(config)
        )
        err = np.linalg.norm(back - pts[idx], axis=1)
        ok[idx] = ok_b & (err <= config.stereo_lr_threshold)
    meas[ok, 1] = right_pts[ok, 0]
    return StereoMatches(meas, ok)
