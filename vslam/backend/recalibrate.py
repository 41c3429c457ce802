"""Re-express the back end's stereo measurements after a change of the disparity offset.

The front end estimates a rectification error online (`vslam.frontend.disparity`) and corrects
every stereo match from then on. Keyframes mapped before the estimate settled carry the old
correction; while the map is small, their stereo factors are replaced in one incremental update
by the same measurements with the new correction (uR - shift), so the first keyframes do not
keep the wrong metric scale. The landmarks follow at that update's solve.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from vslam.backend.graph import keyframe_of

if TYPE_CHECKING:
    from vslam.backend.isam2 import Isam2Backend

log = logging.getLogger(__name__)

__all__ = ["shift_disparities"]


def shift_disparities(
    backend: Isam2Backend, staged: gtsam.NonlinearFactorGraph, shift: float
) -> int:
    """Replace every stereo factor in the solver by one measuring uR - `shift` px.

    The removals and the replacements (added to `staged`, the graph of the next `update()`)
    go into that update with the new keyframe's own factors. The fixed-lag smoother keeps its
    marginals as they are, so only the full-smoothing back end is re-expressed.

    Returns:
        The stereo factors re-expressed (0 when `shift` is 0 or the back end is fixed-lag).
    """
    if shift == 0.0 or backend.fixed_lag:
        return 0
    slots = backend.solver.factor_slots()
    make = backend.factors
    moved = 0
    for slot in range(slots.size()):
        if not slots.exists(slot):
            continue
        factor = slots.at(slot)
        if not isinstance(factor, gtsam.GenericStereoFactor3D):
            continue
        z = factor.measured()
        pose_key, point_key = factor.keys()[0], factor.keys()[1]
        staged.add(
            make.stereo(keyframe_of(pose_key), point_key, np.array([z.uL(), z.uR() - shift, z.v()]))
        )
        backend.culler.removals.append(slot)
        moved += 1
    log.info("disparity offset moved %+.3f px: %d stereo factors re-expressed", shift, moved)
    return moved
