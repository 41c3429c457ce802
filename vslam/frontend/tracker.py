"""The stateful stereo visual-odometry front end, fed one :class:`StereoFrame` at a time.

Per frame: predict the pose with constant velocity, KLT-track the active landmarks from the
previous left image (initial flow from projecting each landmark through the prediction),
stereo-match them in the right image, P3P RANSAC + stereo reprojection refinement against their
world positions, drop outliers, decide on a keyframe. At a keyframe: report the stereo (and
monocular) observations of the tracked inliers, detect new corners in empty grid cells,
stereo-match and triangulate them and register them as new landmarks.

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
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from vslam.frames import StereoFrame
from vslam.frontend.config import FrontendConfig
from vslam.frontend.features import detect_features
from vslam.frontend.keyframes import KeyframePolicy
from vslam.frontend.pose import estimate_pose
from vslam.frontend.stereo import match_stereo
from vslam.frontend.tracking import predict_pixels, track_features
from vslam.geometry.camera import StereoCamera
from vslam.geometry.resection import refine_pose, stereo_residuals
from vslam.geometry.se3 import invert_se3, make_se3, transform_points
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

Status = Literal["not_initialized", "initialized", "tracking", "lost", "reinitialized"]

#: What OpenCV and NumPy raise when an image or the geometry is degenerate (a frame where
#: they do is "lost"): cv2.error for OpenCV's failed checks, LinAlgError for a singular or
#: non-converging decomposition, FloatingPointError for an invalid operation when NumPy's
#: error state is set to raise. Anything else is a bug and propagates.
NUMERIC_ERRORS: tuple[type[Exception], ...] = (
    cv2.error,
    np.linalg.LinAlgError,
    FloatingPointError,
)

_MAX_KF_HISTORY = 500


def _ids(n: int = 0) -> NDArray[np.int64]:
    return np.zeros(n, np.int64)


@dataclass(frozen=True)
class FrameResult:
    """Front-end output for one frame.

    Attributes:
        index: frame index. timestamp: seconds.
        world_from_cam: (4, 4) float64 front-end pose estimate of the left camera; None while
            ``status`` is ``"not_initialized"``.
        status: ``"not_initialized"`` (no map yet: the frame could not start one, no pose),
            ``"initialized"`` (first map), ``"tracking"``, ``"lost"`` (pose = motion prior) or
            ``"reinitialized"`` (new map segment placed at the predicted pose).
        is_keyframe: the frame is a keyframe (observations and new landmarks are filled).
        num_tracked: landmarks KLT-tracked into this frame (before RANSAC).
        num_inliers: pose inliers (landmarks kept).
        timings_ms: per-stage wall time, ms: ``detect``, ``stereo``, ``track``, ``ransac``,
            ``total``.
        observation_ids: (K,) int64 landmark ids with a stereo measurement in this keyframe
            (tracked inliers with a valid right match, then the new landmarks).
        observations: (K, 3) float64 (uL, uR, v) px, rows matching ``observation_ids``.
        mono_ids: (J,) int64 tracked inliers of this keyframe without a valid right match.
        mono_uv: (J, 2) float64 their left-image (u, v) px.
        new_landmark_ids: (M,) int64 landmarks created at this keyframe (unique, increasing,
            never reused; a subset of ``observation_ids``).
        new_landmark_positions: (M, 3) float64 their world positions, metres.
        keyframe_reason: trigger of the keyframe decision (``""`` for non-keyframes).
        previous_keyframe_index: for keyframes, the frame index of the previous keyframe (-1 for
            the first keyframe and for non-keyframes).
        previous_keyframe_from_cam: for keyframes after the first, the (4, 4) front-end relative
            pose from the previous keyframe (odometry; across a tracking loss it is the motion
            prior that joins the new map segment); None otherwise.
        segment: map segment counter, incremented at every re-initialisation.
        num_landmarks: active landmarks after this frame.
    """

    index: int
    timestamp: float
    world_from_cam: FloatArray | None
    status: Status
    is_keyframe: bool
    num_tracked: int
    num_inliers: int
    timings_ms: dict[str, float]
    observation_ids: NDArray[np.int64] = field(default_factory=_ids)
    observations: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    mono_ids: NDArray[np.int64] = field(default_factory=_ids)
    mono_uv: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    new_landmark_ids: NDArray[np.int64] = field(default_factory=_ids)
    new_landmark_positions: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    keyframe_reason: str = ""
    previous_keyframe_index: int = -1
    previous_keyframe_from_cam: FloatArray | None = None
    segment: int = 0
    num_landmarks: int = 0

    @property
    def cam_from_world(self) -> FloatArray | None:
        """(4, 4) inverse of ``world_from_cam`` (None without a pose)."""
        return None if self.world_from_cam is None else invert_se3(self.world_from_cam)


@dataclass
class _Landmarks:
    """Active landmarks (ids sorted increasing).

    ids (N,) int64; pos (N, 3) world metres; px (N, 2) float32 left pixel in the last tracked
    image; born (N,) int64 frame index of creation; weight (N,) fusion weight.
    """

    ids: NDArray[np.int64]
    pos: FloatArray
    px: NDArray[np.float32]
    born: NDArray[np.int64]
    weight: FloatArray

    @classmethod
    def empty(cls) -> _Landmarks:
        return cls(_ids(), np.zeros((0, 3)), np.zeros((0, 2), np.float32), _ids(), np.zeros(0))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def subset(self, sel: np.ndarray) -> _Landmarks:
        return _Landmarks(
            self.ids[sel], self.pos[sel], self.px[sel], self.born[sel], self.weight[sel]
        )

    def extend(self, other: _Landmarks) -> _Landmarks:
        return _Landmarks(
            np.concatenate([self.ids, other.ids]),
            np.concatenate([self.pos, other.pos]),
            np.concatenate([self.px, other.px]),
            np.concatenate([self.born, other.born]),
            np.concatenate([self.weight, other.weight]),
        )

    def copy(self) -> _Landmarks:
        return self.subset(slice(None))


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
        self._next_id = 0
        self._segment = 0
        self._initialized = False
        self._lost_count = 0
        self._landmarks = _Landmarks.empty()
        self._prev_img: NDArray[np.uint8] | None = None
        self._T_prev: FloatArray | None = None
        self._T_prev2: FloatArray | None = None
        self._kf_index = -1
        self._kf_pose = np.eye(4)
        self._kf_num = 0
        self._kf_poses: OrderedDict[int, FloatArray] = OrderedDict()
        self._t_prev = np.nan
        self._t_prev2 = np.nan
        self._fail_counts = (0, 0)

    # ------------------------------------------------------------------ properties
    @property
    def initialized(self) -> bool:
        """A frame has started the map (frames before it had no pose)."""
        return self._initialized

    @property
    def world_from_cam(self) -> FloatArray | None:
        """(4, 4) pose of the last processed frame (None before the map started)."""
        return None if self._T_prev is None else self._T_prev.copy()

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
        return self._kf_index

    # ------------------------------------------------------------------ main entry
    def process(self, frame: StereoFrame) -> FrameResult:
        """Process one rectified stereo frame; never raises on a bad image.

        A frame the front end cannot use (wrong size, or one where OpenCV or NumPy fail on
        degenerate data, see ``NUMERIC_ERRORS``) is "lost", or "not_initialized" before the map
        started. Other exceptions are bugs and propagate.

        Args:
            frame: the next frame (indices should increase).
        Returns:
            :class:`FrameResult` (a pose for every frame once the map has started).
        """
        t0 = time.perf_counter()
        timings = {"detect": 0.0, "stereo": 0.0, "track": 0.0, "ransac": 0.0}
        predicted = self._predict(frame.timestamp)
        h, w = frame.left.shape
        if self.camera.width <= 0 or self.camera.height <= 0:
            left = dataclasses.replace(self.camera.left, width=w, height=h)
            self.camera = StereoCamera(left, self.camera.baseline)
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
            return self._initialize(frame, predicted, "initialized", timings)
        if self._lost_count > 0:
            if self._lost_count <= self.config.max_lost_retrack and len(self._landmarks):
                res = self._track_with_retry(frame, predicted, timings, recovering=True)
                if res is not None:
                    return res
            return self._initialize(frame, predicted, "reinitialized", timings)
        res = self._track_with_retry(frame, predicted, timings, recovering=False)
        if res is not None:
            return res
        return self._mark_lost(frame, predicted, *self._fail_counts, timings)

    # ------------------------------------------------------------------ helpers
    def _predict(self, timestamp: float) -> FloatArray:
        """Constant-velocity prediction of world_from_cam at ``timestamp`` (s).

        The last inter-frame motion is repeated, scaled by the ratio of the time steps when the
        frame rate is not constant (e.g. dropped frames).
        """
        if self._T_prev is None:
            return np.eye(4)
        if self._T_prev2 is None:
            return self._T_prev.copy()
        step = invert_se3(self._T_prev2) @ self._T_prev
        dt_prev = self._t_prev - self._t_prev2
        dt_now = timestamp - self._t_prev
        if np.isfinite(dt_prev) and np.isfinite(dt_now) and dt_prev > 0 and dt_now > 0:
            ratio = min(dt_now / dt_prev, 4.0)
            if abs(ratio - 1.0) > 1e-3:
                rotvec = Rotation.from_matrix(step[:3, :3]).as_rotvec() * ratio
                step = make_se3(Rotation.from_rotvec(rotvec).as_matrix(), step[:3, 3] * ratio)
        return self._T_prev @ step

    def _push_pose(self, pose: FloatArray, timestamp: float) -> None:
        self._T_prev2, self._t_prev2 = self._T_prev, self._t_prev
        self._T_prev, self._t_prev = pose.copy(), float(timestamp)

    def _new_ids(self, n: int) -> NDArray[np.int64]:
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        return ids

    def _set_keyframe(self, index: int, pose: FloatArray) -> tuple[int, FloatArray | None]:
        """Make ``index`` the last keyframe; returns (previous index, previous_from_cam)."""
        prev = self._kf_index
        odom = invert_se3(self._kf_pose) @ pose if prev >= 0 else None
        self._kf_index = index
        self._kf_pose = pose.copy()
        self._kf_num = len(self._landmarks)
        self._kf_poses[index] = pose.copy()
        while len(self._kf_poses) > _MAX_KF_HISTORY:
            self._kf_poses.popitem(last=False)
        return prev, odom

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
        self._push_pose(predicted, frame.timestamp)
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

    def _triangulate_new(
        self,
        frame: StereoFrame,
        world_from_cam: FloatArray,
        existing_px: np.ndarray | None,
        timings: dict[str, float],
    ) -> tuple[_Landmarks, FloatArray]:
        """Detect corners away from ``existing_px``, stereo-match, triangulate into the world.

        Returns the new landmarks (ids assigned) and their (M, 3) (uL, uR, v) measurements.
        """
        cfg = self.config
        t = time.perf_counter()
        feats = detect_features(frame.left, cfg, existing=existing_px)
        timings["detect"] += (time.perf_counter() - t) * 1e3
        if len(feats) == 0:
            return _Landmarks.empty(), np.zeros((0, 3))
        t = time.perf_counter()
        sm = match_stereo(frame.left, frame.right, feats.keypoints, cfg)
        timings["stereo"] += (time.perf_counter() - t) * 1e3
        meas = sm.measurements[sm.valid]
        px = feats.keypoints[sm.valid]
        pc = self.camera.triangulate(meas)
        z = pc[:, 2]
        ok = np.isfinite(pc).all(axis=1)
        ok &= (z >= cfg.min_landmark_depth) & (z <= cfg.max_depth(self.camera.baseline))
        meas, px, pc = meas[ok], px[ok], pc[ok]
        n = meas.shape[0]
        logger.debug(
            "frame %d: %d corners, %d stereo matches, %d new landmarks",
            frame.index,
            len(feats),
            int(sm.valid.sum()),
            n,
        )
        lm = _Landmarks(
            self._new_ids(n),
            transform_points(world_from_cam, pc),
            px.astype(np.float32),
            np.full(n, frame.index, np.int64),
            self._stereo_weight(meas),
        )
        return lm, meas

    def _stereo_weight(self, meas: np.ndarray) -> FloatArray:
        """Fusion weight of a stereo triangulation: inverse depth variance (~ disparity^4)."""
        d = np.maximum(meas[:, 0] - meas[:, 1], 1e-3) / self.camera.fx
        return d**4

    def _initialize(
        self,
        frame: StereoFrame,
        world_from_cam: FloatArray,
        status: Status,
        timings: dict[str, float],
    ) -> FrameResult:
        """Start a (new) map from the current stereo pair at ``world_from_cam``."""
        lm, meas = self._triangulate_new(frame, world_from_cam, None, timings)
        if len(lm) < self.config.min_init_landmarks:
            logger.info("frame %d: initialisation failed (%d landmarks)", frame.index, len(lm))
            if not self._initialized:
                return self._not_initialized(frame, timings)
            return self._mark_lost(frame, world_from_cam, 0, 0, timings)
        if self._initialized:
            self._segment += 1
        self._initialized = True
        self._lost_count = 0
        self._landmarks = lm
        self._prev_img = frame.left.copy()
        self._push_pose(world_from_cam, frame.timestamp)
        prev_kf, odom = self._set_keyframe(frame.index, world_from_cam)
        logger.info("frame %d: %s with %d landmarks", frame.index, status, len(lm))
        return FrameResult(
            index=frame.index,
            timestamp=frame.timestamp,
            world_from_cam=world_from_cam.copy(),
            status=status,
            is_keyframe=True,
            num_tracked=0,
            num_inliers=0,
            timings_ms=timings,
            observation_ids=lm.ids.copy(),
            observations=meas,
            new_landmark_ids=lm.ids.copy(),
            new_landmark_positions=lm.pos.copy(),
            keyframe_reason=status,
            previous_keyframe_index=prev_kf,
            previous_keyframe_from_cam=odom,
            segment=self._segment,
            num_landmarks=len(lm),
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
        cur_px, ok = track_features(
            self._prev_img, frame.left, lm.px[vis_idx], cfg, guess, levels=levels
        )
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
            meas, _ = self._stereo_tracked(frame, predicted, pos, cur_px)
            timings["stereo"] += (time.perf_counter() - t) * 1e3
        # 3. P3P RANSAC + stereo refinement.
        t = time.perf_counter()
        est = estimate_pose(pos, meas, cam, cfg, prior_world_from_cam=predicted)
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
        # 4. Keyframe decision.
        kf_from_cam = invert_se3(self._kf_pose) @ pose
        decision = self.policy.decide(
            num_inliers, self._kf_num, kf_from_cam, frame.index - self._kf_index
        )
        is_kf = decision.is_keyframe or recovering
        reason = decision.reason if decision.is_keyframe else ("recovered" if recovering else "")
        result_kwargs: dict[str, object] = {}
        if is_kf:
            if not have_stereo:
                # Keyframe: add the right-image measurements and refine the pose on (uL, uR, v).
                t = time.perf_counter()
                meas, _ = self._stereo_tracked(frame, pose, kept.pos, kept.px)
                timings["stereo"] += (time.perf_counter() - t) * 1e3
                t = time.perf_counter()
                pose = refine_pose(
                    pose, kept.pos, meas, cam, max(2, cfg.refine_iterations // 2), cfg.huber_delta
                )
                res, _ = stereo_residuals(invert_se3(pose), kept.pos, meas, cam)
                meas[~(np.abs(res[:, 1]) < cfg.refine_threshold), 1] = np.nan
                timings["ransac"] += (time.perf_counter() - t) * 1e3
            has_r = np.isfinite(meas[:, 1])
            if cfg.landmark_fusion:
                self._fuse(kept, meas, has_r, pose)
            new_lm, new_meas = self._triangulate_new(frame, pose, kept.px, timings)
            result_kwargs = dict(
                observation_ids=np.concatenate([kept.ids[has_r], new_lm.ids]),
                observations=np.concatenate([meas[has_r], new_meas]),
                mono_ids=kept.ids[~has_r].copy(),
                mono_uv=meas[~has_r][:, [0, 2]].copy(),
                new_landmark_ids=new_lm.ids.copy(),
                new_landmark_positions=new_lm.pos.copy(),
            )
            kept = kept.extend(new_lm)
        self._landmarks = kept
        self._prev_img = frame.left.copy()
        self._lost_count = 0
        self._push_pose(pose, frame.timestamp)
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
            segment=self._segment,
            num_landmarks=len(kept),
            **result_kwargs,  # type: ignore[arg-type]
        )

    def _stereo_tracked(
        self,
        frame: StereoFrame,
        world_from_cam: FloatArray,
        pos: FloatArray,
        px: np.ndarray,
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """(N, 3) stereo measurements of tracked points (NaN uR when unmatched) and validity."""
        pc = transform_points(invert_se3(world_from_cam), pos)
        with np.errstate(divide="ignore", invalid="ignore"):
            d0 = np.where(pc[:, 2] > 0, self.camera.fx * self.camera.baseline / pc[:, 2], np.nan)
        cfg = self.config
        sm = match_stereo(
            frame.left,
            frame.right,
            px,
            cfg,
            predicted_disparity=d0,
            levels=cfg.stereo_levels_tracked,
            lr_check=cfg.stereo_lr_check_tracked,
        )
        return sm.measurements, sm.valid

    def _fuse(
        self,
        lm: _Landmarks,
        meas: FloatArray,
        has_r: NDArray[np.bool_],
        world_from_cam: FloatArray,
    ) -> None:
        """Information-weighted average of the stored position and the new triangulation."""
        idx = np.flatnonzero(has_r)
        if idx.size == 0:
            return
        pc = self.camera.triangulate(meas[idx])
        ok = np.isfinite(pc).all(axis=1) & (pc[:, 2] > self.config.min_landmark_depth)
        idx, pc = idx[ok], pc[ok]
        pw = transform_points(world_from_cam, pc)
        w_new = self._stereo_weight(meas[idx])
        w_old = lm.weight[idx]
        tot = w_old + w_new
        lm.pos[idx] = (lm.pos[idx] * w_old[:, None] + pw * w_new[:, None]) / tot[:, None]
        lm.weight[idx] = tot

    # ------------------------------------------------------------------ back-end interface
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
        delta = None
        ref = None
        if world_from_cam_by_frame is not None:
            if isinstance(world_from_cam_by_frame, np.ndarray):
                poses = {self._kf_index: world_from_cam_by_frame}
            else:
                poses = dict(world_from_cam_by_frame)
            known = [int(f) for f in poses if int(f) in self._kf_poses]
            if known:
                ref = max(known)
                new = np.asarray(poses[ref], dtype=np.float64).reshape(4, 4)
                delta = new @ invert_se3(self._kf_poses[ref])
                for f in list(self._kf_poses):
                    if f in poses:
                        self._kf_poses[f] = np.asarray(poses[f], dtype=np.float64).reshape(4, 4)
                    elif f > ref:
                        self._kf_poses[f] = delta @ self._kf_poses[f]
                if self._kf_index in self._kf_poses:
                    self._kf_pose = self._kf_poses[self._kf_index].copy()
                if self._T_prev is not None:
                    self._T_prev = delta @ self._T_prev
                if self._T_prev2 is not None:
                    self._T_prev2 = delta @ self._T_prev2
        lm = self._landmarks
        given = np.zeros(len(lm), bool)
        if landmark_positions is not None and len(lm):
            if isinstance(landmark_positions, tuple):
                ids = np.asarray(landmark_positions[0], dtype=np.int64).reshape(-1)
                P = np.asarray(landmark_positions[1], dtype=np.float64).reshape(-1, 3)
            else:
                ids = np.fromiter((int(k) for k in landmark_positions), np.int64)
                P = np.array([np.asarray(v, float).reshape(3) for v in landmark_positions.values()])
                P = P.reshape(-1, 3)
            pos_idx = np.searchsorted(lm.ids, ids)
            pos_idx = np.clip(pos_idx, 0, len(lm) - 1)
            hit = (lm.ids[pos_idx] == ids) & np.isfinite(P).all(axis=1)
            lm.pos[pos_idx[hit]] = P[hit]
            given[pos_idx[hit]] = True
        if delta is not None and ref is not None and len(lm):
            move = ~given & (lm.born > ref)
            if move.any():
                lm.pos[move] = transform_points(delta, lm.pos[move])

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
