"""Independently moving objects seen by the front end (the ML-RANSAC idea).

`MovingObject` is what the front end reports per frame for each object it tracks: a stable id,
where the object is, how big it is and how fast it moves, all in the world frame of the map.

`MoverDetector` finds and tracks them. Per tracked frame, after the ego-motion RANSAC:

1. its own points (those of known objects) are KLT-tracked from the previous image, the initial
   flow predicted by each object's last motion, and stereo-matched again; the ego RANSAC's
   outliers are stereo-matched too. Every such point then has a 3D position in the previous
   and the current frame, both in the world frame (the ego motion removed);
2. a point moves when its displacement exceeds its stereo noise (`mover_motion`);
3. unambiguous first: each known object re-fits its rigid motion on its own points, and moving
   points that fit exactly one object's motion (or its motion predicted from the last frames)
   near that object join it;
4. on the rest only, a RANSAC of spatially compact 3-point samples looks for another rigid motion,
   repeatedly; its inliers are split into compact 3D clusters, each a new object (or a missed
   track continued by its predicted centroid);
5. objects short of points get new corners detected in their image region.

Tracks carry an id (never reused), a centroid, an axis-aligned extent and a smoothed velocity, and
are retired after `max_missed` frames without support. `region` is the image area of the objects,
where the tracker makes no landmark.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frames import StereoFrame
from vslam.frontend.config import FrontendConfig, MoverConfig
from vslam.frontend.features import detect_features
from vslam.frontend.mover_motion import (
    apply_motion,
    cluster_points,
    mahalanobis2,
    motion_ransac,
    refine_rigid,
    rotate_covariance,
    stereo_covariance,
)
from vslam.frontend.mover_regions import hull_labels, hull_region, pixels_box, pixels_in
from vslam.frontend.mover_tracks import MoverPoints, MoverTrack, MoverUpdate, MovingObject
from vslam.frontend.stereo import match_stereo
from vslam.frontend.tracking import track_features
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3, transform_points
from vslam.types import FloatArray

__all__ = ["MoverDetector", "MoverUpdate", "MovingObject"]


class MoverDetector:
    """Finds, groups and tracks independently moving rigid objects (see the module docstring).

    Args:
        camera: the rectified stereo rig (image size set).
        config: front-end parameters; ``config.movers`` drives the detector, the KLT, stereo and
            corner parameters are the tracker's.
        correct: applied to every stereo match the detector makes, as the tracker corrects its
            own (the disparity offset); None: none.
    """

    def __init__(
        self,
        camera: StereoCamera,
        config: FrontendConfig,
        correct: Callable[[FloatArray], FloatArray] | None = None,
    ) -> None:
        self.camera = camera
        #: Corrects (N, 3) stereo measurements (e.g. by an estimated disparity offset).
        self.correct = correct
        self.config = config
        self.cfg: MoverConfig = config.movers
        self._tracks: dict[int, MoverTrack] = {}
        self._pts = MoverPoints.empty()
        self._next_id = 0
        self._last_time: float | None = None
        self._owner: dict[int, int] = {}  # point id -> object, for `detect`
        #: (H, W) uint8, 255 inside the image region of the objects of the last frame.
        self.region: NDArray[np.uint8] | None = None

    # ---------------------------------------------------------------- public
    def reset(self) -> None:
        """Forget the tracked points (a new map segment); tracks miss until they retire."""
        self._pts = MoverPoints.empty()
        self.region = None

    def own_guess(
        self, world_from_prev: FloatArray, world_from_cam: FloatArray
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """The detector's points to track into the next image, for a caller that tracks them
        with its own (one KLT call for both; see `update`'s `own_flow`).

        Args:
            world_from_prev: (4, 4) ego pose of the last image.
            world_from_cam: (4, 4) ego pose expected for the next one.
        Returns:
            (M, 2) float32 pixels in the last image and (M, 2) float32 initial guesses in the
            next (each object's last motion; NaN behind the camera).
        """
        _, pc = self._predict_own(world_from_prev, invert_se3(world_from_cam))
        return self._pts.px, self.camera.left.project(pc).astype(np.float32)

    def update(
        self,
        frame: StereoFrame,
        prev_img: NDArray[np.uint8],
        world_from_prev: FloatArray,
        world_from_cam: FloatArray,
        cand_world: FloatArray,
        cand_px: FloatArray,
        own_flow: tuple[NDArray[np.float32], NDArray[np.bool_]] | None = None,
    ) -> MoverUpdate:
        """Detect and track movers in `frame`.

        Args:
            frame: the current stereo frame.
            prev_img: (H, W) uint8 left image of the previous tracked frame.
            world_from_prev, world_from_cam: (4, 4) ego poses of that frame and this one.
            cand_world: (N, 3) world positions (as of the previous frame) of the ego RANSAC's
                outliers, metres.
            cand_px: (N, 2) their left-image pixels in this frame.
            own_flow: the detector's points (`own_guess`) already KLT-tracked into `frame`:
                (M, 2) float32 pixels and (M,) bool success; None: tracked here.
        Returns:
            :class:`MoverUpdate`.
        """
        cam_from_world = invert_se3(world_from_cam)
        # 1. Both point sets with world positions in the previous and this frame (one stereo
        # match for both: each point is matched on its own, one call builds the pyramids once).
        xp_own, pc_own, px_own, tracked = self._track_own(
            frame, prev_img, world_from_prev, cam_from_world, own_flow
        )
        xp_cand = np.asarray(cand_world, dtype=np.float64).reshape(-1, 3)
        px_cand = np.asarray(cand_px, dtype=np.float32).reshape(-1, 2)
        n_own = len(xp_own)
        depth = np.concatenate([pc_own[:, 2], transform_points(cam_from_world, xp_cand)[:, 2]])
        meas_all, valid = self._stereo(frame, np.concatenate([px_own, px_cand]), depth, 2)
        own = self._own_points(
            xp_own, tracked, meas_all[:n_own], valid[:n_own], world_from_prev, world_from_cam
        )
        cand = self._measure_candidates(
            world_from_prev, world_from_cam, xp_cand, meas_all[n_own:], valid[n_own:]
        )
        xp = np.concatenate([own[0], cand[0]])
        xc = np.concatenate([own[1], cand[1]])
        cov = np.concatenate([own[2], cand[2]])
        meas = np.concatenate([own[3], cand[3]])
        prev_obj = np.concatenate([own[4], np.full(len(cand[0]), -1, np.int64)])
        ok = np.concatenate([own[5], cand[4]])
        assigned, report = self._classify(
            frame.index, float(frame.timestamp), xp, xc, cov, meas, prev_obj, ok
        )
        keep = assigned >= 0
        self._pts = MoverPoints(
            meas[keep, 0:3:2].astype(np.float32),
            meas[keep],
            transform_points(cam_from_world, xc[keep]),
            assigned[keep],
        )
        self._replenish(frame, world_from_cam)
        self._draw_region(frame.left.shape)
        return MoverUpdate(report, assigned[n_own:] >= 0)

    def detect(
        self,
        index: int,
        timestamp: float,
        world_from_prev: FloatArray,
        world_from_cam: FloatArray,
        prev_meas: FloatArray,
        cur_meas: FloatArray,
        point_ids: NDArray[np.int64] | None = None,
    ) -> MoverUpdate:
        """Detect and track movers from N points' stereo measurements in two frames (no images:
        the points are given, the detector tracks none of its own).

        Args:
            index, timestamp: the current frame's index and time, s.
            world_from_prev, world_from_cam: (4, 4) ego poses of the previous and this frame.
            prev_meas, cur_meas: (N, 3) (uL, uR, v) px of the same points in the two frames.
            point_ids: (N,) ids of the points; a point that joined an object in the last call
                is then one of that object's own points (as tracked points are with images).
        """
        prev_meas = np.asarray(prev_meas, dtype=np.float64).reshape(-1, 3)
        cur_meas = np.asarray(cur_meas, dtype=np.float64).reshape(-1, 3)
        xp = transform_points(world_from_prev, self.camera.triangulate(prev_meas))
        xc = transform_points(world_from_cam, self.camera.triangulate(cur_meas))
        ok = np.isfinite(xp).all(axis=1) & np.isfinite(xc).all(axis=1)
        cov = self._world_cov(np.where(ok[:, None], prev_meas, 0.0), world_from_prev)
        cov += self._world_cov(np.where(ok[:, None], cur_meas, 0.0), world_from_cam)
        cov[~ok] = np.eye(3)
        xp[~ok] = 0.0
        xc[~ok] = 0.0
        prev_obj = np.full(len(xp), -1, np.int64)
        if point_ids is not None:
            prev_obj = np.array([self._owner.get(int(i), -1) for i in point_ids], np.int64)
        assigned, report = self._classify(
            index, float(timestamp), xp, xc, cov, cur_meas, prev_obj, ok
        )
        if point_ids is not None:
            self._owner = {
                int(i): int(o) for i, o in zip(point_ids, assigned, strict=True) if o >= 0
            }
        return MoverUpdate(report, assigned >= 0)

    def _classify(
        self,
        index: int,
        t: float,
        xp: FloatArray,
        xc: FloatArray,
        cov: FloatArray,
        meas: FloatArray,
        prev_obj: NDArray[np.int64],
        ok: NDArray[np.bool_],
    ) -> tuple[NDArray[np.int64], tuple[MovingObject, ...]]:
        """Gate, assign to known objects, find new ones, update the tracks.

        Args:
            index, t: frame index and time, s.
            xp, xc: (N, 3) world positions in the previous and this frame, m.
            cov: (N, 3, 3) covariance of xc - xp, m^2.
            meas: (N, 3) this frame's (uL, uR, v) px.
            prev_obj: (N,) the object a point belonged to (-1: none).
            ok: (N,) the point has both positions.
        Returns:
            ((N,) object id per point, -1 for none; the reported objects).
        """
        cfg = self.cfg
        dt = 0.1
        if self._last_time is not None and np.isfinite(t - self._last_time):
            dt = max(t - self._last_time, 1e-3)
        self._last_time = t
        rng = np.random.default_rng([cfg.seed, int(index)])
        cov_inv = np.linalg.inv(cov + 1e-9 * np.eye(3))
        weights = 1.0 / np.maximum(np.trace(cov, axis1=1, axis2=2), 1e-12)
        # 2. The motion gate.
        disp = xc - xp
        m2 = mahalanobis2(disp, cov_inv)
        moving = ok & (m2 > cfg.gate_chi2) & (np.linalg.norm(disp, axis=1) > cfg.min_displacement)
        assigned = np.full(len(xp), -1, np.int64)
        motions: dict[int, FloatArray] = {}
        # 3a. Known objects re-fit their motion on their own points.
        for oid, track in self._tracks.items():
            rows = np.flatnonzero(ok & (prev_obj == oid))
            if rows.size >= 3:
                motion, inl = motion_ransac(
                    xp[rows],
                    xc[rows],
                    cov_inv[rows],
                    weights[rows],
                    cfg.gate_chi2,
                    3,
                    cfg.sample_radius,
                    max(10, cfg.ransac_iterations // 3),
                    rng,
                    hypotheses=[track.motion],
                )
                # A stopped object is static scene again: every static point would fit its
                # motion, so it keeps no points (and retires).
                if motion is not None and self._significant(
                    motion, xp[rows[inl]], cov_inv[rows[inl]]
                ):
                    motions[oid] = motion
                    assigned[rows[inl]] = oid
        # 3b. Moving points that fit one object's (fitted or predicted) motion near it; the
        # ambiguous ones go to the best fit.
        pool = moving & (assigned < 0)
        sigma_z = np.sqrt(np.maximum(cov[:, 2, 2], 0.0))  # (roughly) the depth noise
        if self._tracks and pool.any():
            rows = np.flatnonzero(pool)
            best = np.full(rows.size, np.inf)
            owner = np.full(rows.size, -1, np.int64)
            for oid, track in self._tracks.items():
                motion = motions.get(oid, track.motion)
                corners = apply_motion(motion, np.stack([track.lo, track.hi]))
                margin = (cfg.cluster_link + 2.0 * sigma_z[rows])[:, None]
                near = np.all(xc[rows] >= corners.min(axis=0) - margin, axis=1)
                near &= np.all(xc[rows] <= corners.max(axis=0) + margin, axis=1)
                sel = np.flatnonzero(near)
                if sel.size < 3:
                    continue
                r = rows[sel]
                fitted, inl = motion_ransac(
                    xp[r],
                    xc[r],
                    cov_inv[r],
                    weights[r],
                    cfg.gate_chi2,
                    3,
                    cfg.sample_radius,
                    max(10, cfg.ransac_iterations // 3),
                    rng,
                    hypotheses=[motion],
                )
                if fitted is None or not self._significant(fitted, xp[r[inl]], cov_inv[r[inl]]):
                    continue
                motions.setdefault(oid, fitted)
                d2 = mahalanobis2(xc[r] - apply_motion(fitted, xp[r]), cov_inv[r])
                better = inl & (d2 < best[sel])
                best[sel[better]] = d2[better]
                owner[sel[better]] = oid
            assigned[rows] = owner
        # 4. RANSAC for new rigid motions on the rest, then compact clusters.
        rest = np.flatnonzero(moving & (assigned < 0))
        new_ids: list[int] = []
        for _ in range(cfg.max_new_objects):
            if rest.size < cfg.min_points:
                break
            motion, inl = motion_ransac(
                xp[rest],
                xc[rest],
                cov_inv[rest],
                weights[rest],
                cfg.gate_chi2,
                cfg.min_points,
                cfg.sample_radius,
                cfg.ransac_iterations,
                rng,
            )
            if motion is None:
                break
            rows = rest[inl]
            labels = cluster_points(xc[rows], cfg.cluster_link + 2.0 * sigma_z[rows])
            for lab in np.unique(labels):
                members = rows[labels == lab]
                if members.size < cfg.min_points:
                    continue
                # Each cluster its own fit: one motion can explain two far-apart objects
                # within their depth noise, but not their own velocities.
                own = refine_rigid(motion, xp[members], xc[members], cov_inv[members])
                if not self._significant(own, xp[members], cov_inv[members]):
                    continue
                oid = self._continue_or_start(xc[members], t, index, new_ids)
                motions[oid] = own
                assigned[members] = oid
                new_ids.append(oid)
            rest = rest[~inl]
        # 5. Track bookkeeping and the report.
        objects = self._update_tracks(assigned, xp, xc, motions, dt, t)
        report = tuple(
            self._report(oid, xc[assigned == oid], meas[assigned == oid], index) for oid in objects
        )
        return assigned, report

    def inside_region(self, px: np.ndarray) -> NDArray[np.bool_]:
        """(N,) bool: (N, 2) pixels that fall in the objects' image region of the last frame."""
        return pixels_in(self.region, px)

    def free_mask(self) -> NDArray[np.uint8] | None:
        """(H, W) uint8, 255 where new landmarks may be made (None: everywhere)."""
        return None if self.region is None else cv2.bitwise_not(self.region)

    # ---------------------------------------------------------------- measuring
    def _world_cov(self, meas: FloatArray, world_from: FloatArray) -> FloatArray:
        cov = stereo_covariance(meas, self.camera, self.cfg.pixel_sigma, self.cfg.disparity_sigma)
        return rotate_covariance(world_from[:3, :3], cov)

    def _stereo(
        self, frame: StereoFrame, px: np.ndarray, depth_guess: FloatArray, levels: int
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        with np.errstate(divide="ignore", invalid="ignore"):
            d0 = np.where(depth_guess > 0, self.camera.fx * self.camera.baseline / depth_guess, 0)
        sm = match_stereo(
            frame.left, frame.right, px, self.config, predicted_disparity=d0, levels=levels
        )
        return self._corrected(sm.measurements), sm.valid

    def _corrected(self, meas: FloatArray) -> FloatArray:
        return meas if self.correct is None else self.correct(meas)

    def _predict_own(
        self, world_from_prev: FloatArray, cam_from_world: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """The detector's (M, 3) world positions in the last frame and (M, 3) positions in the
        camera frame of `cam_from_world` after each object's last motion."""
        pts = self._pts
        xp = transform_points(world_from_prev, pts.cam)
        pred = xp.copy()
        for oid, track in self._tracks.items():
            sel = pts.obj == oid
            pred[sel] = apply_motion(track.motion, xp[sel])
        return xp, transform_points(cam_from_world, pred)

    def _track_own(
        self,
        frame: StereoFrame,
        prev_img: NDArray[np.uint8],
        world_from_prev: FloatArray,
        cam_from_world: FloatArray,
        own_flow: tuple[NDArray[np.float32], NDArray[np.bool_]] | None,
    ) -> tuple[FloatArray, FloatArray, NDArray[np.float32], NDArray[np.bool_]]:
        """KLT of the detector's points (unless `own_flow` has them), the initial flow from
        each object's last motion.

        Returns their (M, 3) world positions in the previous frame, (M, 3) predicted positions
        in this camera's frame, (M, 2) pixels tracked into this image and (M,) KLT success.
        """
        n = len(self._pts.obj)
        if n == 0 or prev_img.shape != frame.left.shape:
            z3 = np.zeros((0, 3))
            return z3, z3, np.zeros((0, 2), np.float32), np.zeros(0, bool)
        xp, pc = self._predict_own(world_from_prev, cam_from_world)
        if own_flow is not None and len(own_flow[0]) == n:
            return xp, pc, own_flow[0], own_flow[1]
        guess = self.camera.left.project(pc).astype(np.float32)
        cur, ok = track_features(prev_img, frame.left, self._pts.px, self.config, guess)
        return xp, pc, cur, ok

    def _own_points(
        self,
        xp: FloatArray,
        tracked: NDArray[np.bool_],
        meas: FloatArray,
        valid: NDArray[np.bool_],
        world_from_prev: FloatArray,
        world_from_cam: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.int64], NDArray]:
        """The detector's points from their KLT success and stereo (M, 3) `meas` (`valid`):
        (xp, xc, cov, meas, obj, ok)."""
        pts = self._pts
        ok = tracked & valid
        xc = transform_points(world_from_cam, self.camera.triangulate(meas))
        ok &= np.isfinite(xc).all(axis=1)
        cov = self._world_cov(pts.meas, world_from_prev)
        cov += self._world_cov(np.where(ok[:, None], meas, pts.meas), world_from_cam)
        return xp, np.where(ok[:, None], xc, xp), cov, meas, pts.obj.copy(), ok

    def _measure_candidates(
        self,
        world_from_prev: FloatArray,
        world_from_cam: FloatArray,
        xp: FloatArray,
        meas: FloatArray,
        ok: NDArray[np.bool_],
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
        """The ego outliers (world positions (N, 3) `xp` as of the previous frame) from their
        stereo (N, 3) `meas` (`ok`) in this one: (xp, xc, cov, meas, ok)."""
        if len(xp) == 0:
            z3 = np.zeros((0, 3))
            return z3, z3, np.zeros((0, 3, 3)), z3, np.zeros(0, bool)
        prev_cam = transform_points(invert_se3(world_from_prev), xp)
        meas_prev = self.camera.project(prev_cam)
        xc = transform_points(world_from_cam, self.camera.triangulate(meas))
        ok = ok & np.isfinite(xc).all(axis=1) & np.isfinite(meas_prev).all(axis=1)
        ok &= prev_cam[:, 2] > self.config.min_landmark_depth
        meas_prev = np.where(ok[:, None], meas_prev, meas)
        cov = self._world_cov(np.where(ok[:, None], meas_prev, 0.0), world_from_prev)
        cov += self._world_cov(np.where(ok[:, None], meas, 0.0), world_from_cam)
        cov[~ok] = np.eye(3)
        return xp, np.where(ok[:, None], xc, xp), cov, np.where(ok[:, None], meas, 0.0), ok

    # ---------------------------------------------------------------- tracks
    def _significant(self, motion: FloatArray, xp: FloatArray, cov_inv: FloatArray) -> bool:
        """The motion moves the points' centroid by more than the noise of a centroid of that
        many points (a cluster of badly measured static points moves by about nothing)."""
        c = xp.mean(axis=0)
        d = apply_motion(motion, c[None])[0] - c
        info = cov_inv.sum(axis=0)
        return bool(d @ info @ d > self.cfg.gate_chi2) and np.linalg.norm(d) > (
            self.cfg.min_displacement
        )

    def _continue_or_start(self, points: FloatArray, t: float, index: int, taken: list[int]) -> int:
        """Id of the missed track whose predicted centroid is nearest `points`' centroid (within
        `track_radius`), else of a new track."""
        c = points.mean(axis=0)
        best, best_d = -1, self.cfg.track_radius
        for oid, track in self._tracks.items():
            if track.missed == 0 or oid in taken:
                continue
            pred = track.centroid + track.velocity * (t - track.last_time)
            d = float(np.linalg.norm(pred - c))
            if d < best_d:
                best, best_d = oid, d
        if best >= 0:
            return best
        oid = self._next_id
        self._next_id += 1
        self._tracks[oid] = MoverTrack(
            oid, index, np.eye(4), np.zeros(3), c, points.min(axis=0), points.max(axis=0), t
        )
        return oid

    def _update_tracks(
        self,
        assigned: NDArray[np.int64],
        xp: FloatArray,
        xc: FloatArray,
        motions: dict[int, FloatArray],
        dt: float,
        t: float,
    ) -> list[int]:
        """Update the tracks' state; retire stale ones. Returns the ids to report."""
        cfg = self.cfg
        report: list[int] = []
        for oid in list(self._tracks):
            track = self._tracks[oid]
            rows = np.flatnonzero(assigned == oid)
            if rows.size < (cfg.min_points if track.hits == 0 else 3):
                assigned[rows] = -1
                track.missed += 1
                if track.missed > cfg.max_missed or track.hits == 0:
                    del self._tracks[oid]
                continue
            track.motion = motions.get(oid, track.motion)
            # The fitted motion at the points' centroid (weighs each point by its noise).
            c_prev = xp[rows].mean(axis=0)
            v_now = (apply_motion(track.motion, c_prev[None])[0] - c_prev) / dt
            a = cfg.velocity_smoothing if track.hits > 0 else 1.0
            track.velocity = a * v_now + (1 - a) * track.velocity
            track.centroid = xc[rows].mean(axis=0)
            # A robust box: the 5th to 95th percentiles (far points are noisy in depth).
            track.lo, track.hi = np.percentile(xc[rows], [5.0, 95.0], axis=0)
            track.last_time = t
            track.hits += 1
            track.missed = 0
            if track.hits >= cfg.min_hits:
                report.append(oid)
        return report

    def _report(self, oid: int, points: FloatArray, meas: FloatArray, index: int) -> MovingObject:
        track = self._tracks[oid]
        return MovingObject(
            object_id=oid,
            centroid=track.centroid.copy(),
            extent=track.hi - track.lo,
            velocity=track.velocity.copy(),
            num_points=len(points),
            points=points.copy(),
            pixels=meas[:, 0:3:2].copy(),
            age=index - track.first_frame,
        )

    # ---------------------------------------------------------------- image regions
    def _draw_region(self, shape: tuple[int, ...]) -> None:
        """`region`: the hulls of the confirmed objects' points, dilated by `mask_margin`."""
        pts = self._pts
        confirmed = [
            oid
            for oid in np.unique(pts.obj).tolist()
            if self._tracks[oid].hits >= self.cfg.min_hits
        ]
        self.region = hull_region(pts.px, pts.obj, confirmed, shape, self.cfg.mask_margin)

    def _replenish(self, frame: StereoFrame, world_from_cam: FloatArray) -> None:
        """New corners in the hull of objects short of points (checked by motion next frame)."""
        pts = self._pts
        if len(pts.obj) == 0:
            return
        ids, counts = np.unique(pts.obj, return_counts=True)
        short = ids[counts < self.cfg.target_points]
        if short.size == 0:
            return
        box = pixels_box(pts.px, frame.left.shape)
        if box is None:
            return
        x0, y0, x1, y1 = box
        labels = hull_labels(pts.px, pts.obj, box)
        wanted = np.zeros(int(labels.max()) + 1, bool)
        wanted[short[short + 1 < len(wanted)] + 1] = True
        labels[~wanted[labels]] = 0
        if not labels.any():
            return
        mask = np.zeros(frame.left.shape[:2], np.uint8)
        mask[y0:y1, x0:x1] = np.where(labels > 0, 255, 0)
        feats = detect_features(frame.left, self.config, existing=pts.px, mask=mask)
        if len(feats) == 0:
            return
        px = feats.keypoints
        lab = labels[
            np.clip(np.rint(px[:, 1]).astype(int) - y0, 0, labels.shape[0] - 1),
            np.clip(np.rint(px[:, 0]).astype(int) - x0, 0, labels.shape[1] - 1),
        ]
        obj = lab.astype(np.int64) - 1
        sm = match_stereo(frame.left, frame.right, px, self.config)
        meas = self._corrected(sm.measurements)
        pc = self.camera.triangulate(meas)
        ok = sm.valid & (obj >= 0) & np.isfinite(pc).all(axis=1)
        for oid in short.tolist():
            # A corner of the hull must also lie at the object's depth (not the background).
            z_obj = pts.cam[pts.obj == oid, 2]
            sel = obj == oid
            margin = max(1.0, 0.5 * float(np.ptp(z_obj)))
            ok[sel] &= (pc[sel, 2] > z_obj.min() - margin) & (pc[sel, 2] < z_obj.max() + margin)
        if not ok.any():
            return
        self._pts = MoverPoints(
            np.concatenate([pts.px, px[ok].astype(np.float32)]),
            np.concatenate([pts.meas, meas[ok]]),
            np.concatenate([pts.cam, pc[ok]]),
            np.concatenate([pts.obj, obj[ok]]),
        )
