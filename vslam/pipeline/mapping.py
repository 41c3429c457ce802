"""Keyframes into the back end and the persistent map; revisions back out.

`Mapper` is the mapping side of the pipeline: it hands each keyframe to iSAM2 (when the back end
is on), records it in the `SlamMap` with its descriptors, writes the back end's revised poses
and positions into the map, and answers the tracker's question "which landmarks should the next
keyframe look for?" (the local map). It holds no tracking state, so it can later run apart from
the tracker.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vslam.backend import Isam2Backend, UpdateReport
from vslam.frontend import FrameResult
from vslam.map import MapKeyframe, MapPoints, SlamMap
from vslam.pipeline.messages import Correction, KeyframeMessage
from vslam.types import FloatArray

log = logging.getLogger(__name__)

__all__ = ["KeyframeLike", "Mapper", "Revision", "StagedKeyframe", "keyframe_record"]


@dataclass
class Revision:
    """What one keyframe changed in the map.

    Attributes:
        keyframe_poses: {frame index: (4, 4) world_from_cam} of the revised keyframes.
        landmarks: {id: (3,) world metres} revised positions of the landmarks asked about.
        rejected: (R,) int64 landmarks of this keyframe the back end refused.
        accepted: measurements the back end took for this keyframe (all, without back end).
        report: the back end's update report (None without back end).
        accepted_per_keyframe: `accepted` split by keyframe, for an update of several.
        dropped: (D,) landmarks asked about that the back end no longer holds.
    """

    keyframe_poses: dict[int, FloatArray]
    landmarks: dict[int, FloatArray]
    rejected: NDArray[np.int64]
    accepted: int
    report: UpdateReport | None = None
    accepted_per_keyframe: list[int] = field(default_factory=list)
    dropped: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))


KeyframeLike = FrameResult | KeyframeMessage
"""What mapping reads of a keyframe (the two share those field names)."""


@dataclass
class StagedKeyframe:
    """A keyframe handed to the back end, waiting for `Mapper.commit`: its map record, its new
    landmarks {id: (3,) world metres} and the measurements the back end accepted."""

    record: MapKeyframe
    new: dict[int, FloatArray]
    accepted: int


def keyframe_record(result: KeyframeLike, time_offset: float = 0.0) -> MapKeyframe:
    """The map's record of a keyframe result: stereo then monocular observations, at the
    map's time (the frame's timestamp plus `time_offset` seconds)."""
    assert result.world_from_cam is not None
    mono = np.full((len(result.mono_ids), 3), np.nan)
    if len(result.mono_ids):
        mono[:, 0] = result.mono_uv[:, 0]
        mono[:, 2] = result.mono_uv[:, 1]
    return MapKeyframe(
        id=result.index,
        timestamp=result.timestamp + time_offset,
        world_from_cam=result.world_from_cam.copy(),
        landmark_ids=np.concatenate([result.observation_ids, result.mono_ids]).astype(np.int64),
        measurements=np.concatenate([result.observations, mono]),
        descriptors=np.concatenate([result.observation_descriptors, result.mono_descriptors]),
    )


class Mapper:
    """The back end (optional) and the persistent map, fed one keyframe at a time.

    Args:
        backend: iSAM2 back end, or None for visual odometry (the map then keeps the front end's
            poses and triangulations).
        slam_map: the map to grow (e.g. a saved map being reused); a new one by default.
        revise_window: most recent keyframes read back after each update.
        local_keyframes: covisible keyframes whose landmarks form the local map.
        mirror: without `backend`, the map mirrors one that mapping keeps in another process:
            every landmark is worth finding again unless a correction said the back end no
            longer holds it (see `absorb`).
    """

    def __init__(
        self,
        backend: Isam2Backend | None,
        slam_map: SlamMap | None = None,
        revise_window: int = 10,
        local_keyframes: int = 10,
        mirror: bool = False,
    ) -> None:
        self.backend = backend
        self.mirror = mirror
        self.dropped: set[int] = set()
        self.map = slam_map if slam_map is not None else SlamMap()
        self.revise_window = revise_window
        self.local_keyframes = local_keyframes
        #: Added to this run's timestamps in the map and the back end, whose time must not go
        #: back: a reused map's keyframes come first (see `seed_backend`).
        self.time_offset = 0.0
        # Without a back end only a reused map's landmarks are worth finding again: this run's
        # keep their first triangulation, drifted with the odometry that made it.
        self._saved_landmarks = frozenset(self.map.landmarks.position)

    def add_keyframe(self, result: KeyframeLike, active_ids: NDArray[np.int64]) -> Revision:
        """Map a keyframe; `active_ids` (A,) are the tracker's active landmarks whose revised
        positions it wants back."""
        return self.commit([self.stage_keyframe(result)], active_ids)

    def stage_keyframe(self, result: KeyframeLike) -> StagedKeyframe:
        """Hand a keyframe to the back end without solving (`commit` solves), or, without back
        end, record it in the map."""
        record = keyframe_record(result, self.time_offset)
        new_ids = result.new_landmark_ids.tolist()
        new = dict(zip(new_ids, result.new_landmark_positions, strict=True))
        backend = self.backend
        if backend is None:
            self.map.add_keyframe(record, new)
            return StagedKeyframe(record, new, record.num_observations)
        odometry = None
        if (
            result.status in ("reinitialized", "lost")
            and result.previous_keyframe_from_cam is not None
        ):
            odometry = result.previous_keyframe_from_cam
        accepted = backend.add_keyframe(
            result.index,
            result.world_from_cam,
            result.observation_ids,
            result.observations,
            mono_ids=result.mono_ids,
            mono_uv=result.mono_uv,
            landmark_guesses=new,
            timestamp=record.timestamp,
            odometry=odometry,
        )
        return StagedKeyframe(record, new, accepted)

    def commit(self, staged: list[StagedKeyframe], active_ids: NDArray[np.int64]) -> Revision:
        """One back-end update for the staged keyframes; the map takes the revised poses and
        positions of the recent keyframes and of `active_ids` (A,) plus the keyframes' own
        landmarks."""
        accepted = [s.accepted for s in staged]
        backend = self.backend
        if backend is None:
            none = np.zeros(0, np.int64)
            return Revision({}, {}, none, sum(accepted), accepted_per_keyframe=accepted)
        report = backend.update()
        # Every keyframe of the update comes back, also when more of them than the window
        # went in together.
        revised = backend.recent_poses(max(self.revise_window, len(staged)))
        asked = np.union1d(
            np.asarray(active_ids, dtype=np.int64),
            np.concatenate([s.record.landmark_ids for s in staged]),
        )
        positions = backend.landmark_positions(asked)
        new = {i: p for s in staged for i, p in s.new.items()}
        rejected = np.array([i for i in new if i not in positions], dtype=np.int64)
        for s in staged:
            self.map.add_keyframe(s.record, {i: p for i, p in s.new.items() if i in positions})
        culled = backend.take_culled()
        if culled:
            # Seen by one keyframe and not again (ORB-SLAM's map-point culling): out of the
            # map, and out of the tracker with the refused ones.
            self.map.remove_landmarks(culled)
            rejected = np.union1d(rejected, np.asarray(culled, dtype=np.int64))
        self.map.set_poses(revised)
        if positions:
            ids = np.fromiter(positions, np.int64, count=len(positions))
            self.map.set_landmarks(ids, np.array(list(positions.values())))
        dropped = np.array([i for i in asked.tolist() if i not in positions], dtype=np.int64)
        return Revision(
            revised, positions, rejected, sum(accepted), report, accepted, dropped=dropped
        )

    def local_map(self, reference: int, exclude: NDArray[np.int64]) -> MapPoints:
        """Landmarks the keyframe after `reference` should search for: those of `reference`'s
        covisible keyframes that are not in `exclude`, at their latest positions (only those
        the back end still holds, when it is on)."""
        points = self.map.local_map(reference, exclude, self.local_keyframes)
        if len(points) == 0:
            return points
        if self.backend is None:
            if self.mirror:
                keep = np.array([i not in self.dropped for i in points.ids.tolist()], bool)
            else:
                keep = np.array([i in self._saved_landmarks for i in points.ids.tolist()], bool)
            return MapPoints(points.ids[keep], points.positions[keep], points.descriptors[keep])
        current = self.backend.landmark_positions(points.ids)
        keep = np.array([i in current for i in points.ids.tolist()], dtype=bool)
        if not keep.any():
            return MapPoints.empty()
        ids = points.ids[keep]
        positions = np.array([current[i] for i in ids.tolist()])
        return MapPoints(ids, positions, points.descriptors[keep])

    def absorb(self, correction: Correction) -> None:
        """Mirror mode: write a correction from mapping into this map (poses, positions, refused
        and culled landmarks, a loop's fused landmarks)."""
        if correction.loop is not None:
            for duplicate, kept in correction.loop.pairs.tolist():
                self.map.fuse(duplicate, kept)
        self.map.set_poses(correction.pose_dict)
        self.map.set_landmarks(correction.landmark_ids, correction.landmarks)
        if len(correction.rejected):
            self.map.remove_landmarks(correction.rejected.tolist())
        self.dropped.update(correction.dropped.tolist())

    def start_after_map(self) -> None:
        """This run's keyframes come after the map's in time (the back end's clock must not go
        back): set `time_offset` past the map's last keyframe."""
        if self.map.keyframes:
            last = max(kf.timestamp for kf in self.map.keyframes.values())
            self.time_offset = last + 1.0

    def seed_backend(self) -> None:
        """Put a reused map's keyframes and landmarks into the back end (when it is on), in
        their saved order, so that new keyframes can observe them and close loops with them."""
        self.start_after_map()
        backend = self.backend
        if backend is None:
            return
        known = self.map.landmarks.position
        seen: set[int] = set()
        for kf_id in self.map.keyframe_ids:
            kf = self.map.keyframes[kf_id]
            have = np.array([i in known for i in kf.landmark_ids.tolist()], dtype=bool)
            stereo = have & kf.stereo_mask
            mono = have & ~kf.stereo_mask
            ids = kf.landmark_ids[stereo]
            guesses = {i: known[i] for i in kf.landmark_ids[have].tolist() if i not in seen}
            seen.update(guesses)
            backend.add_keyframe(
                kf_id,
                kf.world_from_cam,
                ids,
                kf.measurements[stereo],
                mono_ids=kf.landmark_ids[mono],
                mono_uv=kf.measurements[mono][:, [0, 2]],
                landmark_guesses=guesses,
                timestamp=kf.timestamp,
            )
            backend.update()
        log.info("seeded the back end with %d saved keyframes", len(self.map))

    def next_landmark_id(self) -> int:
        """An id above every landmark id the map has used (ids are never reused)."""
        top = max(self.map.landmarks.position, default=-1)
        for kf in self.map.keyframes.values():
            if len(kf.landmark_ids):
                top = max(top, int(kf.landmark_ids.max()))
        return top + 1

    def nearest_keyframes(self, world_from_cam: FloatArray, count: int = 1) -> list[int]:
        """The `count` map keyframes whose camera centres are nearest to that pose's."""
        if not self.map.keyframes:
            return []
        ids = list(self.map.keyframes)
        centres = np.array([self.map.keyframes[k].world_from_cam[:3, 3] for k in ids])
        order = np.argsort(np.linalg.norm(centres - world_from_cam[:3, 3], axis=1), kind="stable")
        return [ids[i] for i in order[:count].tolist()]

    def final_poses(self) -> dict[int, FloatArray]:
        """Every keyframe's latest pose (the back end's where it has one), also written to the
        map."""
        poses = {k: kf.world_from_cam for k, kf in self.map.keyframes.items()}
        if self.backend is not None:
            optimised = self.backend.poses()
            poses.update(optimised)
            self.map.set_poses(optimised)
        return poses
