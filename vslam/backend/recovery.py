"""The one fallback when iSAM2 meets an indeterminate system: rebuild the solver from its
factors without what made it so, keeping the map.

Input is validated and gated before it reaches the graph, so this runs rarely: a keyframe whose
guess was far off, measurements that all failed together, or (monocular) a scale that the
factors hardly determine. The rebuild escalates through three stages, and within a stage adds
each variable GTSAM names to the culprits:

1. `NAMED`: drop the new factors on the culprits; pose culprits get a prior at their estimate.
2. `LANDMARKS`: also drop every new landmark, and the old factors of landmarks that their
   measurements leave undetermined (monocular ones without parallax or behind a camera, or
   measurements a redescending kernel weighs at nothing).
3. `LAST_RESORT`: also drop every new measurement (new keyframes keep an odometry tie), put a
   weak prior on every variable, and factorise with QR from then on. The priors are ten times
   the odometry sigmas: they make every variable determined and are thousands of times weaker
   than the measurements that fix a variable.

Poses that lose their factors with the dropped landmarks, or groups of keyframes left without a
link to the gauge, are tied to the keyframe before them at their current relative estimate.
"""

from __future__ import annotations

import logging
from enum import IntEnum
from typing import TYPE_CHECKING

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from vslam.backend.graph import (
    MEASUREMENT_FACTORS,
    is_pose_key,
    keyframe_of,
    loose_keyframes,
    spread_deg,
    values_of,
)
from vslam.backend.landmarks import MIN_DEPTH
from vslam.backend.solver import SolverError
from vslam.types import FloatArray

if TYPE_CHECKING:
    from vslam.backend.isam2 import Isam2Backend

log = logging.getLogger(__name__)


class Stage(IntEnum):
    NAMED = 1
    LANDMARKS = 2
    LAST_RESORT = 3


# Attempts per stage: a failed one that names a new culprit is retried within its stage.
_ATTEMPTS = {Stage.NAMED: 1, Stage.LANDMARKS: 12, Stage.LAST_RESORT: 10}


def rebuild(
    backend: Isam2Backend,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    kfs: tuple[int, ...],
    new_landmarks: dict[int, FloatArray],
    error: SolverError,
) -> gtsam.ISAM2Result:
    """Rebuild `backend`'s solver after an update of `graph`/`values` (adding keyframes `kfs`
    and landmarks `new_landmarks`, which is pruned to those kept) raised `error`.

    Raises:
        RuntimeError: no stage gave a solvable system (a defect: the last one cannot fail on
            finite input).
    """
    solver, book = backend.solver, backend.lm_book
    backend.culler.reset()  # slots refer to the solver being replaced
    if backend.config.mode == "mono" and not backend.uses_qr:
        # Cholesky squares the condition number of the weakly determined monocular scale.
        backend.use_qr()
        log.info("monocular system ill-conditioned for Cholesky: factorising with QR from now")
    log.warning("iSAM2 update failed (%s); rebuilding without the culprit", _first_line(error))
    theta = solver.linearization_point()
    # A later solve of the same update (ties, extra iterations) may have removed variables that
    # this update's factors name: those factors cannot be kept.
    named = [graph.at(i) for i in range(graph.size())]
    new_factors = [f for f in named if all(theta.exists(k) or values.exists(k) for k in f.keys())]
    old_factors = _old_factors(solver.factors(), new_factors)
    rebuild_ = _Rebuild(backend, old_factors, new_factors, theta, values, kfs, new_landmarks)
    culprits: set[int] = {error.key} if error.key is not None else set()
    stage = Stage.NAMED
    last: SolverError = error
    attempts = 0
    tries_left = _ATTEMPTS[stage]
    while True:
        attempts += 1
        tries_left -= 1
        try:
            result, keep = rebuild_.attempt(stage, culprits)
            break
        except SolverError as again:
            last = again
            log.debug(
                "rebuild attempt %d (%s) failed: %s", attempts, stage.name, _first_line(again)
            )
            named_new = again.key is not None and again.key not in culprits
            if named_new:
                culprits.add(again.key)
            if tries_left > 0 and named_new:
                continue
            if stage == Stage.LAST_RESORT:
                raise RuntimeError(
                    "iSAM2 could not be rebuilt after dropping the new factors"
                ) from last
            stage = Stage(stage + 1)
            tries_left = _ATTEMPTS[stage]
            if stage == Stage.LANDMARKS:
                culprits |= rebuild_.undetermined_landmarks()
    kept = set(keep.keyVector())
    for lid in list(new_landmarks):
        if book.key(lid) not in kept:
            new_landmarks.pop(lid)
    for lid in list(book.in_graph):
        if book.key(lid) not in kept:
            book.in_graph.discard(lid)
    book.recount(keep, backend.fixed_lag)
    log.info(
        "rebuilt at stage %s after %d attempts (culprits %s)",
        stage.name,
        attempts,
        [gtsam.DefaultKeyFormatter(c) for c in culprits],
    )
    return result


def _first_line(exc: SolverError) -> str:
    """The failure's first line, and the variable it names."""
    text = str(exc).strip()
    line = text.splitlines()[0] if text else type(exc).__name__
    name = "" if exc.key is None else gtsam.DefaultKeyFormatter(exc.key)
    return line if name in line else f"{line} {name}"


class _Rebuild:
    """One rebuild's inputs, and the graph each attempt solves."""

    def __init__(
        self,
        backend: Isam2Backend,
        old_factors: list[gtsam.NonlinearFactor],
        new_factors: list[gtsam.NonlinearFactor],
        theta: gtsam.Values,
        values: gtsam.Values,
        kfs: tuple[int, ...],
        new_landmarks: dict[int, FloatArray],
    ):
        self.backend = backend
        self.old = old_factors
        self.new = new_factors
        self.theta = theta
        self.values = values
        self.kfs = kfs
        self.new_lm_keys = {backend.lm_book.key(lid) for lid in new_landmarks}
        self.new_pose_keys = {X(k) for k in kfs}

    def undetermined_landmarks(self) -> set[int]:
        """Landmarks that their measurements leave undetermined, found all at once."""
        found = _degenerate_mono_landmarks(
            self.old + self.new, self.theta, self.values, self.backend.config.mono_min_parallax_deg
        )
        keys = set(self.theta.keys()) | set(self.values.keys())
        found |= _uninformed_landmarks(
            self.old + self.new, values_of(keys, self.theta, self.values)
        )
        log.info("rebuild: %d landmarks without enough information", len(found))
        return found

    def attempt(
        self, stage: Stage, culprits: set[int]
    ) -> tuple[gtsam.ISAM2Result, gtsam.NonlinearFactorGraph]:
        """Build the graph of `stage` without `culprits`, and solve it in a new solver."""
        backend, factors = self.backend, self.backend.factors
        culprit_landmarks = {c for c in culprits if not is_pose_key(c)}
        keep = gtsam.NonlinearFactorGraph()
        orphaned: set[int] = set()  # poses that lose factors with the dropped landmarks
        for f in self.old:
            keys = f.keys()
            if stage >= Stage.LANDMARKS and culprit_landmarks.intersection(keys):
                orphaned.update(k for k in keys if is_pose_key(k))
                continue
            keep.push_back(f)
        for f in self.new:
            keys = set(f.keys())
            drop = (
                bool(culprits & keys)
                or (stage >= Stage.LANDMARKS and bool(self.new_lm_keys & keys))
                or (stage >= Stage.LAST_RESORT and len(keys) > 1 and not keys <= self.new_pose_keys)
            )
            if not drop:
                keep.push_back(f)
        used = set(keep.keyVector())
        init = values_of(used, self.theta, self.values)
        kf_book = backend.kf_book
        for key in sorted(orphaned - self.new_pose_keys, key=keyframe_of):
            prev = kf_book.previous_of(keyframe_of(key), used)
            if prev is None or not self.theta.exists(key):
                continue
            if not init.exists(key):
                init.insert(key, self.theta.atPose3(key))
                used.add(key)
            keep.add(
                factors.odometry(X(prev), key, init.atPose3(X(prev)).between(init.atPose3(key)))
            )
        for k in self.kfs:
            pose = self.values.atPose3(X(k))
            prev = kf_book.previous_of(k, used)
            if prev is not None:
                keep.add(factors.odometry(X(prev), X(k), init.atPose3(X(prev)).between(pose)))
            else:
                keep.add(gtsam.PriorFactorPose3(X(k), pose, factors.odometry_noise()))
            if not init.exists(X(k)):
                init.insert(X(k), pose)
            used.add(X(k))
        for c in culprits - culprit_landmarks:
            if init.exists(c):
                keep.add(gtsam.PriorFactorPose3(c, init.atPose3(c), factors.odometry_noise()))
        if stage >= Stage.LAST_RESORT:
            if not backend.uses_qr:
                backend.use_qr()
                log.warning("rebuild: factorising with QR from now")
            weak_pose = factors.odometry_noise(10.0)
            weak_point = gtsam.noiseModel.Isotropic.Sigma(
                3, 10.0 * backend.config.odometry_trans_sigma
            )
            for key in used:
                if is_pose_key(key):
                    keep.add(gtsam.PriorFactorPose3(key, init.atPose3(key), weak_pose))
                else:
                    keep.add(gtsam.PriorFactorPoint3(key, init.atPoint3(key), weak_point))
        present = [k for k in kf_book.order if X(k) in used]
        listed = [keep.at(i) for i in range(keep.size())]
        for k, prev in loose_keyframes(listed, present, backend.config.min_pose_observations):
            rel = init.atPose3(X(prev)).between(init.atPose3(X(k)))
            keep.add(factors.odometry(X(prev), X(k), rel))
        solver = backend.solver
        solver.reset()
        if backend.fixed_lag:
            stamps = {key: backend.clock_of_key(key) for key in init.keys()}
            result = solver.update(keep, init, [], stamps=stamps)
        else:
            groups = backend.pose_groups(self.kfs, set(), present=used)
            result = solver.update(keep, init, [], groups=groups)
        return result, keep


def _old_factors(
    solver_graph: gtsam.NonlinearFactorGraph, new: list[gtsam.NonlinearFactor]
) -> list[gtsam.NonlinearFactor]:
    """The solver's factors minus the ones the failed update added.

    With `findUnusedFactorSlots` new factors may sit in reused slots anywhere, so they are
    recognised by their keys and `equals`, not by position.
    """
    by_keys: dict[tuple[int, ...], list[gtsam.NonlinearFactor]] = {}
    for f in new:
        by_keys.setdefault(tuple(f.keys()), []).append(f)
    out = []
    for i in range(solver_graph.size()):
        if not solver_graph.exists(i):
            continue
        f = solver_graph.at(i)
        candidates = by_keys.get(tuple(f.keys()))
        if candidates:
            match = next((c for c in candidates if f.equals(c, 1e-12)), None)
            if match is not None:
                candidates.remove(match)
                continue
        out.append(f)
    return out


def _uninformed_landmarks(factors: list[gtsam.NonlinearFactor], values: gtsam.Values) -> set[int]:
    """Landmark keys whose measurements among `factors`, linearised (robust weights included)
    at `values`, leave a direction of the point without information."""
    info: dict[int, np.ndarray] = {}
    for f in factors:
        if not isinstance(f, MEASUREMENT_FACTORS):
            continue
        point_key = f.keys()[1]
        A, _ = f.linearize(values).jacobian()
        J = A[:, 6:9]  # keys are (pose, point): the point's 3 columns follow the pose's 6
        info[point_key] = info.get(point_key, np.zeros((3, 3))) + J.T @ J
    return {key for key, H in info.items() if np.linalg.eigvalsh(H)[0] < 1e-9}


def _degenerate_mono_landmarks(
    factors: list[gtsam.NonlinearFactor],
    theta: gtsam.Values,
    values: gtsam.Values,
    min_parallax_deg: float,
) -> set[int]:
    """Landmark keys that only monocular factors constrain and that lack parallax (half of
    `min_parallax_deg`) or lie behind one of their cameras at the linearisation point."""
    centres: dict[int, list[FloatArray]] = {}
    has_stereo: set[int] = set()
    behind: set[int] = set()
    points: dict[int, FloatArray] = {}
    for f in factors:
        stereo = isinstance(f, gtsam.GenericStereoFactor3D)
        if not stereo and not isinstance(f, gtsam.GenericProjectionFactorCal3_S2):
            continue
        pose_key, point_key = f.keys()
        if stereo:
            has_stereo.add(point_key)
            continue
        src_p = theta if theta.exists(pose_key) else values
        src_l = theta if theta.exists(point_key) else values
        if not (src_p.exists(pose_key) and src_l.exists(point_key)):
            continue
        pose = src_p.atPose3(pose_key)
        if point_key not in points:
            points[point_key] = np.asarray(src_l.atPoint3(point_key))
        if pose.transformTo(points[point_key])[2] <= MIN_DEPTH:
            behind.add(point_key)
        centres.setdefault(point_key, []).append(np.asarray(pose.translation()))
    flagged = set(behind - has_stereo)
    for key, cs in centres.items():
        if key in has_stereo or key in flagged:
            continue
        if spread_deg(np.asarray(cs) - points[key]) < min_parallax_deg / 2:
            flagged.add(key)
    return flagged
