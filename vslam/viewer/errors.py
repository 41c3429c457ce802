"""Error against ground truth in the viewer: the ATE of the frames so far (in the panel) and
each keyframe's frustum coloured by its own position error, green (0) to red (`ERROR_SPAN` x
the ATE RMSE, or more)."""

from __future__ import annotations

import numpy as np

from vslam.eval.align import umeyama
from vslam.viewer.model import MapModel
from vslam.viewer.points import Rgb

__all__ = ["ERROR_SPAN", "KeyframeErrors", "error_color"]

#: Errors at this multiple of the RMSE (or more) are drawn full red.
ERROR_SPAN = 3.0
_GOOD = np.array([40.0, 190.0, 60.0])
_BAD = np.array([220.0, 30.0, 30.0])


def error_color(error_m: float, span_m: float) -> Rgb:
    """RGB of a position error: green at 0 to red at `span_m` metres and beyond."""
    t = min(max(error_m / span_m, 0.0), 1.0) if span_m > 0 else 0.0
    rgb = (1.0 - t) * _GOOD + t * _BAD
    return (int(rgb[0]), int(rgb[1]), int(rgb[2]))


class KeyframeErrors:
    """The model's error against its ground truth, recomputed when its frames change.

    Attributes:
        ate_m: ATE RMSE of the frames so far after an SE(3) alignment, metres (None without
            ground truth or with fewer than 3 frames that have one).
        keyframe_error_m: {keyframe index: position error, metres}.
    """

    def __init__(self) -> None:
        self.ate_m: float | None = None
        self.keyframe_error_m: dict[int, float] = {}
        self._key: tuple[int, int] | None = None

    def update(self, model: MapModel) -> bool:
        """Recompute from `model` if its frames or ground truth changed; True if it did."""
        key = (model.frames_version, model.ground_truth_version)
        if key == self._key:
            return False
        self._key = key
        self.ate_m, self.keyframe_error_m = None, {}
        gt = model.ground_truth_positions()
        if gt is None:
            return True
        frames = model.frame_indices()
        have = frames < len(gt)
        if int(have.sum()) < 3:
            return True
        est = model.frame_poses()[have, :3, 3]
        ref = gt[frames[have]]
        try:
            R, t, _ = umeyama(est, ref, with_scale=False)
        except ValueError:  # degenerate (the camera has not moved yet)
            return True
        errors = np.linalg.norm(est @ R.T + t - ref, axis=1)
        self.ate_m = float(np.sqrt(np.mean(errors**2)))
        row = {int(f): i for i, f in enumerate(frames[have].tolist())}
        self.keyframe_error_m = {
            k: float(errors[row[k]]) for k in model.keyframe_indices if k in row
        }
        return True

    def colors(self) -> dict[int, Rgb]:
        """{keyframe index: RGB} of each keyframe with an error."""
        span = ERROR_SPAN * (self.ate_m or 0.0)
        return {k: error_color(e, span) for k, e in self.keyframe_error_m.items()}

    def text(self) -> str:
        """The panel's line: "2.345 mm over 40 frames", or "no ground truth"."""
        if self.ate_m is None:
            return "no ground truth"
        from vslam.report.page import length_text

        return f"{length_text(self.ate_m)} RMSE (SE(3) aligned)"
