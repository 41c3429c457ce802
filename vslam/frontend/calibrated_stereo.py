"""Stereo measurements corrected by the online disparity offset, and the keyframe bookkeeping
that estimates it.

`CalibratedStereo` is how the tracker measures stereo: every match goes through the offset
estimate (`vslam.frontend.disparity`) before anything triangulates or refines with it, and each
keyframe's raw observations are kept for the estimate of the next keyframe.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from vslam.frames import StereoFrame
from vslam.frontend.config import FrontendConfig
from vslam.frontend.disparity import DisparityOffsetEstimator
from vslam.frontend.stereo import StereoMatches, match_stereo
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3, transform_points
from vslam.types import FloatArray

__all__ = ["CalibratedStereo"]


class CalibratedStereo:
    """Stereo matching with the disparity offset estimated and applied.

    Args:
        camera: the rectified stereo camera.
        config: front-end parameters (stereo matching and ``disparity``).
    """

    def __init__(self, camera: StereoCamera, config: FrontendConfig) -> None:
        self.camera = camera
        self.config = config
        self.estimator = DisparityOffsetEstimator(camera, config.disparity)
        self._keyframe: tuple[NDArray[np.int64], FloatArray] | None = None

    def match(
        self, frame: StereoFrame, px: np.ndarray, predicted_disparity: np.ndarray | None = None
    ) -> StereoMatches:
        """Stereo matches of left pixels `px` (N, 2), corrected by the estimated offset.

        `predicted_disparity` (N,) px of corrected disparities (NaN: none) starts the search of
        tracked landmarks, on the tracked-landmark pyramid and left-right check settings.
        """
        cfg, offset = self.config, self.estimator.offset
        if predicted_disparity is None:
            sm = match_stereo(frame.left, frame.right, px, cfg)
        else:
            sm = match_stereo(
                frame.left,
                frame.right,
                px,
                cfg,
                predicted_disparity=predicted_disparity - offset,
                levels=cfg.stereo_levels_tracked,
                lr_check=cfg.stereo_lr_check_tracked,
            )
        if offset == 0.0:
            return sm
        return StereoMatches(self.estimator.correct(sm.measurements), sm.valid)

    def tracked(
        self, frame: StereoFrame, world_from_cam: FloatArray, pos: FloatArray, px: np.ndarray
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """(N, 3) corrected stereo measurements of tracked landmarks (world positions `pos`
        (N, 3) m, left pixels `px` (N, 2)) searched from their predicted disparity at
        `world_from_cam`, NaN uR when unmatched, and the (N,) validity."""
        pc = transform_points(invert_se3(world_from_cam), pos)
        with np.errstate(divide="ignore", invalid="ignore"):
            d0 = np.where(pc[:, 2] > 0, self.camera.fx * self.camera.baseline / pc[:, 2], np.nan)
        sm = self.match(frame, px, d0)
        return sm.measurements, sm.valid

    def keyframe(self, ids: NDArray[np.int64], measurements: FloatArray) -> None:
        """Keep a new keyframe's stereo observations (ids (K,), corrected (uL, uR, v) (K, 3)
        px), raw, for the estimate at the next keyframe."""
        self._keyframe = (ids.copy(), self.estimator.raw(measurements))

    def calibrate(self, ids: NDArray[np.int64], meas: FloatArray, a_from_b: FloatArray) -> float:
        """Refine the offset from the last keyframe a and this one, b, tracked from it.

        Args:
            ids: (K,) landmarks measured in stereo at b; meas: (K, 3) corrected (uL, uR, v) px.
            a_from_b: (4, 4) the current estimate of b's pose in a's frame.
        Returns:
            The change of the applied offset, px (0 when it stayed).
        """
        if not self.config.disparity.enabled or self._keyframe is None:
            return 0.0
        prev_ids, prev_raw = self._keyframe
        common, ia, ib = np.intersect1d(prev_ids, ids, assume_unique=True, return_indices=True)
        if common.size == 0:
            return 0.0
        before = self.estimator.offset
        self.estimator.add_pair(prev_raw[ia], self.estimator.raw(meas[ib]), a_from_b)
        return self.estimator.offset - before
