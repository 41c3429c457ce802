"""The mapping side of the pipeline: keyframe messages in, corrections out.

`MappingWorker` owns the back end, the persistent map it revises and the loop detector that
closes loops in it. It is driven only by :mod:`vslam.pipeline.messages`, so the same code runs
inside the tracking process (sync mode: every keyframe is mapped before the next frame) and in a
process of its own (parallel mode, `vslam.pipeline.backend_process`), where several keyframes
that queued up while the back end was busy go into one iSAM2 update.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from vslam.backend import Isam2Backend, UndeterminedPoseError
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3
from vslam.map import SlamMap
from vslam.pipeline.closing import close_loop
from vslam.pipeline.loops import LoopDetector, PlaceHit
from vslam.pipeline.mapping import Mapper, Revision, StagedKeyframe
from vslam.pipeline.messages import Correction, KeyframeMessage, LoopReport, MapState
from vslam.pipeline.messages import poses_to_arrays as _arrays
from vslam.types import FloatArray

if TYPE_CHECKING:
    from vslam.pipeline.config import PipelineConfig

log = logging.getLogger(__name__)

__all__ = ["MappingWorker"]


class MappingWorker:
    """Back end + map + loop closing, fed keyframe messages.

    Args:
        camera: the stereo calibration.
        config: the `PipelineConfig` (its backend, loops, revise_window and frontend parts).
        slam_map: the map to grow (a reused or re-seeded map); a new one by default.
        seed: put `slam_map`'s keyframes and landmarks into the back end first.
        parallel: the worker runs apart from tracking: keyframes made before tracking saw a
            correction are re-based onto it, and landmarks fused by a loop are renamed in
            keyframes that still use the old ids.
        disparity_offset: px the stereo measurements of `slam_map` already carry.
    """

    def __init__(
        self,
        camera: StereoCamera,
        config: PipelineConfig,
        slam_map: SlamMap | None = None,
        *,
        seed: bool = False,
        parallel: bool = False,
        disparity_offset: float = 0.0,
    ) -> None:
        self.config = config
        self.parallel = parallel
        self.backend = Isam2Backend(camera, config.backend) if config.use_backend else None
        self.mapper = Mapper(
            self.backend, slam_map, config.revise_window, config.frontend.local_map.keyframes
        )
        loops = config.loops
        # Loops are closed in the full-smoothing back end; the fixed-lag window has
        # marginalised the old landmarks a loop would re-observe.
        self.close_loops = loops.enabled and self.backend is not None
        if self.close_loops and self.backend is not None and self.backend.fixed_lag:
            log.info("fixed-lag back end: loop closure is off (relocalisation stays on)")
            self.close_loops = False
        # In parallel mode tracking relocalises with a place database of its own.
        wants_places = self.close_loops if parallel else loops.enabled or loops.relocalize
        self.detector: LoopDetector | None = None
        if wants_places:
            self.detector = LoopDetector(camera, self.mapper.map, loops, config.frontend)
        if seed:
            self.mapper.seed_backend()
        self.revision = 0
        self._mapped_offset = disparity_offset  # px in the back end's stereo measurements
        self._alias: dict[int, int] = {}  # fused duplicate id -> kept id
        self._refused: set[int] = set()  # new landmarks the back end refused (parallel mode)
        self.update_ms: list[float] = []
        self.keyframes_per_update: list[int] = []
        self.loop_ms = 0.0  # total time in loop detection and closing

    # ------------------------------------------------------------------ keyframes
    def handle(self, messages: list[KeyframeMessage]) -> list[Correction]:
        """Map these keyframes (in order) in one back-end update (one more wherever the disparity
        offset changes among them), then look for loops at each.

        Args:
            messages: keyframes from tracking, oldest first.
        Returns:
            the update's correction, then one correction per loop closed.
        """
        if not messages:
            return []
        messages = [self._prepare(m) for m in messages]
        out: list[Correction] = []
        group: list[KeyframeMessage] = []
        staged: list[StagedKeyframe] = []
        t0 = time.perf_counter()
        for message in messages:
            if staged and self._will_shift(message.disparity_offset):
                # A new disparity offset re-expresses the factors in the solver only: the
                # keyframes staged so far carry the old one, so they are mapped first.
                out.append(self._commit(group, staged, t0))
                group, staged, t0 = [], [], time.perf_counter()
            self._recalibrate(message.disparity_offset)
            staged.append(self.mapper.stage_keyframe(message))
            group.append(message)
        out.append(self._commit(group, staged, t0))
        if self.detector is not None:
            t_loops = time.perf_counter()
            for message in messages:
                keyframe = self.mapper.map.keyframes[message.index]
                if not self.close_loops:
                    self.detector.places.add(keyframe.id, keyframe.descriptors)
                    continue
                hit = self.detector.detect_loop(keyframe)
                if hit is not None:
                    out.append(self._close(hit))
            self.loop_ms += 1e3 * (time.perf_counter() - t_loops)
        return out

    def _commit(
        self,
        messages: list[KeyframeMessage],
        staged: list[StagedKeyframe],
        t0: float,
    ) -> Correction:
        """One back-end update for the staged keyframes, as a correction."""
        revision = self.mapper.commit(staged, messages[-1].active_ids)
        if self.parallel:
            self._refused.update(revision.rejected.tolist())
        ms = 1e3 * (time.perf_counter() - t0)
        if self.backend is not None:
            self.update_ms.append(ms)
            self.keyframes_per_update.append(len(messages))
        return self._correction(messages, revision, ms)

    def _will_shift(self, offset: float) -> bool:
        """`_recalibrate(offset)` would re-express the back end's stereo factors."""
        window = self.config.frontend.disparity.backfill_keyframes
        return (
            offset != self._mapped_offset
            and self.backend is not None
            and self.backend.num_keyframes <= window
        )

    def _prepare(self, message: KeyframeMessage) -> KeyframeMessage:
        """Parallel mode: rename fused landmarks, drop refused ones, re-base onto corrections
        tracking missed."""
        if not self.parallel:
            return message
        if self._alias or self._refused:
            message.observation_ids, keep = self._renamed(message.observation_ids)
            message.observations = message.observations[keep]
            message.observation_descriptors = message.observation_descriptors[keep]
            message.mono_ids, keep = self._renamed(message.mono_ids, message.observation_ids)
            message.mono_uv = message.mono_uv[keep]
            message.mono_descriptors = message.mono_descriptors[keep]
            message.active_ids, _ = self._renamed(message.active_ids)
        ref, seen = message.reference, message.reference_world_from_cam
        backend = self.backend
        if backend is None or seen is None or ref not in backend.kf_book.in_graph:
            return message
        delta = backend.pose(ref) @ invert_se3(seen)
        if np.allclose(delta, np.eye(4), atol=1e-12):
            return message
        message.world_from_cam = delta @ message.world_from_cam
        pts = message.new_landmark_positions
        if len(pts):
            message.new_landmark_positions = pts @ delta[:3, :3].T + delta[:3, 3]
        return message

    def _renamed(
        self, ids: NDArray[np.int64], taken: NDArray[np.int64] | None = None
    ) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        """Ids with fused duplicates replaced by the kept id, and which rows to keep. A row whose
        new id is already observed, here or in `taken`, is dropped, and so is a landmark the back
        end refused at its creation: tracking drops it when the correction reaches it (as in
        sync mode, before its next keyframe), and until then it must not be created afresh from
        a later keyframe's sighting."""
        alias = self._alias
        new = np.array([alias.get(i, i) for i in ids.tolist()], dtype=np.int64)
        keep = np.ones(len(new), dtype=bool)
        seen = set(taken.tolist()) if taken is not None else set()
        seen |= self._refused
        for row, lid in enumerate(new.tolist()):
            if lid in seen:
                keep[row] = False
            seen.add(lid)
        return new[keep], keep

    def _recalibrate(self, offset: float) -> None:
        """The front end's disparity offset moved: while the map is small, the back end's
        earlier stereo measurements take the new offset too."""
        shift = offset - self._mapped_offset
        if self._will_shift(offset):
            assert self.backend is not None
            self.backend.shift_disparities(shift)
        self._mapped_offset = offset

    def _correction(
        self, messages: list[KeyframeMessage], revision: Revision, ms: float
    ) -> Correction:
        self.revision += 1
        pose_ids, poses = _arrays(revision.keyframe_poses)
        lm_ids, lms = _arrays_points(revision.landmarks)
        return Correction(
            revision=self.revision,
            keyframes=np.array([m.index for m in messages], dtype=np.int64),
            accepted=np.asarray(revision.accepted_per_keyframe, dtype=np.int64),
            pose_ids=pose_ids,
            poses=poses,
            landmark_ids=lm_ids,
            landmarks=lms,
            rejected=revision.rejected,
            dropped=revision.dropped,
            update_ms=revision.report.duration_ms if revision.report is not None else ms,
        )

    def _close(self, hit: PlaceHit) -> Correction:
        """Close a verified loop: every keyframe pose and landmark position comes back."""
        assert self.backend is not None
        closure = close_loop(self.backend, self.mapper.map, hit, self.config.loops.sigmas)
        for duplicate, kept in hit.pairs.tolist():
            self._alias[duplicate] = kept
        for duplicate, kept in list(self._alias.items()):  # chains: a -> b -> c
            while kept in self._alias:
                kept = self._alias[kept]
            self._alias[duplicate] = kept
        self.revision += 1
        pose_ids, poses = _arrays(closure.poses)
        return Correction(
            revision=self.revision,
            pose_ids=pose_ids,
            poses=poses,
            landmark_ids=closure.landmark_ids,
            landmarks=closure.landmarks,
            update_ms=closure.update_ms,
            loop=LoopReport(
                query=hit.query,
                match=hit.match,
                inliers=hit.num_inliers,
                fused=closure.fused,
                pairs=hit.pairs,
                correction_m=closure.correction_m,
                correction_deg=closure.correction_deg,
                method=closure.method,
                update_ms=closure.update_ms,
            ),
        )

    # ------------------------------------------------------------------ the whole map
    def state(self, iterations: int = 0) -> MapState:
        """The whole map after `iterations` extra back-end iterations (written to the map)."""
        if self.backend is not None and iterations:
            self.backend.optimize_more(iterations)
        poses = self.mapper.final_poses()
        if self.backend is not None:
            ids, pts = self.backend.landmarks()
            self.mapper.map.set_landmarks(ids, pts)
        else:
            positions = self.mapper.map.landmarks.position
            ids = np.array(sorted(positions), dtype=np.int64)
            pts = np.array([positions[i] for i in ids.tolist()]).reshape(-1, 3)
        pose_ids, stacked = _arrays(poses)
        return MapState(
            pose_ids,
            stacked,
            ids,
            pts,
            np.array(self.update_ms, dtype=np.float64),
            np.array(self.keyframes_per_update, dtype=np.int64),
            self._covariances(pose_ids),
        )

    def _covariances(self, pose_ids: NDArray[np.int64]) -> FloatArray:
        """(K, 6, 6) the back end's marginal covariance of each keyframe (NaN: none)."""
        covs = np.full((len(pose_ids), 6, 6), np.nan)
        if self.backend is None:
            return covs
        for row, kf in enumerate(pose_ids.tolist()):
            try:
                covs[row] = self.backend.marginal_covariance(kf)
            except (KeyError, UndeterminedPoseError):
                continue  # out of the fixed-lag window, or its pose is free
        return covs


def _arrays_points(points: dict[int, np.ndarray]) -> tuple[NDArray[np.int64], np.ndarray]:
    """{id: (3,)} -> (ids (L,) int64, positions (L, 3) float64)."""
    ids = np.fromiter(points, dtype=np.int64, count=len(points))
    pts = np.array([points[i] for i in ids.tolist()], dtype=np.float64).reshape(-1, 3)
    return ids, pts
