"""Landmarks: their book-keeping, and their creation from gated stereo and monocular sightings.

A stereo landmark enters the graph at its first good sighting, triangulated from its disparity
(or at the caller's guess where that fits the measurement). A monocular one waits in a
`MonoTrack` until enough keyframes with enough parallax have seen it, and is then triangulated
from the current pose estimates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import NDArray

from vslam.backend.config import BackendConfig
from vslam.backend.graph import (
    MEASUREMENT_FACTORS,
    Factors,
    LandmarkKeys,
    keyframe_of,
    spread_deg,
)
from vslam.geometry.camera import StereoCamera
from vslam.geometry.gtsam_adapter import matrix_from_pose3, pose3_from_matrix
from vslam.geometry.se3 import invert_se3
from vslam.types import FloatArray

# A point must be this far in front of a camera (m) for its factor to be informative.
MIN_DEPTH = 0.05


@dataclass
class MonoTrack:
    """Monocular observations (keyframe id, (2,) pixels) of a landmark not yet in the graph."""

    views: list[tuple[int, FloatArray]] = field(default_factory=list)
    guess: FloatArray | None = None


@dataclass
class Sighting:
    """The first stereo sighting of a landmark not yet in the graph (it waits for a second
    keyframe to see it: `BackendConfig.confirm_keyframes`).

    Attributes:
        kf_id: the keyframe that saw it.
        measurement: (3,) (uL, uR, v) px.
        cam_point: (3,) metres in that keyframe's camera frame, triangulated from it. A
            landmark seen once moves with its keyframe, as it would in the graph, where its one
            factor holds it there.
    """

    kf_id: int
    measurement: FloatArray
    cam_point: FloatArray


@dataclass
class Staged:
    """What the next `update()` adds to the solver."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    keyframes: list[int] = field(default_factory=list)
    landmarks: dict[int, FloatArray] = field(default_factory=dict)  # new ones, world frame (m)
    gated: int = 0  # observations refused before reaching the graph
    # Keyframes that share a landmark with the staged ones (full smoothing: iSAM2's ordering).
    covisible: set[int] = field(default_factory=set)


@dataclass
class CachedPose:
    """A keyframe's pose as the staging step sees it (fixed until the next update)."""

    world_from_cam: FloatArray  # (4, 4)
    cam_from_world: FloatArray  # (4, 4)
    at_linearization: gtsam.Pose3 | None  # iSAM2's linearisation point, when in the solver


class LandmarkBook:
    """Which landmarks are in the solver, and what each has there.

    Attributes:
        keys: landmark id -> current variable key.
        in_graph: ids whose variable is in the solver (as of the last update).
        stereo_count, mono_count: measurements of each in the solver; the outlier test uses
            them to leave every landmark determined.
        observers: full smoothing: keyframes that observe each landmark.
        stamp: fixed lag: the clock of a landmark's newest observer (keeps it in the window).
        frozen: positions (3,) of landmarks marginalised out of the fixed-lag window.
        mono_tracks: monocular landmarks waiting for enough views.
        sightings: stereo landmarks seen by one keyframe, waiting for a second.
        dropped: landmarks removed whole by the outlier test.
    """

    def __init__(self) -> None:
        self.keys = LandmarkKeys()
        self.in_graph: set[int] = set()
        self.stereo_count: dict[int, int] = {}
        self.mono_count: dict[int, int] = {}
        self.observers: dict[int, list[int]] = {}
        self.stamp: dict[int, float] = {}
        self.frozen: dict[int, FloatArray] = {}
        self.mono_tracks: dict[int, MonoTrack] = {}
        self.sightings: dict[int, Sighting] = {}
        self._sighted_by: dict[int, list[int]] = {}  # keyframe -> ids it left waiting
        self.dropped = 0

    def wait(self, landmark_id: int, sighting: Sighting) -> None:
        """Keep a landmark's first sighting until a second keyframe sees it."""
        self.sightings[landmark_id] = sighting
        self._sighted_by.setdefault(sighting.kf_id, []).append(landmark_id)

    def forget_sightings(self, keep: int) -> list[int]:
        """Forget the waiting sightings of all but the newest `keep` keyframes that left some;
        returns the landmarks forgotten (seen by one keyframe only: culled)."""
        forgotten: list[int] = []
        while len(self._sighted_by) > keep:
            kf = next(iter(self._sighted_by))
            for lid in self._sighted_by.pop(kf):
                waiting = self.sightings.get(lid)
                if waiting is not None and waiting.kf_id == kf:
                    del self.sightings[lid]
                    forgotten.append(lid)
        return forgotten

    def shift_sightings(self, shift: float, stereo: StereoCamera) -> None:
        """The disparity offset moved by `shift` px: waiting sightings measure uR - shift, and
        sit where that triangulates (as a landmark seen once would move in the graph)."""
        for waiting in self.sightings.values():
            waiting.measurement = waiting.measurement.copy()
            waiting.measurement[1] -= shift
            waiting.cam_point = stereo.triangulate(waiting.measurement[None])[0]

    def key(self, landmark_id: int) -> int:
        return self.keys.key(landmark_id)

    def id_of(self, key: int) -> int | None:
        return self.keys.landmark_id(key)

    def retire(self, landmark_id: int) -> None:
        """The landmark's variable leaves the solver: a later sighting starts a new one, with
        counts from zero."""
        self.in_graph.discard(landmark_id)
        self.keys.renew(landmark_id)
        self.stereo_count.pop(landmark_id, None)
        self.mono_count.pop(landmark_id, None)
        self.observers.pop(landmark_id, None)
        self.stamp.pop(landmark_id, None)

    def recount(self, graph: gtsam.NonlinearFactorGraph, fixed_lag: bool) -> None:
        """Reset each landmark's measurement counts (and observers) to what `graph`, a rebuilt
        solver's factors, holds: a rebuild drops factors, and whole landmarks, behind their
        back, and a stale count would let the outlier test remove a landmark's last
        measurement."""
        stereo: dict[int, int] = {}
        mono: dict[int, int] = {}
        observers: dict[int, list[int]] = {}
        for i in range(graph.size()):
            f = graph.at(i)
            if not isinstance(f, MEASUREMENT_FACTORS):
                continue
            pose_key, point_key = f.keys()
            lid = self.id_of(point_key)
            if lid is None:
                continue
            counts = stereo if isinstance(f, gtsam.GenericStereoFactor3D) else mono
            counts[lid] = counts.get(lid, 0) + 1
            seen = observers.setdefault(lid, [])
            kf = keyframe_of(pose_key)
            if kf not in seen:
                seen.append(kf)
        self.stereo_count = stereo
        self.mono_count = mono
        if not fixed_lag:
            self.observers = observers


class LandmarkStager:
    """Gates sightings and stages the factors (and new landmark variables) they give.

    Args:
        config: the back end's configuration.
        factors: factor constructors.
        stereo: the stereo rig (None in monocular mode).
        book: the landmark book.
        staged: the pending update (shared with the facade).
        position: current world position (3,) of a landmark, pending or solved, or None.
        cached_pose: a keyframe's `CachedPose`, or None if unknown.
        in_window: whether a keyframe is pending or still in the solver.
        clock: keyframe id -> fixed-lag clock.
        fixed_lag: whether the solver is a fixed-lag window.
    """

    def __init__(
        self,
        config: BackendConfig,
        factors: Factors,
        stereo: StereoCamera | None,
        book: LandmarkBook,
        staged: Callable[[], Staged],
        position: Callable[[int], FloatArray | None],
        cached_pose: Callable[[int], CachedPose | None],
        in_window: Callable[[int], bool],
        clock: dict[int, float],
        fixed_lag: bool,
    ):
        self.config = config
        self.factors = factors
        self.stereo = stereo
        self.pinhole = factors.pinhole
        self.book = book
        self._staged = staged
        self._position = position
        self._cached_pose = cached_pose
        self._in_window = in_window
        self._clock = clock
        self._fixed_lag = fixed_lag
        self.constraining = 0  # sightings of known landmarks in the keyframe being staged

    def touch(self, landmark_id: int, kf_id: int) -> None:
        """Book-keeping for a new factor between keyframe `kf_id` and a landmark.

        Fixed lag: the landmark stays in the window as long as this keyframe does. Full
        smoothing: the landmark's earlier observers are covisible with `kf_id`.
        """
        if self._fixed_lag:
            self.book.stamp[landmark_id] = self._clock[kf_id]
            return
        observers = self.book.observers.setdefault(landmark_id, [])
        self._staged().covisible.update(observers)
        observers.append(kf_id)

    def add_stereo(
        self,
        kf_id: int,
        cam_from_world: FloatArray,
        ids: NDArray[np.int64],
        meas: FloatArray,
        guesses: dict[int, FloatArray],
    ) -> int:
        """Gate (K,) stereo sightings `meas` (K, 3) = (uL, uR, v) px (vectorised), then stage
        their factors; returns how many were accepted."""
        cfg = self.config
        stereo = self.stereo
        assert stereo is not None
        staged, book, make = self._staged(), self.book, self.factors
        n = len(ids)
        if n == 0:
            return 0
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        world_from_cam = invert_se3(cam_from_world)
        finite = np.isfinite(meas).all(axis=1)
        safe = np.where(finite[:, None], meas, 0.0)
        disparity = safe[:, 0] - safe[:, 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            depth = stereo.disparity_to_depth(disparity)
            good = finite & (disparity >= cfg.min_disparity) & (depth <= cfg.max_depth)
        _, first = np.unique(ids, return_index=True)
        unique = np.zeros(n, dtype=bool)
        unique[first] = True
        # Current position of every landmark: pending, in the solver, or none (new).
        positions = np.full((n, 3), np.nan)
        existing = np.zeros(n, dtype=bool)
        id_list = ids.tolist()
        for i, lid in enumerate(id_list):
            if not unique[i]:
                continue
            pos = self._position(lid)
            if pos is not None:
                positions[i] = pos
                existing[i] = True
            elif lid in book.frozen:
                # Marginalised out of the fixed-lag window: start a new variable for it.
                book.keys.renew(lid)
                book.frozen.pop(lid)
        new = unique & ~existing & good
        if new.any():
            tri = stereo.triangulate(safe[new]) @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
            rows = np.flatnonzero(new)
            with_guess = [j for j, i in enumerate(rows.tolist()) if id_list[i] in guesses]
            if with_guess:
                # The caller's guess replaces the triangulation only where it fits the
                # measurement: one far off would stay there, as its only measurement is kept.
                which = np.asarray(with_guess)
                guess = np.array([guesses[id_list[i]] for i in rows[which].tolist()])
                p = guess @ R.T + t
                ahead = p[:, 2] > MIN_DEPTH
                with np.errstate(invalid="ignore"):
                    predicted = stereo.project(np.where(ahead[:, None], p, 1.0))
                    err = np.abs(predicted - safe[rows[which]]).max(axis=1)
                fits = ahead & (err <= cfg.max_init_reprojection)
                tri[which[fits]] = guess[fits]
            positions[new] = tri
        with np.errstate(invalid="ignore"):
            p_cam = positions @ R.T + t
            in_front = p_cam[:, 2] > MIN_DEPTH
            predicted = stereo.project(np.where(in_front[:, None], p_cam, 1.0))
            err_stereo = np.abs(predicted - safe).max(axis=1)
            err_mono = np.linalg.norm(predicted[:, [0, 2]] - safe[:, [0, 2]], axis=1)
        ok_new = new & in_front
        ok_stereo = unique & existing & finite & in_front & good
        ok_stereo &= err_stereo <= cfg.max_init_reprojection
        ok_mono = unique & existing & finite & in_front & ~good & cfg.far_as_mono
        ok_mono &= err_mono <= cfg.max_init_reprojection
        waiting = 0
        if cfg.confirm_keyframes > 1 and (book.in_graph or staged.landmarks):
            # (The map's first keyframe puts its landmarks in at once: the next ones refine
            # their pose guesses against them.)
            confirmed = self._confirm(kf_id, cam_from_world, ids, meas, positions, ok_new)
            waiting = int(ok_new.sum() - confirmed.sum())
            ok_new &= confirmed
            # A confirmed landmark's sighting here links it to an earlier keyframe.
            self.constraining += int(confirmed.sum())
        for i in np.flatnonzero(ok_new).tolist():
            lid = id_list[i]
            staged.values.insert(book.key(lid), gtsam.Point3(*positions[i]))
            staged.landmarks[lid] = positions[i]
        for i in np.flatnonzero(ok_new | ok_stereo).tolist():
            lid = id_list[i]
            book.stereo_count[lid] = book.stereo_count.get(lid, 0) + 1
            staged.graph.add(make.stereo(kf_id, book.key(lid), meas[i]))
            self.touch(lid, kf_id)
        for i in np.flatnonzero(ok_mono).tolist():
            lid = id_list[i]
            book.mono_count[lid] = book.mono_count.get(lid, 0) + 1
            staged.graph.add(make.mono(kf_id, book.key(lid), meas[i, [0, 2]]))
            self.touch(lid, kf_id)
        accepted = int(ok_new.sum() + ok_stereo.sum() + ok_mono.sum()) + waiting
        self.constraining += int(ok_stereo.sum() + ok_mono.sum())
        staged.gated += n - accepted
        return accepted

    def _confirm(
        self,
        kf_id: int,
        cam_from_world: FloatArray,
        ids: NDArray[np.int64],
        meas: FloatArray,
        positions: FloatArray,
        rows: NDArray[np.bool_],
    ) -> NDArray[np.bool_]:
        """New landmarks' sightings (`rows` of the (K,) `ids`, (K, 3) `meas` px) either confirm
        the landmark's waiting first sighting, or wait themselves.

        A confirmed landmark enters at its first sighting's position (written into
        `positions` (K, 3)), with that sighting's factor staged here; the caller stages the
        current one. A sighting that does not fit the waiting one replaces it.

        Returns:
            (K,) bool, the confirmed rows.
        """
        cfg, book, stereo = self.config, self.book, self.stereo
        assert stereo is not None
        confirmed = np.zeros(len(ids), dtype=bool)
        candidates = np.flatnonzero(rows)
        if candidates.size == 0:
            return confirmed
        estimate = np.full((candidates.size, 3), np.nan)
        start = np.full((candidates.size, 3), np.nan)
        firsts: list[Sighting | None] = []
        at_keyframe: dict[int, tuple[FloatArray, FloatArray] | None] = {}
        for j, lid in enumerate(ids[candidates].tolist()):
            first = book.sightings.get(lid)
            firsts.append(first)
            if first is None or first.kf_id == kf_id:
                continue
            if first.kf_id not in at_keyframe:
                at_keyframe[first.kf_id] = self._sighting_frames(first.kf_id, kf_id)
            frames = at_keyframe[first.kf_id]
            if frames is not None:
                estimate[j] = frames[0][:3, :3] @ first.cam_point + frames[0][:3, 3]
                start[j] = frames[1][:3, :3] @ first.cam_point + frames[1][:3, 3]
        with np.errstate(invalid="ignore"):
            p_cam = estimate @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
            ahead = p_cam[:, 2] > MIN_DEPTH
            err = np.abs(stereo.project(np.where(ahead[:, None], p_cam, 1.0)) - meas[candidates])
            fits = ahead & (err.max(axis=1) <= cfg.max_init_reprojection)
        # Where the graph would hold a landmark seen once: at its triangulation (its one
        # factor is met exactly there, whatever the caller guessed).
        cam_points = stereo.triangulate(meas[candidates])
        for j, i in enumerate(candidates.tolist()):
            first = firsts[j]
            if fits[j] and first is not None:
                positions[i] = start[j]
                self._stage_first(int(ids[i]), first)
                confirmed[i] = True
            else:
                book.wait(int(ids[i]), Sighting(kf_id, meas[i].copy(), cam_points[j]))
        return confirmed

    def _sighting_frames(self, first_kf: int, kf_id: int) -> tuple[FloatArray, FloatArray] | None:
        """(4, 4) world_from_cam of keyframe `first_kf` at its estimate and at its
        linearisation point, when keyframe `kf_id` may confirm its waiting sightings (it is
        another keyframe, still in the window); else None. A confirmed variable starts at the
        linearisation point's position, where the first sighting's factor has no residual as
        iSAM2 linearises it: as if it had been in the graph from its keyframe on."""
        if first_kf == kf_id or not self._in_window(first_kf):
            return None
        lag = self.config.fixed_lag
        if lag is not None and self._clock[first_kf] <= self._clock[kf_id] - (lag - 1):
            # Its keyframe leaves the fixed-lag window at this update: no new factor on it.
            return None
        pose = self._cached_pose(first_kf)
        if pose is None:
            return None
        if pose.at_linearization is None:
            return pose.world_from_cam, pose.world_from_cam
        return pose.world_from_cam, matrix_from_pose3(pose.at_linearization)

    def _sighting_position(
        self, first: Sighting | None, kf_id: int
    ) -> tuple[FloatArray, FloatArray] | None:
        """(3,) world positions of a waiting sighting that keyframe `kf_id` may confirm, at
        its keyframe's estimate and linearisation point (`_sighting_frames`), or None."""
        frames = None if first is None else self._sighting_frames(first.kf_id, kf_id)
        if first is None or frames is None:
            return None
        estimate, start = frames
        return (
            estimate[:3, :3] @ first.cam_point + estimate[:3, 3],
            start[:3, :3] @ first.cam_point + start[:3, 3],
        )

    def _stage_first(self, lid: int, first: Sighting) -> None:
        """Stage a confirmed landmark's first sighting (the caller stages its variable)."""
        self._staged().graph.add(
            self.factors.stereo(first.kf_id, self.book.key(lid), first.measurement)
        )
        self.book.stereo_count[lid] = self.book.stereo_count.get(lid, 0) + 1
        self.touch(lid, first.kf_id)
        del self.book.sightings[lid]

    def add_mono(
        self,
        kf_id: int,
        cam_from_world: FloatArray,
        ids: NDArray[np.int64],
        uv: FloatArray,
        guesses: dict[int, FloatArray],
    ) -> int:
        """Gate (J,) monocular sightings `uv` (J, 2) px, then stage them: factors on known
        landmarks, views of monocular tracks (which enter the graph once determined)."""
        cfg = self.config
        staged, book = self._staged(), self.book
        finite = np.isfinite(uv).all(axis=1)
        accepted = 0
        for i, lid in enumerate(ids.tolist()):
            if not finite[i]:
                staged.gated += 1
                continue
            existing = self._position(lid)
            if existing is not None:
                p_cam = cam_from_world[:3, :3] @ existing + cam_from_world[:3, 3]
                if p_cam[2] <= MIN_DEPTH:
                    staged.gated += 1
                    continue
                pred = self.pinhole.project(p_cam)[0]
                if np.linalg.norm(pred - uv[i]) > cfg.max_init_reprojection:
                    staged.gated += 1
                    continue
                staged.graph.add(self.factors.mono(kf_id, book.key(lid), uv[i]))
                self.touch(lid, kf_id)
                book.mono_count[lid] = book.mono_count.get(lid, 0) + 1
                accepted += 1
                self.constraining += 1
                continue
            if cfg.mode == "stereo":
                # A monocular sighting of a landmark unknown to the graph cannot place it, but
                # it confirms one whose first (stereo) sighting waits.
                if self._confirm_mono(kf_id, cam_from_world, lid, uv[i]):
                    accepted += 1
                    self.constraining += 1
                else:
                    staged.gated += 1
                continue
            track = book.mono_tracks.setdefault(lid, MonoTrack())
            track.views.append((kf_id, uv[i].copy()))
            if lid in guesses:
                track.guess = guesses[lid]
            if len(track.views) >= cfg.mono_min_views:
                accepted += self._try_init_mono(lid, track)
        return accepted

    def _confirm_mono(
        self, kf_id: int, cam_from_world: FloatArray, lid: int, uv: FloatArray
    ) -> bool:
        """Enter a landmark whose first stereo sighting waits, on a monocular sighting (2,) px
        from keyframe `kf_id` that fits it; returns whether it entered."""
        first = self.book.sightings.get(lid)
        found = self._sighting_position(first, kf_id)
        if first is None or found is None:
            return False
        position, start = found
        p_cam = cam_from_world[:3, :3] @ position + cam_from_world[:3, 3]
        if p_cam[2] <= MIN_DEPTH:
            return False
        if np.linalg.norm(self.pinhole.project(p_cam)[0] - uv) > self.config.max_init_reprojection:
            return False
        staged, book = self._staged(), self.book
        staged.values.insert(book.key(lid), gtsam.Point3(*start))
        staged.landmarks[lid] = start
        self._stage_first(lid, first)
        staged.graph.add(self.factors.mono(kf_id, book.key(lid), uv))
        book.mono_count[lid] = book.mono_count.get(lid, 0) + 1
        self.touch(lid, kf_id)
        return True

    def _try_init_mono(self, lid: int, track: MonoTrack) -> int:
        """Enter a monocular landmark once its views in the window determine it; returns 1 if
        it entered."""
        cfg = self.config
        staged, book = self._staged(), self.book
        views = [(k, uv) for k, uv in track.views if self._in_window(k)]
        if len(views) < cfg.mono_min_views:
            return 0
        cached = [self._cached_pose(k) for k, _ in views]
        if any(c is None for c in cached):
            return 0
        world_from = np.stack([c.world_from_cam for c in cached])  # (V, 4, 4)
        cam_from = np.stack([c.cam_from_world for c in cached])
        uvs = np.stack([uv for _, uv in views])  # (V, 2)
        rays = np.einsum("vij,vj->vi", world_from[:, :3, :3], self.pinhole.unproject(uvs))
        if spread_deg(rays) < cfg.mono_min_parallax_deg:
            return 0
        # The caller's guess may be at another scale or pose than the map (a front end's own
        # state); triangulating from the current pose estimates is consistent with the map.
        # Keep whichever reprojects better into the views.
        best, best_err = None, None
        for point in (track.guess, self._triangulate(world_from, uvs)):
            if point is None or not np.isfinite(point).all():
                continue
            err = self._view_errors(point, world_from, cam_from, uvs)
            if err is not None and (best_err is None or np.sum(err**2) < np.sum(best_err**2)):
                best, best_err = point, err
        if best is None or best_err is None or best_err.max() > cfg.max_init_reprojection:
            return 0
        # GTSAM linearises the new factors at the poses' linearisation point, which may lag the
        # estimate by up to the relinearisation threshold: a near point in front of the
        # estimate can be behind that pose, where the factor gives no information.
        point3 = gtsam.Point3(*best)
        for c in cached:
            pose = c.at_linearization
            if pose is not None and pose.transformTo(point3)[2] <= MIN_DEPTH:
                return 0
        key = book.key(lid)
        staged.values.insert(key, point3)
        staged.landmarks[lid] = best
        for k, uv in views:
            staged.graph.add(self.factors.mono(k, key, uv))
        for k, _ in views:
            self.touch(lid, k)
        book.mono_count[lid] = len(views)
        del book.mono_tracks[lid]
        return 1

    def _view_errors(
        self, point: FloatArray, world_from: FloatArray, cam_from: FloatArray, uvs: FloatArray
    ) -> FloatArray | None:
        """(V,) reprojection errors (px) of `point` (3,) into the views, or None if it is behind
        one of them, or so far that its rays from the cameras meet at less than the minimum
        parallax (its depth would be undetermined)."""
        p_cam = np.einsum("vij,j->vi", cam_from[:, :3, :3], point) + cam_from[:, :3, 3]
        if (p_cam[:, 2] <= MIN_DEPTH).any():
            return None
        if spread_deg(point - world_from[:, :3, 3]) < self.config.mono_min_parallax_deg:
            return None
        return np.linalg.norm(self.pinhole.project(p_cam) - uvs, axis=1)

    def _triangulate(self, world_from: FloatArray, uvs: FloatArray) -> FloatArray | None:
        """Linear (DLT) triangulation (3,) world frame from (V, 4, 4) world_from_cam and (V, 2)
        pixels, by GTSAM; None when the views do not determine a point in front of them."""
        poses = gtsam.Pose3Vector([pose3_from_matrix(T) for T in world_from])
        pixels = gtsam.Point2Vector([np.asarray(uv, dtype=np.float64) for uv in uvs])
        try:
            return np.asarray(gtsam.triangulatePoint3(poses, self.factors.K_mono, pixels, 1e-9))
        except RuntimeError:  # GTSAM's TriangulationUnderconstrained/CheiralityException
            return None
