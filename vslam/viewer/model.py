"""The viewer's picture of the run: keyframes, frames, landmarks, folded from pipeline events.

`MapModel` is plain numpy, independent of viser, and is owned by one thread (the viewer's
publisher); `SlamViewer` hands it the events the pipeline emitted, in order.

Frames are stored relative to the keyframe that was current when they were tracked
(`kf_from_cam`), so when iSAM2 revises a keyframe the frames attached to it move with it, as
they do in `Pipeline.finish()`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vslam.frontend.mover_tracks import MovingObject
from vslam.geometry.camera import PinholeCamera
from vslam.geometry.se3 import invert_se3
from vslam.pipeline.events import (
    Event,
    FrameTracked,
    KeyframeAdded,
    LoopClosed,
    MapUpdated,
    MovingObjects,
    RelocalizationFailed,
    Relocalized,
    TrackingLost,
)
from vslam.types import FloatArray
from vslam.viewer.marks import LoopMarks
from vslam.viewer.viser_adapter import camera_up

log = logging.getLogger(__name__)

UNKNOWN_GREY = 128


def _grown(arr: np.ndarray, needed: int, fill: object = 0) -> np.ndarray:
    """`arr` with room for at least `needed` rows along axis 0 (capacity doubled)."""
    if needed <= len(arr):
        return arr
    cap = max(needed, 2 * len(arr), 16)
    out = np.full((cap,) + arr.shape[1:], fill, dtype=arr.dtype)
    out[: len(arr)] = arr
    return out


class _IdIndex:
    """Landmark id -> slot: a direct table for ids in [0, 2^26), a dict for any others."""

    DIRECT_MAX = 1 << 26

    def __init__(self) -> None:
        self._table = np.zeros(0, np.int64)
        self._extra: dict[int, int] = {}

    def lookup(self, ids: NDArray[np.int64]) -> NDArray[np.int64]:
        """(M,) slots of `ids`, -1 for unknown ones."""
        out = np.full(len(ids), -1, np.int64)
        direct = (ids >= 0) & (ids < self.DIRECT_MAX)
        d = ids[direct]
        known = np.full(len(d), -1, np.int64)
        inside = d < len(self._table)
        known[inside] = self._table[d[inside]]
        out[direct] = known
        if not direct.all():
            out[~direct] = [self._extra.get(i, -1) for i in ids[~direct].tolist()]
        return out

    def assign(self, ids: NDArray[np.int64], slots: NDArray[np.int64]) -> None:
        direct = (ids >= 0) & (ids < self.DIRECT_MAX)
        d = ids[direct]
        if len(d):
            top = int(d.max()) + 1
            if top > len(self._table):
                self._table = _grown(self._table, top, -1)
            self._table[d] = slots[direct]
        if not direct.all():
            self._extra.update(zip(ids[~direct].tolist(), slots[~direct].tolist(), strict=True))


@dataclass(frozen=True)
class RunStatus:
    """Counters shown in the panel.

    Attributes:
        frame: index of the latest frame (-1 before the first). frames: frames tracked.
        fps: pipeline frames per second. status: latest tracking status.
        keyframes: keyframe count. landmarks: landmark count. lost: frames with lost tracking.
        update_ms: duration of the latest back-end update, milliseconds.
        loops: loop closures. relocalizations: frames relocalised in the map.
        moving_objects: moving objects shown now. mover_tracks: distinct moving objects seen.
    """

    frame: int
    frames: int
    fps: float
    status: str
    keyframes: int
    landmarks: int
    lost: int
    update_ms: float
    loops: int = 0
    relocalizations: int = 0
    moving_objects: int = 0
    mover_tracks: int = 0


class MapModel:
    """Latest state of the map, frames and ground truth.

    Args:
        intrinsics: left camera; with it, new landmarks get the grey level they have in their
            keyframe's left image (when that image is passed to `apply`).
    """

    def __init__(self, intrinsics: PinholeCamera | None = None) -> None:
        self.intrinsics = intrinsics
        # Keyframes: frame index -> slot in _kf_pose; creation order in _kf_order.
        self._kf_slot: dict[int, int] = {}
        self._kf_order: list[int] = []
        self._kf_pose = np.zeros((0, 4, 4))
        self._dirty_kf: set[int] = set()
        self._removed_kf: list[int] = []
        # Frames: index, reference keyframe slot (-1: pose is absolute), kf_from_cam.
        self._n = 0
        self._frame_index = np.zeros(0, np.int64)
        self._frame_ref = np.zeros(0, np.int64)
        self._frame_rel = np.zeros((0, 4, 4))
        # Landmarks: id -> slot; position, grey level and liveness per slot.
        self._lm_slot = _IdIndex()
        self._lm_id = np.zeros(0, np.int64)
        self._lm_pos = np.zeros((0, 3))
        self._lm_grey = np.zeros(0, np.uint8)
        self._lm_alive = np.zeros(0, bool)
        self._n_lm_slots = 0
        self._n_alive = 0
        self._pending_new_ids: NDArray[np.int64] | None = None
        # Ground truth (world_from_cam per frame index, in the ground truth's own world) and the
        # transform placing it in the estimate's world (anchored at the first frame).
        self._gt_raw: FloatArray | None = None
        self._gt: FloatArray | None = None
        # Status.
        self._status = "waiting"
        self._fps = 0.0
        self._lost = 0
        self._update_ms = 0.0
        self._up: FloatArray | None = None
        self._poses_cache: tuple[int, FloatArray] | None = None
        # Loop edges and relocalised frames (by frame index; drawn at their latest poses).
        self.marks = LoopMarks()
        # Moving objects of the latest frame that had any (cleared by the next frame without).
        self._movers: tuple[MovingObject, ...] = ()
        self._movers_frame = -1
        self._mover_ids: set[int] = set()
        self.movers_version = 0
        # Bumped whenever what they describe changes (the viewer compares them).
        self.frames_version = 0
        self.landmarks_version = 0
        self.keyframes_version = 0
        self.ground_truth_version = 0

    # ------------------------------------------------------------------ events
    def apply(self, event: Event, image: NDArray[np.uint8] | None = None) -> None:
        """Fold one pipeline event into the model.

        Args:
            event: any pipeline `Event`.
            image: (H, W) uint8 left image of a KeyframeAdded's frame, for landmark grey levels.
        """
        if isinstance(event, FrameTracked):
            self._on_frame(event)
        elif isinstance(event, KeyframeAdded):
            self._on_keyframe(event, image)
        elif isinstance(event, MapUpdated):
            self._on_map(event)
        elif isinstance(event, LoopClosed):
            self._on_loop(event)
        elif isinstance(event, Relocalized):
            self.marks.add_relocalization(event.index, event.match_index, event.world_from_cam)
            self._status = "relocalized"
        elif isinstance(event, TrackingLost | RelocalizationFailed):
            self._status = "lost"
        elif isinstance(event, MovingObjects):
            self.set_moving_objects(event.objects, event.index)

    def set_moving_objects(self, objects: tuple[MovingObject, ...], frame: int = -1) -> None:
        """Show `objects` (replacing those shown) as the moving objects of frame `frame`
        (-1: of no particular frame, e.g. every track as last seen in a replayed run)."""
        self._movers = tuple(objects)
        self._movers_frame = int(frame)
        self._mover_ids.update(int(o.object_id) for o in objects)
        self.movers_version += 1

    def _on_frame(self, ev: FrameTracked) -> None:
        if self._movers and self._movers_frame >= 0 and ev.index != self._movers_frame:
            self._movers = ()  # a frame without a MovingObjects event has no moving object
            self.movers_version += 1
        if ev.world_from_cam is None:  # no map yet: a status, nothing to draw
            self._status, self._fps = ev.status, float(ev.fps)
            return
        pose = np.asarray(ev.world_from_cam, dtype=np.float64)
        if ev.is_keyframe and ev.index not in self._kf_slot:
            self._set_keyframe(ev.index, pose)  # visual odometry only: no KeyframeAdded
        if ev.index in self._kf_slot:
            ref, rel = self._kf_slot[ev.index], np.eye(4)
        elif self._kf_order:
            ref = self._kf_slot[self._kf_order[-1]]
            rel = invert_se3(self._kf_pose[ref]) @ pose
        else:
            ref, rel = -1, pose
        self._append_frames(np.array([ev.index]), np.array([ref]), rel[None])
        self._status = ev.status
        self._fps = float(ev.fps)
        if ev.status == "lost":
            self._lost += 1
        if self._up is None:
            self._up = self._compute_up()

    def _on_keyframe(self, ev: KeyframeAdded, image: NDArray[np.uint8] | None) -> None:
        pose = np.asarray(ev.world_from_cam, dtype=np.float64)
        self._set_keyframe(ev.index, pose)
        ids = np.asarray(ev.new_landmark_ids, dtype=np.int64).ravel()
        pts = np.asarray(ev.new_landmark_positions, dtype=np.float64).reshape(-1, 3)
        grey = self._grey_levels(pose, pts, image)
        self._upsert_landmarks(ids, pts, grey)
        self._pending_new_ids = ids

    def _on_map(self, ev: MapUpdated) -> None:
        for index, pose in ev.keyframe_poses.items():
            self._set_keyframe(int(index), np.asarray(pose, dtype=np.float64))
        ids = np.asarray(ev.landmark_ids, dtype=np.int64).ravel()
        pts = np.asarray(ev.landmark_positions, dtype=np.float64).reshape(-1, 3)
        self._upsert_landmarks(ids, pts, None)
        # Landmarks of the keyframe just added that the back end did not keep (they are missing
        # from the update that follows it) were rejected: drop them.
        if self._pending_new_ids is not None and len(self._pending_new_ids):
            rejected = self._pending_new_ids[~np.isin(self._pending_new_ids, ids)]
            self._remove_landmarks(rejected)
        self._pending_new_ids = None
        self._update_ms = float(ev.update_ms)
        self.frames_version += 1  # frames hang off keyframes that may have moved

    def _on_loop(self, ev: LoopClosed) -> None:
        # The corrected keyframes move their existing frustums and the frames attached to them.
        for index, pose in ev.keyframe_poses.items():
            self._set_keyframe(int(index), np.asarray(pose, dtype=np.float64))
        self.marks.add_loop(ev.query_index, ev.match_index)
        self._update_ms = float(ev.update_ms)

    # ------------------------------------------------------------------ whole runs
    def load_run(
        self,
        frame_indices: np.ndarray,
        world_from_cam: np.ndarray,
        keyframe_indices: np.ndarray,
        landmarks: np.ndarray,
        landmark_grey: np.ndarray | None = None,
        landmark_ids: np.ndarray | None = None,
        fps: float | None = None,
        status: str | None = None,
        lost: int | None = None,
    ) -> None:
        """Replace the state by a finished run (final poses move the existing keyframes).

        Args:
            frame_indices: (N,) frame index of every pose. world_from_cam: (N, 4, 4) poses.
            keyframe_indices: (K,) frame indices of the keyframes (a subset of frame_indices).
            landmarks: (L, 3) metres. landmark_grey: (L,) uint8 grey levels (None: unknown).
            landmark_ids: (L,) ids (None: 0..L-1). fps, status, lost: panel values.
        """
        idx = np.asarray(frame_indices, dtype=np.int64).ravel()
        poses = np.asarray(world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
        if len(idx) != len(poses):
            raise ValueError(f"{len(idx)} frame indices for {len(poses)} poses")
        row_of = {int(i): r for r, i in enumerate(idx.tolist())}
        kfs = [int(k) for k in np.asarray(keyframe_indices, dtype=np.int64).ravel().tolist()]
        missing = [k for k in kfs if k not in row_of]
        if missing:
            raise ValueError(f"keyframes {missing[:5]} are not among the frames")
        keep = set(kfs)
        for k in [k for k in self._kf_order if k not in keep]:
            self._removed_kf.append(k)
        old_poses = {k: self._kf_pose[self._kf_slot[k]] for k in self._kf_order if k in keep}
        self._kf_slot, self._kf_order, self._kf_pose = {}, [], np.zeros((0, 4, 4))
        for k in kfs:
            pose = poses[row_of[k]]
            self._set_keyframe(k, pose)
            if k in old_poses and np.array_equal(old_poses[k], pose):
                self._dirty_kf.discard(k)
        self._dirty_kf -= set(self._removed_kf)
        self._n = 0
        refs = np.array([self._kf_slot.get(int(i), -1) for i in idx.tolist()], dtype=np.int64)
        rel = np.where((refs >= 0)[:, None, None], np.eye(4)[None], poses)
        self._append_frames(idx, refs, rel)
        pts = np.asarray(landmarks, dtype=np.float64).reshape(-1, 3)
        ids = (
            np.arange(len(pts), dtype=np.int64)
            if landmark_ids is None
            else np.asarray(landmark_ids, dtype=np.int64).ravel()
        )
        grey = (
            np.full(len(pts), UNKNOWN_GREY, np.uint8)
            if landmark_grey is None
            else np.asarray(landmark_grey, dtype=np.uint8).ravel()
        )
        self._lm_slot, self._n_lm_slots, self._n_alive = _IdIndex(), 0, 0
        self._lm_alive[:] = False
        self._upsert_landmarks(ids, pts, grey)
        self._pending_new_ids = None
        if fps is not None:
            self._fps = float(fps)
        if status is not None:
            self._status = status
        if lost is not None:
            self._lost = int(lost)
        self._up = self._compute_up()
        self._gt = None
        self._anchor_ground_truth()

    def set_ground_truth(self, world_from_cam: np.ndarray | None) -> None:
        """Ground truth (N, 4, 4) per frame index, in its own world frame (None clears it).

        It is drawn in the estimate's world: anchored so both agree at the first frame.
        """
        if world_from_cam is None:
            self._gt_raw = self._gt = None
        else:
            gt = np.asarray(world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
            self._gt_raw = gt if np.isfinite(gt).all() else None
            self._gt = None
            self._anchor_ground_truth()
        self.ground_truth_version += 1

    # ------------------------------------------------------------------ internals
    def _set_keyframe(self, index: int, pose: FloatArray) -> None:
        slot = self._kf_slot.get(index)
        if slot is None:
            slot = len(self._kf_order)
            self._kf_pose = _grown(self._kf_pose, slot + 1)
            self._kf_slot[index] = slot
            self._kf_order.append(index)
            self.keyframes_version += 1
        elif np.array_equal(self._kf_pose[slot], pose):
            return
        self._kf_pose[slot] = pose
        self._dirty_kf.add(index)
        self.frames_version += 1

    def _append_frames(self, idx: np.ndarray, refs: np.ndarray, rel: np.ndarray) -> None:
        n0, n1 = self._n, self._n + len(idx)
        self._frame_index = _grown(self._frame_index, n1)
        self._frame_ref = _grown(self._frame_ref, n1)
        self._frame_rel = _grown(self._frame_rel, n1)
        self._frame_index[n0:n1] = idx
        self._frame_ref[n0:n1] = refs
        self._frame_rel[n0:n1] = rel
        self._n = n1
        if n0 == 0:
            self._anchor_ground_truth()
        self.frames_version += 1

    def _upsert_landmarks(self, ids: np.ndarray, pts: np.ndarray, grey: np.ndarray | None) -> None:
        if not len(ids):
            return
        keep = np.isfinite(pts).all(axis=1)
        uniq, last = np.unique(ids[::-1], return_index=True)
        if len(uniq) != len(ids):  # an id twice in one batch: its last entry wins
            once = np.zeros(len(ids), bool)
            once[len(ids) - 1 - last] = True
            keep &= once
        ids, pts = ids[keep], pts[keep]
        grey = grey[keep] if grey is not None else None
        slots = self._lm_slot.lookup(ids)
        new = slots < 0
        n_new = int(new.sum())
        if n_new:
            start = self._n_lm_slots
            need = start + n_new
            self._lm_id = _grown(self._lm_id, need)
            self._lm_pos = _grown(self._lm_pos, need)
            self._lm_grey = _grown(self._lm_grey, need, UNKNOWN_GREY)
            self._lm_alive = _grown(self._lm_alive, need, False)
            new_slots = np.arange(start, need, dtype=np.int64)
            slots[new] = new_slots
            self._lm_slot.assign(ids[new], new_slots)
            self._lm_id[new_slots] = ids[new]
            self._lm_grey[new_slots] = UNKNOWN_GREY if grey is None else grey[new]
            self._n_lm_slots = need
        revived = ~self._lm_alive[slots]
        self._n_alive += int(revived.sum())
        self._lm_alive[slots] = True
        self._lm_pos[slots] = pts
        if grey is not None:
            self._lm_grey[slots[~new]] = grey[~new]
        self.landmarks_version += 1

    def _remove_landmarks(self, ids: np.ndarray) -> None:
        s = self._lm_slot.lookup(np.asarray(ids, dtype=np.int64))
        s = s[s >= 0]
        if not len(s):
            return
        self._n_alive -= int(self._lm_alive[s].sum())
        self._lm_alive[s] = False
        self.landmarks_version += 1

    def _grey_levels(
        self, world_from_cam: FloatArray, pts: FloatArray, image: NDArray[np.uint8] | None
    ) -> NDArray[np.uint8] | None:
        """(M,) grey levels of world points in `image` (UNKNOWN_GREY outside it), or None."""
        cam = self.intrinsics
        if image is None or cam is None or not len(pts):
            return None
        cam_from_world = invert_se3(world_from_cam)
        pc = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        z = pc[:, 2]
        front = z > 1e-6
        safe_z = np.where(front, z, 1.0)
        u = np.round(cam.fx * pc[:, 0] / safe_z + cam.cx).astype(np.int64)
        v = np.round(cam.fy * pc[:, 1] / safe_z + cam.cy).astype(np.int64)
        h, w = image.shape[:2]
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        grey = np.full(len(pts), UNKNOWN_GREY, np.uint8)
        grey[inside] = image[v[inside], u[inside]]
        return grey

    def _compute_up(self) -> FloatArray | None:
        if self._kf_order:
            return camera_up(self._kf_pose[: len(self._kf_order)])
        if self._n:
            return camera_up(self.frame_poses()[:1])
        return None

    def _anchor_ground_truth(self) -> None:
        if self._gt_raw is None or self._n == 0 or self._gt is not None:
            return
        first = int(self._frame_index[0])
        if first >= len(self._gt_raw):
            log.warning("ground truth has %d poses, first frame is %d", len(self._gt_raw), first)
            return
        anchor = self.frame_poses()[0] @ invert_se3(self._gt_raw[first])
        self._gt = anchor[None] @ self._gt_raw
        self.ground_truth_version += 1

    # ------------------------------------------------------------------ read access
    @property
    def keyframe_indices(self) -> list[int]:
        """Frame indices of the keyframes, in creation order."""
        return list(self._kf_order)

    def keyframe_pose(self, index: int) -> FloatArray:
        """world_from_cam (4, 4) of keyframe `index` (KeyError if unknown)."""
        return self._kf_pose[self._kf_slot[index]].copy()

    def keyframe_age(self, index: int) -> int:
        """How many keyframes were created after keyframe `index`."""
        return len(self._kf_order) - 1 - self._kf_slot[index]

    def take_dirty_keyframes(self) -> list[int]:
        """Keyframes created or moved since the last call, in creation order."""
        dirty = sorted(self._dirty_kf, key=self._kf_slot.__getitem__)
        self._dirty_kf.clear()
        return dirty

    def take_removed_keyframes(self) -> list[int]:
        """Keyframes dropped (by `load_run`) since the last call."""
        removed, self._removed_kf = self._removed_kf, []
        return removed

    @property
    def num_frames(self) -> int:
        return self._n

    def frame_indices(self) -> NDArray[np.int64]:
        """(N,) frame index of every frame, in processing order."""
        return self._frame_index[: self._n].copy()

    def frame_poses(self) -> FloatArray:
        """(N, 4, 4) world_from_cam of every frame with the latest keyframe poses."""
        cached = self._poses_cache
        if cached is not None and cached[0] == self.frames_version:
            return cached[1].copy()
        poses = self._compute_frame_poses()
        self._poses_cache = (self.frames_version, poses)
        return poses.copy()

    def _compute_frame_poses(self) -> FloatArray:
        n = self._n
        refs = self._frame_ref[:n]
        rel = self._frame_rel[:n]
        out = rel.copy()
        attached = refs >= 0
        if attached.any():
            out[attached] = self._kf_pose[refs[attached]] @ rel[attached]
        return out

    def current_pose(self) -> FloatArray | None:
        """world_from_cam (4, 4) of the latest frame, or None before the first."""
        if self._n == 0:
            return None
        ref = int(self._frame_ref[self._n - 1])
        rel = self._frame_rel[self._n - 1]
        return self._kf_pose[ref] @ rel if ref >= 0 else rel.copy()

    @property
    def last_frame_index(self) -> int:
        return int(self._frame_index[self._n - 1]) if self._n else -1

    def landmarks(self) -> tuple[FloatArray, NDArray[np.uint8]]:
        """(positions (L, 3) metres, grey levels (L,) uint8) of the current landmarks."""
        alive = self._lm_alive[: self._n_lm_slots]
        return self._lm_pos[: self._n_lm_slots][alive], self._lm_grey[: self._n_lm_slots][alive]

    def landmark_table(self) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.uint8]]:
        """(ids (L,), positions (L, 3) metres, grey levels (L,) uint8) of the current landmarks."""
        n = self._n_lm_slots
        alive = self._lm_alive[:n]
        return self._lm_id[:n][alive], self._lm_pos[:n][alive], self._lm_grey[:n][alive]

    def loop_segments(self) -> FloatArray:
        """(E, 2, 3) metres: the camera centres of the two keyframes of every loop edge (query
        first) at their latest poses; edges with a keyframe not (yet) in the model are left out.
        """
        slot = self._kf_slot
        ends = [
            (self._kf_pose[slot[e.query], :3, 3], self._kf_pose[slot[e.match], :3, 3])
            for e in self.marks.loops
            if e.query in slot and e.match in slot
        ]
        return np.array(ends, dtype=np.float64).reshape(-1, 2, 3)

    def relocalization_positions(self) -> tuple[NDArray[np.int64], FloatArray]:
        """(frame indices (R,), camera centres (R, 3) metres) of the relocalised frames: the
        frame's latest pose once it is in the model, the pose the relocalisation reported until
        then (left out when neither is known)."""
        marks = self.marks.relocalizations
        idx = np.array([m.index for m in marks], dtype=np.int64)
        pos = np.array([m.world_from_cam[:3, 3] for m in marks], dtype=np.float64).reshape(-1, 3)
        if len(idx) and self._n:
            frames = self._frame_index[: self._n]
            order = np.argsort(frames, kind="stable")
            at = np.minimum(np.searchsorted(frames[order], idx), self._n - 1)
            found = frames[order[at]] == idx
            pos[found] = self.frame_poses()[order[at[found]], :3, 3]
        known = np.isfinite(pos).all(axis=1)  # a replayed mark whose frame is not shown
        return idx[known], pos[known]

    def moving_objects(self) -> tuple[MovingObject, ...]:
        """The moving objects shown now (those of the latest frame, while it is the latest)."""
        return self._movers

    @property
    def num_landmarks(self) -> int:
        return self._n_alive

    def ground_truth_positions(self) -> FloatArray | None:
        """(M, 3) ground-truth camera centres up to the latest frame, in the estimate's world."""
        if self._gt is None or self._n == 0:
            return None
        return self._gt[: self.last_frame_index + 1, :3, 3].copy()

    @property
    def up(self) -> FloatArray:
        """Unit up direction (3,) of the estimate's world (cameras' mean -y axis)."""
        return self._up if self._up is not None else np.array([0.0, 0.0, 1.0])

    def status(self) -> RunStatus:
        return RunStatus(
            frame=self.last_frame_index,
            frames=self._n,
            fps=self._fps,
            status=self._status,
            keyframes=len(self._kf_order),
            landmarks=self._n_alive,
            lost=self._lost,
            update_ms=self._update_ms,
            loops=len(self.marks.loops),
            relocalizations=len(self.marks.relocalizations),
            moving_objects=len(self._movers),
            mover_tracks=len(self._mover_ids),
        )
