"""The stateful stereo visual-odometry front end, fed one :class:`StereoFrame` at a time.

Per frame: predict the pose with constant velocity, KLT-track the active landmarks from the
previous left image (initial flow from projecting each landmark through the prediction),
stereo-match them in the right image, P3P RANSAC + stereo reprojection refinement against their
world positions, drop outliers, decide on a keyframe. A keyframe's observations, new landmarks
and descriptors come from `vslam.frontend.keyframe_stage`.

Until a frame can start the map (enough triangulated stereo corners), frames are
"not_initialized" and have no pose; the first frame that can defines the world frame. On too few
inliers later on the frame is "lost" (pose = motion prior); following frames first try to re-track
the last good frame's landmarks, then start a new map segment from the current stereo pair at the
predicted pose ("reinitialized").
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Mapping
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frames import StereoFrame
from vslam.frontend.calibrated_stereo import CalibratedStereo
from vslam.frontend.config import FrontendConfig
from vslam.frontend.ego_guard import guard_ego
from vslam.frontend.keyframe_stage import KeyframeStage, Triangulated
from vslam.frontend.keyframes import KeyframePolicy
from vslam.frontend.landmark_table import LandmarkTable
from vslam.frontend.mover_tracks import MovingObject
from vslam.frontend.movers import MoverDetector
from vslam.frontend.pose import estimate_pose
from vslam.frontend.pose_history import PoseHistory
from vslam.frontend.result import FrameResult, Status
from vslam.frontend.tracking import predict_pixels, track_features
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3, transform_points
from vslam.map.landmarks import MapPoints
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = ["NUMERIC_ERRORS", "Relocalizer", "StereoTracker"]

#: (frame index, (N, 3) stereo measurements, (N, 32) descriptors) ->
#: (world_from_cam (4, 4), local map, keyframe index, inliers) or None.
Relocalizer = Callable[
    [int, FloatArray, NDArray[np.uint8]], tuple[FloatArray, MapPoints, int, int] | None
]


#: What OpenCV and NumPy raise when an image or the geometry is degenerate (a frame where
#: they do is "lost"): cv2.error for OpenCV's failed checks, LinAlgError for a singular or
#: non-converging decomposition, FloatingPointError for an invalid operation when NumPy's
#: error state is set to raise. Anything else is a bug and propagates.
NUMERIC_ERRORS: tuple[type[Exception], ...] = (
    cv2.error,
    np.linalg.LinAlgError,
    FloatingPointError,
)


class StereoTracker:
    """Stereo VO front end.

    Usage::

        tracker = StereoTracker(camera, FrontendConfig.kitti())
        for frame in sequence:
            result = tracker.process(frame)
            ...  # back end; then optionally tracker.update_map(...)

    Args:
        camera: rectified stereo camera (image width/height should be set; otherwise they are
            taken from the first frame).
        config: front-end parameters (default: :class:`FrontendConfig` defaults).
    """

    def __init__(self, camera: StereoCamera, config: FrontendConfig | None = None) -> None:
        self.camera = camera
        self.config = config or FrontendConfig()
        self.policy = KeyframePolicy.from_config(self.config)
        if self.config.num_threads is not None:
            cv2.setNumThreads(int(self.config.num_threads))
        self._segment = 0
        self._initialized = False
        self._lost_count = 0
        self._landmarks = LandmarkTable.empty()
        self._prev_img: NDArray[np.uint8] | None = None
        self._poses = PoseHistory()
        self._kf_num = 0  # active landmarks at the last keyframe
        self._fail_counts = (0, 0)
        self._mapping_busy = False  # for the frame in process(): see KeyframePolicy.decide
        #: Corrects every stereo match by the disparity offset it estimates from keyframes.
        self.stereo = CalibratedStereo(camera, self.config)
        self.disparity = self.stereo.estimator
        #: Measures, extends and describes the map at keyframes; hands out landmark ids.
        self.keyframes = KeyframeStage(camera, self.config, self.stereo)
        self._movers = (
            MoverDetector(camera, self.config, self.disparity.correct)
            if self.config.movers.enabled
            else None
        )
        #: Localises a frame in the map: (frame index, (N, 3) stereo measurements, (N, 32)
        #: descriptors) -> (world_from_cam (4, 4), local map to continue with, keyframe index),
        #: or None. Tried after a tracking loss before a new map segment is started.
        self.relocalizer: Relocalizer | None = None
        #: Frames must be localised in an existing map (a reused map): no new map is ever
        #: started from scratch, every frame until then tries to relocalise.
        self.must_relocalize = False
        #: Lost frames that try relocalisation before a new map segment starts.
        self.max_relocalize_frames = 30
        self.relocalize_attempts = 0
        self.last_relocalization: tuple[int, int] | None = None  # (keyframe, inliers)

    # ------------------------------------------------------------------ properties
    @property
    def initialized(self) -> bool:
        """A frame has started the map (frames before it had no pose)."""
        return self._initialized

    @property
    def world_from_cam(self) -> FloatArray | None:
        """(4, 4) pose of the last processed frame (None before the map started)."""
        last = self._poses.last
        return None if last is None else last.copy()

    @property
    def landmark_ids(self) -> NDArray[np.int64]:
        """(N,) int64 ids of the active landmarks."""
        return self._landmarks.ids.copy()

    @property
    def landmark_positions(self) -> FloatArray:
        """(N, 3) float64 world positions of the active landmarks, metres."""
        return self._landmarks.pos.copy()

    @property
    def last_keyframe_index(self) -> int:
        """Frame index of the last keyframe (-1 before the first)."""
        return self._poses.keyframe_index

    # ------------------------------------------------------------------ main entry
    def process(self, frame: StereoFrame, mapping_busy: bool = False) -> FrameResult:
        """Process one rectified stereo frame; never raises on a bad image.

        A frame the front end cannot use (wrong size, or one where OpenCV or NumPy fail on
        degenerate data, see ``NUMERIC_ERRORS``) is "lost", or "not_initialized" before the map
        started. Other exceptions are bugs and propagate.

        Args:
            frame: the next frame (indices should increase).
            mapping_busy: the back end has as many keyframes waiting as it may take: keyframes
                the motion alone asks for wait (back-pressure), those tracking needs do not.
        Returns:
            :class:`FrameResult` (a pose for every frame once the map has started).
        """
        t0 = time.perf_counter()
        self._mapping_busy = mapping_busy
        timings = {"detect": 0.0, "stereo": 0.0, "track": 0.0, "ransac": 0.0}
        predicted = self._poses.predict(frame.timestamp)
        h, w = frame.left.shape
        if self.camera.width <= 0 or self.camera.height <= 0:
            left = dataclasses.replace(self.camera.left, width=w, height=h)
            self.camera = StereoCamera(left, self.camera.baseline)
            self.keyframes.camera = self.camera
        if (h, w) != (self.camera.height, self.camera.width):
            logger.warning(
                "frame %d: image size %dx%d differs from the camera's %dx%d; frame skipped",
                frame.index,
                w,
                h,
                self.camera.width,
                self.camera.height,
            )
            result = self._unusable(frame, predicted, timings)
        else:
            try:
                result = self._process(frame, predicted, timings)
            except NUMERIC_ERRORS as exc:
                logger.warning("frame %d: front end failed (%s)", frame.index, exc)
                result = self._unusable(frame, predicted, timings)
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return result

    def _unusable(
        self, frame: StereoFrame, predicted: FloatArray, timings: dict[str, float]
    ) -> FrameResult:
        """A frame nothing could be measured in: lost, or not initialised before the map."""
        if not self._initialized:
            return self._not_initialized(frame, timings)
        return self._mark_lost(frame, predicted, 0, 0, timings)

    def _process(
        self, frame: StereoFrame, predicted: FloatArray, timings: dict[str, float]
    ) -> FrameResult:
        if not self._initialized:
            if self.must_relocalize:
                res = self._relocalize(frame, timings)
                return res if res is not None else self._not_initialized(frame, timings)
            return self._initialize(frame, predicted, "initialized", timings)
        if self._lost_count > 0:
            # Re-track the last good frame's landmarks through the motion prior; with a
            # relocaliser, for as long as relocalisation is tried.
            window = self.config.max_lost_retrack
            if self.relocalizer is not None:
                window = max(window, self.max_relocalize_frames)
            if self._lost_count <= window and len(self._landmarks):
                res = self._track_with_retry(frame, predicted, timings, recovering=True)
                if res is not None:
                    return res
            if self.relocalizer is not None:
                res = self._relocalize(frame, timings)
                if res is not None:
                    return res
                if self.must_relocalize or self._lost_count < self.max_relocalize_frames:
                    return self._mark_lost(frame, predicted, 0, 0, timings)
            return self._initialize(frame, predicted, "reinitialized", timings)
        res = self._track_with_retry(frame, predicted, timings, recovering=False)
        if res is not None:
            return res
        return self._mark_lost(frame, predicted, *self._fail_counts, timings)

    # ------------------------------------------------------------------ helpers
    def reserve_ids(self, first: int) -> None:
        """New landmarks get ids from `first` on (above a reused map's ids)."""
        self.keyframes.reserve_ids(first)

    def _set_keyframe(self, index: int, pose: FloatArray) -> tuple[int, FloatArray | None]:
        """Make ``index`` the last keyframe; returns (previous index, previous_from_cam)."""
        self._kf_num = len(self._landmarks)
        return self._poses.set_keyframe(index, pose)

    def _not_initialized(self, frame: StereoFrame, timings: dict[str, float]) -> FrameResult:
        """A frame before the map: no pose, nothing kept (the next frame tries to start it)."""
        return FrameResult(
            index=frame.index,
            timestamp=frame.timestamp,
            world_from_cam=None,
            status="not_initialized",
            is_keyframe=False,
            num_tracked=0,
            num_inliers=0,
            timings_ms=timings,
            segment=self._segment,
        )

    def _mark_lost(
        self,
        frame: StereoFrame,
        predicted: FloatArray,
        num_tracked: int,
        num_inliers: int,
        timings: dict[str, float],
    ) -> FrameResult:
        """Lost frame: pose = motion prior; keep the last good image and landmarks for retrack."""
        self._lost_count += 1
        self._poses.push(predicted, frame.timestamp)
        logger.info(
            "frame %d: tracking lost (%d tracked, %d inliers)",
            frame.index,
            num_tracked,
            num_inliers,
        )
        return FrameResult(
            index=frame.index,
            timestamp=frame.timestamp,
            world_from_cam=predicted.copy(),
            status="lost",
            is_keyframe=False,
            num_tracked=num_tracked,
            num_inliers=num_inliers,
            timings_ms=timings,
            segment=self._segment,
            num_landmarks=len(self._landmarks),
        )

    def _relocalize(self, frame: StereoFrame, timings: dict[str, float]) -> FrameResult | None:
        """Localise the frame in the map through `relocalizer`; None when that fails."""
        assert self.relocalizer is not None
        self.relocalize_attempts += 1
        new = self.keyframes.triangulate(frame, np.eye(4), timings)
        if len(new) < self.config.min_init_landmarks:
            return None
        t = time.perf_counter()
        desc = self.keyframes.describe(frame.left, new.landmarks.px)
        found = self.relocalizer(frame.index, new.measurements, desc)
        timings["relocalize"] = timings.get("relocalize", 0.0) + (time.perf_counter() - t) * 1e3
        if found is None:
            return None
        world_from_cam, points, keyframe, inliers = found
        new.landmarks.pos = transform_points(world_from_cam, new.landmarks.pos)
        self.keyframes.local_map = points
        self.last_relocalization = (keyframe, inliers)
        logger.info("frame %d: relocalised against keyframe %d", frame.index, keyframe)
        return self._initialize(frame, world_from_cam, "relocalized", timings, new)

    def _initialize(
        self,
        frame: StereoFrame,
        world_from_cam: FloatArray,
        status: Status,
        timings: dict[str, float],
        new: Triangulated | None = None,
    ) -> FrameResult:
        """Start a (new) map from the current stereo pair at ``world_from_cam`` (or continue
        the map at a relocalised pose), from the `new` landmarks if already triangulated."""
        if new is None:
            new = self.keyframes.triangulate(frame, world_from_cam, timings)
        if len(new) < self.config.min_init_landmarks:
            logger.info("frame %d: initialisation failed (%d landmarks)", frame.index, len(new))
            return self._unusable(frame, world_from_cam, timings)
        update = self.keyframes.start(frame, world_from_cam, new, timings)
        if self._initialized and status == "reinitialized":
            self._segment += 1
        if self._movers is not None:
            self._movers.reset()
        self._initialized = True
        self._lost_count = 0
        self._landmarks = update.landmarks
        self._prev_img = frame.left.copy()
        self._poses.push(world_from_cam, frame.timestamp)
        prev_kf, odom = self._set_keyframe(frame.index, world_from_cam)
        logger.info("frame %d: %s with %d landmarks", frame.index, status, len(new))
        return FrameResult(
            index=frame.index,
            timestamp=frame.timestamp,
            world_from_cam=world_from_cam.copy(),
            status=status,
            is_keyframe=True,
            num_tracked=0,
            num_inliers=0,
            timings_ms=timings,
            keyframe_reason=status,
            previous_keyframe_index=prev_kf,
            previous_keyframe_from_cam=odom,
            segment=self._segment,
            num_landmarks=len(update.landmarks),
            **update.result_fields(),
        )

    def _track_with_retry(
        self,
        frame: StereoFrame,
        predicted: FloatArray,
        timings: dict[str, float],
        recovering: bool,
    ) -> FrameResult | None:
        """Track with the motion prior; on failure retry once with a wide KLT search."""
        res = self._track(frame, predicted, timings, recovering, wide=False)
        if res is None and self.config.wide_retry:
            fail = self._fail_counts
            res = self._track(frame, predicted, timings, recovering, wide=True)
            if res is None:
                self._fail_counts = fail
        return res

    def _track(
        self,
        frame: StereoFrame,
        predicted: FloatArray,
        timings: dict[str, float],
        recovering: bool,
        wide: bool = False,
    ) -> FrameResult | None:
        """Track the active landmarks into ``frame``; None when tracking fails.

        ``wide``: ignore the motion prior for the initial flow (zero flow) and search with
        ``klt_levels_wide`` pyramid levels (for unexpected large motion, e.g. at start-up).
        """
        cfg = self.config
        cam = self.camera
        lm = self._landmarks
        self._fail_counts = (0, 0)
        if self._prev_img is None or len(lm) == 0 or self._prev_img.shape != frame.left.shape:
            return None
        # 1. KLT with the pose-predicted initial flow (or zero flow in wide mode).
        t = time.perf_counter()
        if wide:
            vis_idx = np.arange(len(lm))
            guess, levels = lm.px, cfg.klt_levels_wide
        else:
            guess, visible = predict_pixels(cam.left, predicted, lm.pos, margin=1.0)
            vis_idx = np.flatnonzero(visible)
            guess, levels = guess[vis_idx], cfg.klt_levels
        prev_px = lm.px[vis_idx]
        own = None
        last = self._poses.last
        if self._movers is not None and not (wide or recovering) and last is not None:
            # The mover detector's points go in the same KLT call (one pyramid per image).
            own = self._movers.own_guess(last, predicted)
            prev_px, guess = np.concatenate([prev_px, own[0]]), np.concatenate([guess, own[1]])
        cur_px, ok = track_features(self._prev_img, frame.left, prev_px, cfg, guess, levels=levels)
        own_flow = None if own is None else (cur_px[vis_idx.size :], ok[vis_idx.size :])
        cur_px, ok = cur_px[: vis_idx.size], ok[: vis_idx.size]
        trk = vis_idx[ok]
        cur_px = cur_px[ok]
        timings["track"] += (time.perf_counter() - t) * 1e3
        num_tracked = int(trk.size)
        if num_tracked < cfg.min_inliers:
            self._fail_counts = (num_tracked, 0)
            return None
        pos = lm.pos[trk]
        # 2. Stereo measurements of the tracked points (initialised at the predicted disparity).
        meas = np.full((num_tracked, 3), np.nan)
        meas[:, 0] = cur_px[:, 0]
        meas[:, 2] = cur_px[:, 1]
        have_stereo = cfg.stereo_every_frame and not wide
        if have_stereo:
            t = time.perf_counter()
            meas, _ = self.stereo.tracked(frame, predicted, pos, cur_px)
            timings["stereo"] += (time.perf_counter() - t) * 1e3
        # 3. P3P RANSAC + stereo refinement.
        t = time.perf_counter()
        est = estimate_pose(pos, meas, cam, cfg, prior_world_from_cam=predicted)
        if self._movers is not None:
            last = self._poses.last if self._poses.has_motion and not recovering else None
            ages = (frame.index - lm.born[trk]).astype(np.float64)
            est = guard_ego(est, pos, meas, cam, cfg, predicted, last, ages)
        timings["ransac"] += (time.perf_counter() - t) * 1e3
        if not est.success:
            self._fail_counts = (num_tracked, est.num_inliers)
            return None
        pose = est.world_from_cam
        inl = est.inliers
        kept = lm.subset(trk[inl])
        kept.px = cur_px[inl].astype(np.float32)
        meas = meas[inl]
        num_inliers = int(inl.sum())
        movers = self._detect_movers(
            frame, pose, pos[~inl], cur_px[~inl], recovering, timings, own_flow
        )
        if movers is not None:
            # Landmarks in a mover's image region are not tracked as static ones any more.
            off = ~self._movers.inside_region(kept.px) if self._movers is not None else None
            if off is not None and not off.all():
                kept, meas = kept.subset(off), meas[off]
        # 4. Keyframe decision.
        kf_from_cam = invert_se3(self._poses.keyframe_pose) @ pose
        decision = self.policy.decide(
            num_inliers,
            self._kf_num,
            kf_from_cam,
            frame.index - self._poses.keyframe_index,
            mapping_busy=self._mapping_busy,
        )
        is_kf = decision.is_keyframe or recovering
        reason = decision.reason if decision.is_keyframe else ("recovered" if recovering else "")
        result_kwargs: dict[str, Any] = {}
        if is_kf:
            free = self._movers.free_mask() if self._movers is not None else None
            update = self.keyframes.tracked(
                frame,
                pose,
                kept,
                meas,
                self._poses.keyframe_pose,
                timings,
                measured_right=have_stereo,
                recovering=recovering,
                mask=free,
            )
            pose, kept = update.world_from_cam, update.landmarks
            result_kwargs = update.result_fields()
        self._landmarks = kept
        self._prev_img = frame.left.copy()
        self._lost_count = 0
        self._poses.push(pose, frame.timestamp)
        if is_kf:
            prev_kf, odom = self._set_keyframe(frame.index, pose)
            result_kwargs["previous_keyframe_index"] = prev_kf
            result_kwargs["previous_keyframe_from_cam"] = odom
        return FrameResult(
            index=frame.index,
            timestamp=frame.timestamp,
            world_from_cam=pose.copy(),
            status="tracking",
            is_keyframe=is_kf,
            num_tracked=num_tracked,
            num_inliers=num_inliers,
            timings_ms=timings,
            keyframe_reason=reason,
            keyframe_deferred="" if is_kf else decision.deferred,
            segment=self._segment,
            num_landmarks=len(kept),
            moving_objects=movers or (),
            **result_kwargs,
        )

    def _detect_movers(
        self,
        frame: StereoFrame,
        pose: FloatArray,
        outlier_pos: FloatArray,
        outlier_px: np.ndarray,
        recovering: bool,
        timings: dict[str, float],
        own_flow: tuple[NDArray[np.float32], NDArray[np.bool_]] | None = None,
    ) -> tuple[MovingObject, ...] | None:
        """Moving objects in `frame` from the ego RANSAC's outliers (None: detection is off);
        `own_flow`: the detector's own points as tracked with the landmarks."""
        if self._movers is None:
            return None
        last = self._poses.last
        if recovering or last is None or self._prev_img is None:
            self._movers.reset()  # the last pose is a guess and the last image is older
            return ()
        t = time.perf_counter()
        update = self._movers.update(
            frame, self._prev_img, last, pose, outlier_pos, outlier_px, own_flow
        )
        timings["movers"] = (time.perf_counter() - t) * 1e3
        return update.objects

    # ------------------------------------------------------------------ map interface
    def set_local_map(self, points: MapPoints) -> None:
        """The landmarks to search for at the next keyframe (those of the keyframes covisible
        with the newest one): ids, world positions (metres) and descriptors."""
        self.keyframes.local_map = points

    def update_map(
        self,
        world_from_cam_by_frame: Mapping[int, np.ndarray] | np.ndarray | None = None,
        landmark_positions: Mapping[int, np.ndarray] | tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Apply back-end corrections to keyframe poses and landmark positions.

        The most recent corrected keyframe defines the correction ``delta = new @ old^-1``; the
        current pose and motion prior are re-based with it (current pose = corrected keyframe
        pose composed with the front-end relative pose since that keyframe), as are later
        keyframes and active landmarks created after it that the update does not mention.

        Args:
            world_from_cam_by_frame: {frame index: (4, 4) corrected world_from_cam} for keyframes
                (unknown indices are ignored), or a single (4, 4) pose of the latest keyframe.
            landmark_positions: {landmark id: (3,) world position} or (ids (L,), positions
                (L, 3)); ids that are not active are ignored.
        """
        delta, ref = None, None
        if world_from_cam_by_frame is not None:
            delta, ref = self._poses.correct(world_from_cam_by_frame)
        self._landmarks.correct(landmark_positions, delta, ref)

    def relabel_landmarks(self, pairs: np.ndarray) -> None:
        """Landmarks fused by a loop closure: rows (duplicate id, kept id) (P, 2) int64. Active
        duplicates take the kept id (dropped when the kept one is active too)."""
        self._landmarks = self._landmarks.relabeled(pairs)

    def remove_landmarks(self, ids: np.ndarray) -> None:
        """Drop landmarks (e.g. rejected by the back end) from the active set.

        Args:
            ids: (L,) int64 landmark ids; unknown ids are ignored.
        """
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids.size == 0 or len(self._landmarks) == 0:
            return
        keep = ~np.isin(self._landmarks.ids, ids)
        self._landmarks = self._landmarks.subset(keep)
