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
        loop_factors: relative-pose loop factors (`add_loop`) added.
        fused_landmarks: duplicate landmarks fused into the ones they duplicate.
        refactorized: the solver was rebuilt from all its factors at a new linearisation point
            (the pose-graph route of a large loop correction): a one-off batch elimination.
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
    loop_factors: int = 0
    fused_landmarks: int = 0
    refactorized: bool = False

    @property
    def closed_loop(self) -> bool:
        """Whether this update added a loop (a loop factor or fused landmarks)."""
        return self.loop_factors > 0 or self.fused_landmarks > 0 or self.refactorized


@dataclass
class BackendStats:
    """Counts over the whole run (the reports themselves are kept for the last updates only)."""

    updates: int = 0
    recoveries: int = 0
    total_ms: float = 0.0
    loops: int = 0  # updates that closed a loop
    loop_factors: int = 0
    fused_landmarks: int = 0
    refactorizations: int = 0

    def add(self, report: UpdateReport) -> None:
        """Count one update."""
        self.updates += 1
        self.recoveries += int(report.recovered)
        self.total_ms += report.duration_ms
        self.loops += int(report.closed_loop)
        self.loop_factors += report.loop_factors
        self.fused_landmarks += report.fused_landmarks
        self.refactorizations += int(report.refactorized)


class UndeterminedPoseError(RuntimeError):
    """A keyframe pose that the factors in the solver do not determine."""
