"""What the back end reports: per update, over the run, and the error for an undetermined pose."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class UpdateReport:
    """What one `update()` did.

    Attributes:
        keyframe_ids: keyframes added in this update.
        new_factors: factors added.
        new_landmarks: landmark variables created.
        gated: observations rejected before reaching the graph (bad disparity, behind the camera,
            non-finite, too far from the current estimate).
        variables_reeliminated: iSAM2 variables re-eliminated (the part of the Bayes tree redone).
        variables_relinearized: iSAM2 variables relinearised.
        cliques: cliques in the Bayes tree after the update.
        error_before, error_after: nonlinear error of the affected part (None unless
            `config.evaluate_error`).
        marginalized: variables marginalised out by the fixed-lag window.
        recovered: GTSAM met an indeterminate system and the solver was rebuilt.
        duration_ms: wall time of the update, milliseconds.
    """

    keyframe_ids: tuple[int, ...]
    new_factors: int
    new_landmarks: int
    gated: int
    variables_reeliminated: int
    variables_relinearized: int
    cliques: int
    error_before: float | None
    error_after: float | None
    marginalized: int
    recovered: bool
    duration_ms: float


@dataclass
class BackendStats:
    """Counts over the whole run (the reports themselves are kept for the last updates only)."""

    updates: int = 0
    recoveries: int = 0
    total_ms: float = 0.0


class UndeterminedPoseError(RuntimeError):
    """A keyframe pose that the factors in the solver do not determine."""
