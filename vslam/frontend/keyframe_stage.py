"""What a keyframe adds to the stereo front end's map, once the tracker has decided on one.

A keyframe tracked from the previous one gets a right-image measurement of every tracked inlier
(and a pose refined on them when tracking was monocular), refines the disparity offset from the
previous keyframe, fuses those stereo triangulations into the landmarks, triangulates new corners
in the image regions left empty, computes the descriptors the map keeps, and relabels the new
corners that re-find landmarks of the local map with those landmarks' ids. A keyframe that starts
a map (or rejoins it after relocalisation) only has new corners.

`KeyframeStage` does that and returns it as a `KeyframeUpdate`; the tracker keeps the keyframe
decision and the pose history.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam.frames import StereoFrame
from vslam.frontend.calibrated_stereo import CalibratedStereo
from vslam.frontend.config import FrontendConfig
from vslam.frontend.descriptors import OrbDescriber
from vslam.frontend.features import detect_features
from vslam.frontend.landmark_table import LandmarkTable, stereo_weight
from vslam.frontend.local_map import refind_landmarks
from vslam.geometry.camera import StereoCamera
from vslam.geometry.resection import refine_pose, stereo_residuals
from vslam.geometry.se3 import invert_se3, transform_points
from vslam.map.landmarks import MapPoints
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = ["KeyframeStage", "KeyframeUpdate", "Triangulated"]


@dataclass(frozen=True)
class Triangulated:
    """Corners of one stereo frame made into new landmarks.

    Attributes:
        landmarks: M new landmarks (fresh ids, world positions in metres, left pixels, born at
            the frame, stereo fusion weights).
        measurements: (M, 3) float64 their corrected stereo measurements (uL, uR, v), px.
    """

    landmarks: LandmarkTable
    measurements: FloatArray

    def __len__(self) -> int:
        return len(self.landmarks)


@dataclass(frozen=True)
class KeyframeUpdate:
    """The map a keyframe leaves the tracker with and what it reports (`FrameResult` fields).

    Attributes:
        world_from_cam: (4, 4) the keyframe's pose (refined on its stereo measurements when
            tracking measured only the left image).
        landmarks: the active landmarks after the keyframe: the tracked ones (fused) and the
            new ones, in increasing id order.
        observation_ids: (K,) int64 landmarks measured in stereo: tracked ones with a right
            match, then the new ones (re-found ones under their old ids).
        observations: (K, 3) float64 their corrected (uL, uR, v), px.
        observation_descriptors: (K, 32) uint8 their ORB descriptors.
        mono_ids: (J,) int64 tracked landmarks without a right match.
        mono_uv: (J, 2) float64 their left pixels (u, v).
        mono_descriptors: (J, 32) uint8 their descriptors.
        new_landmark_ids: (N,) int64 landmarks created here (the new corners not re-found).
        new_landmark_positions: (N, 3) float64 their world positions, metres.
        num_refound: new corners that re-found a local-map landmark.
        disparity_offset: px, the offset applied to this keyframe's measurements.
    """

    world_from_cam: FloatArray
    landmarks: LandmarkTable
    observation_ids: NDArray[np.int64]
    observations: FloatArray
    observation_descriptors: NDArray[np.uint8]
    mono_ids: NDArray[np.int64]
    mono_uv: FloatArray
    mono_descriptors: NDArray[np.uint8]
    new_landmark_ids: NDArray[np.int64]
    new_landmark_positions: FloatArray
    num_refound: int
    disparity_offset: float

    def result_fields(self) -> dict[str, Any]:
        """The keyframe's `FrameResult` fields, by name (all but the pose and landmarks)."""
        skip = ("world_from_cam", "landmarks")
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in skip}


def _add_ms(timings: dict[str, float], stage: str, since: float) -> None:
    """Add the wall time since `since` (perf_counter seconds) to `timings[stage]`, ms."""
    timings[stage] = timings.get(stage, 0.0) + (time.perf_counter() - since) * 1e3


class KeyframeStage:
    """Measures, extends and describes the map at the front end's keyframes.

    It hands out the landmark ids (increasing, never reused) and holds the local map that new
    corners are matched against. Every method adds its wall time to the stages of the
    ``timings`` dict it is given (ms): ``detect``, ``stereo``, ``ransac``, ``local_map``.

    Args:
        camera: the rectified stereo camera, image size set (the tracker replaces it when it
            learns the size from the first frame).
        config: front-end parameters.
        stereo: the tracker's stereo matcher; its disparity-offset estimate is refined here.
    """

    def __init__(
        self, camera: StereoCamera, config: FrontendConfig, stereo: CalibratedStereo
    ) -> None:
        self.camera = camera
        self.config = config
        self.stereo = stereo
        #: The landmarks new corners may re-find (ids, world positions in metres, descriptors).
        self.local_map = MapPoints.empty()
        self._describer = OrbDescriber()
        self._next_id = 0

    def reserve_ids(self, first: int) -> None:
        """New landmarks get ids from `first` on (above a reused map's ids)."""
        self._next_id = max(self._next_id, int(first))

    def _new_ids(self, n: int) -> NDArray[np.int64]:
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        return ids

    def describe(self, image: NDArray[np.uint8], px: np.ndarray) -> NDArray[np.uint8]:
        """(N, 32) uint8 ORB descriptors at the (N, 2) pixels (u, v) of `image` (H, W)."""
        return self._describer.compute(image, px)

    def triangulate(
        self,
        frame: StereoFrame,
        world_from_cam: FloatArray,
        timings: dict[str, float],
        existing_px: np.ndarray | None = None,
        mask: NDArray[np.uint8] | None = None,
    ) -> Triangulated:
        """New landmarks from corners of `frame`: detected away from `existing_px` ((E, 2) left
        pixels of landmarks already tracked) and where `mask` ((H, W), non-zero: allowed) lets
        them, matched in the right image and triangulated into the world at `world_from_cam`
        ((4, 4)), kept between the configured minimum and maximum depths."""
        cfg = self.config
        t = time.perf_counter()
        feats = detect_features(frame.left, cfg, existing=existing_px, mask=mask)
        _add_ms(timings, "detect", t)
        if len(feats) == 0:
            return Triangulated(LandmarkTable.empty(), np.zeros((0, 3)))
        t = time.perf_counter()
        sm = self.stereo.match(frame, feats.keypoints)
        _add_ms(timings, "stereo", t)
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
        lm = LandmarkTable(
            self._new_ids(n),
            transform_points(world_from_cam, pc),
            px.astype(np.float32),
            np.full(n, frame.index, np.int64),
            stereo_weight(meas, self.camera),
        )
        return Triangulated(lm, meas)

    def start(
        self,
        frame: StereoFrame,
        world_from_cam: FloatArray,
        new: Triangulated,
        timings: dict[str, float],
    ) -> KeyframeUpdate:
        """A keyframe that starts a map, or rejoins it at a relocalised pose: all its landmarks
        are the `new` corners triangulated at `world_from_cam` (4, 4); those that re-find a
        local-map landmark take its id and position (in place)."""
        desc, refound = self._refind(frame, world_from_cam, new, np.zeros(0, np.int64), timings)
        nothing = np.zeros((0, 3)), np.zeros((0, 32), np.uint8)
        return self._update(world_from_cam, LandmarkTable.empty(), *nothing, new, desc, refound)

    def tracked(
        self,
        frame: StereoFrame,
        world_from_cam: FloatArray,
        tracked: LandmarkTable,
        meas: FloatArray,
        keyframe_pose: FloatArray,
        timings: dict[str, float],
        measured_right: bool,
        recovering: bool,
        mask: NDArray[np.uint8] | None = None,
    ) -> KeyframeUpdate:
        """A keyframe tracked from the previous keyframe.

        Args:
            frame: the keyframe's images.
            world_from_cam: (4, 4) its pose from tracking.
            tracked: the tracked inlier landmarks (T), left pixels in `frame`; fused in place.
            meas: (T, 3) their (uL, uR, v) px; uR NaN unless `measured_right`. Changed in place.
            keyframe_pose: (4, 4) world_from_cam of the previous keyframe.
            measured_right: tracking measured uR; otherwise it is measured here and the pose
                refined on (uL, uR, v).
            recovering: the frame re-tracks after a loss (the disparity offset is not refined
                across it).
            mask: (H, W) uint8 where new corners may be detected (non-zero); None: anywhere.
        """
        cfg, cam = self.config, self.camera
        pose = world_from_cam
        if not measured_right:
            t = time.perf_counter()
            meas, _ = self.stereo.tracked(frame, pose, tracked.pos, tracked.px)
            _add_ms(timings, "stereo", t)
            t = time.perf_counter()
            pose = refine_pose(
                pose, tracked.pos, meas, cam, max(2, cfg.refine_iterations // 2), cfg.huber_delta
            )
            res, _ = stereo_residuals(invert_se3(pose), tracked.pos, meas, cam)
            meas[~(np.abs(res[:, 1]) < cfg.refine_threshold), 1] = np.nan
            _add_ms(timings, "ransac", t)
        has_r = np.isfinite(meas[:, 1])
        a_from_b = invert_se3(keyframe_pose) @ pose
        shift = 0.0
        if not recovering:
            shift = self.stereo.calibrate(tracked.ids[has_r], meas[has_r], a_from_b)
        if shift:
            # The offset moved: this keyframe's measurements and the landmarks it measures in
            # stereo take it now, so the motion from here on has the corrected scale.
            meas[:, 1] -= shift
            tracked.fuse(meas, has_r, pose, cam, cfg.min_landmark_depth, restart=True)
        elif cfg.landmark_fusion:
            tracked.fuse(meas, has_r, pose, cam, cfg.min_landmark_depth)
        new = self.triangulate(frame, pose, timings, tracked.px, mask)
        # One descriptor call for the tracked and the new corners (ORB blurs the image for
        # each call; a corner's descriptor does not depend on the others).
        t = time.perf_counter()
        n = len(tracked)
        desc = self._describer.compute(frame.left, np.concatenate([tracked.px, new.landmarks.px]))
        kept_desc = desc[:n]
        _add_ms(timings, "local_map", t)
        new_desc, refound = self._refind(frame, pose, new, tracked.ids, timings, desc[n:])
        return self._update(pose, tracked, meas, kept_desc, new, new_desc, refound)

    def _update(
        self,
        world_from_cam: FloatArray,
        tracked: LandmarkTable,
        meas: FloatArray,
        tracked_desc: NDArray[np.uint8],
        new: Triangulated,
        new_desc: NDArray[np.uint8],
        refound: NDArray[np.bool_],
    ) -> KeyframeUpdate:
        """The update of a keyframe at `world_from_cam` (4, 4) that measured `tracked` landmarks
        (T) at `meas` (T, 3) (uL, uR, v) px (uR NaN: left image only), with descriptors
        `tracked_desc` (T, 32), and made `new` corners (M) with descriptors `new_desc` (M, 32),
        `refound` (M,) of them re-found in the local map."""
        has_r = np.isfinite(meas[:, 1])
        lm = new.landmarks
        update = KeyframeUpdate(
            world_from_cam=world_from_cam,
            landmarks=tracked.extend(lm).sorted(),
            observation_ids=np.concatenate([tracked.ids[has_r], lm.ids]),
            observations=np.concatenate([meas[has_r], new.measurements]),
            observation_descriptors=np.concatenate([tracked_desc[has_r], new_desc]),
            mono_ids=tracked.ids[~has_r].copy(),
            mono_uv=meas[~has_r][:, [0, 2]].copy(),
            mono_descriptors=tracked_desc[~has_r],
            new_landmark_ids=lm.ids[~refound].copy(),
            new_landmark_positions=lm.pos[~refound].copy(),
            num_refound=int(refound.sum()),
            disparity_offset=self.stereo.estimator.offset,
        )
        # The next keyframe's disparity-offset estimate pairs its measurements with these.
        self.stereo.keyframe(update.observation_ids, update.observations)
        return update

    def _refind(
        self,
        frame: StereoFrame,
        world_from_cam: FloatArray,
        new: Triangulated,
        active: NDArray[np.int64],
        timings: dict[str, float],
        desc: NDArray[np.uint8] | None = None,
    ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """Descriptors of a keyframe's new corners (computed unless `desc` (M, 32) has them);
        relabel those that re-find local-map landmarks (not in `active`, (A,) ids) with the
        landmark's id and map position, in place.

        Returns the (M, 32) descriptors and the (M,) mask of re-found rows.
        """
        t = time.perf_counter()
        if desc is None:
            desc = self._describer.compute(frame.left, new.landmarks.px)
        refound = refind_landmarks(
            self.local_map,
            active,
            world_from_cam,
            self.camera,
            new.landmarks,
            new.measurements,
            desc,
            self.config.local_map,
            self.config.max_depth(self.camera.baseline),
        )
        _add_ms(timings, "local_map", t)
        return desc, refound
