"""Frames -> front end -> keyframe policy -> iSAM2 back end -> map, online, frame by frame."""

from __future__ import annotations

import dataclasses
import logging
import time
import weakref
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vslam.config import ConfigError
from vslam.frames import StereoFrame, StereoSequence
from vslam.frontend import FrameResult, StereoTracker
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3
from vslam.io.errors import SequenceError
from vslam.map import MapPoints, SlamMap
from vslam.pipeline.backend_process import BackendProcess
from vslam.pipeline.config import PRESETS, PipelineConfig
from vslam.pipeline.events import (
    BackendRestarted,
    EventBus,
    FrameTracked,
    KeyframeAdded,
    LoopClosed,
    MapUpdated,
    RelocalizationFailed,
    Relocalized,
    Subscriber,
    TrackingLost,
)
from vslam.pipeline.loops import LoopDetector
from vslam.pipeline.mapping import Mapper, keyframe_record
from vslam.pipeline.mapping_worker import MappingWorker
from vslam.pipeline.messages import Correction, KeyframeMessage, MapState
from vslam.pipeline.movers import MoverReports
from vslam.pipeline.prefetch import Prefetcher
from vslam.pipeline.realtime import RealtimeStats
from vslam.pipeline.result import PipelineResult
from vslam.types import FloatArray

log = logging.getLogger(__name__)

__all__ = ["PRESETS", "NoMapError", "Pipeline", "PipelineConfig", "PipelineResult", "run_sequence"]


class NoMapError(SequenceError):
    """No frame of a whole run could start a map (every one was black, over-exposed, textureless
    or otherwise unusable), so the run has no pose to report."""


@dataclass
class _FrameRecord:
    index: int
    timestamp: float
    status: str
    keyframe: int  # frame index of the reference keyframe (-1: not initialised, no pose)
    kf_from_cam: FloatArray | None  # (4, 4) pose relative to that keyframe


class Pipeline:
    """Online stereo SLAM: feed frames one at a time with `process`, or a sequence with `run`."""

    def __init__(
        self,
        camera: StereoCamera,
        config: PipelineConfig | None = None,
        start_map: SlamMap | None = None,
    ) -> None:
        """Args:
        camera: the rectified stereo calibration of the frames.
        config: pipeline parameters (defaults by default).
        start_map: a saved map to start from (map reuse): frames are first localised in it,
            then tracking goes on in its frame and, unless `config.localize_only`, the map
            grows. The caller checks that it was made with the same camera.
        """
        self.camera = camera
        self.config = config or PipelineConfig()
        if self.config.localize_only and start_map is None:
            raise ConfigError("localize_only needs a map to localise in (start_map)")
        self.events = EventBus()
        self.tracker = StereoTracker(camera, self.config.frontend)
        cfg = self.config
        loops = cfg.loops
        if start_map is not None and not loops.relocalize:
            raise ConfigError("a start map needs relocalisation on (loops.relocalize)")
        self.parallel = cfg.parallel and cfg.use_backend and not cfg.localize_only
        self.remote: BackendProcess | None = None
        self.worker: MappingWorker | None = None
        if self.parallel:
            # Tracking keeps a mirror of the map (local maps, relocalisation); the back end
            # and loop closing run in their own process on its twin.
            self.mapper = Mapper(
                None, start_map, cfg.revise_window, cfg.frontend.local_map.keyframes, mirror=True
            )
            self.mapper.start_after_map()
            self.backend = None
            self.detector: LoopDetector | None = None
            if loops.relocalize:
                self.detector = LoopDetector(camera, self.mapper.map, loops, cfg.frontend)
            # The process holds this pipeline weakly: a pipeline dropped without close() is
            # collected, and its finaliser stops the process.
            mirror = self.mapper.map
            restarted = weakref.WeakMethod(self._backend_restarted)

            def on_restart(reason: str, keyframes: int) -> None:
                callback = restarted()
                if callback is not None:
                    callback(reason, keyframes)

            self.remote = BackendProcess(
                camera, cfg, start_map, lambda: mirror, on_restart=on_restart
            )
            self._finalizer = weakref.finalize(self, self.remote.close)
        else:
            self.worker = MappingWorker(camera, cfg, start_map, seed=start_map is not None)
            self.mapper = self.worker.mapper
            self.backend = self.worker.backend
            self.detector = self.worker.detector
        self._frames: list[_FrameRecord] = []
        self._kf_poses: dict[int, FloatArray] = {}  # latest pose of each keyframe
        self._kf_obs: dict[int, tuple[NDArray[np.int64], FloatArray]] = {}
        self._landmark_color: dict[int, int] = {}
        self._new_landmarks: dict[int, tuple[NDArray[np.int64], FloatArray]] = {}
        self._current_index = 0  # frame being processed
        if loops.relocalize and self.detector is not None:
            self.tracker.relocalizer = self._localize
            self.tracker.max_relocalize_frames = loops.max_relocalize_frames
        self._index_offset = 0
        if start_map is not None:
            self.tracker.reserve_ids(self.mapper.next_landmark_id())
            # Keyframe ids are frame indices; this run's come after the saved map's.
            self._index_offset = max(start_map.keyframes, default=-1) + 1
            self._kf_poses.update({k: kf.world_from_cam for k, kf in start_map.keyframes.items()})
            self.tracker.must_relocalize = True
        self._lost_since: int | None = None
        self._movers = MoverReports()
        self.loops: list[LoopClosed] = []
        self.relocalizations: list[Relocalized] = []
        self.restarts: list[BackendRestarted] = []
        self.realtime = RealtimeStats("parallel" if self.parallel else "sync")
        self._timings: dict[str, float] = {}
        self._t_start: float | None = None
        self._processing_s = 0.0
        self._last_pose_at: float | None = None  # perf_counter() when the last frame was posed

    def subscribe(self, callback: Subscriber) -> Callable[[], None]:
        """Receive FrameTracked / KeyframeAdded / MapUpdated / TrackingLost events."""
        return self.events.subscribe(callback)

    # ------------------------------------------------------------------ per frame
    def process(self, frame: StereoFrame) -> FrameResult:
        """Track one stereo frame; keyframes go to the back end. Returns the front-end result.

        Raises:
            ValueError: when the frame does not match the calibration (size) or goes back in time.
        """
        if frame.left.shape != (self.camera.height, self.camera.width):
            raise ValueError(
                f"frame {frame.index}: image size {frame.left.shape[1]}x{frame.left.shape[0]} "
                f"differs from the calibration's {self.camera.width}x{self.camera.height}"
            )
        if self._frames and frame.timestamp < self._frames[-1].timestamp:
            raise ValueError(
                f"frame {frame.index}: timestamp {frame.timestamp} is before the previous frame's"
            )
        if self._index_offset:
            frame = dataclasses.replace(frame, index=frame.index + self._index_offset)
        if self._t_start is None:
            self._t_start = time.perf_counter()
        t0 = time.perf_counter()
        if self.remote is not None:
            self._current_index = frame.index
            for correction in self.remote.poll():
                self._apply(correction)
        attempts_before = self.tracker.relocalize_attempts
        busy = (
            self.remote is not None
            and self.config.max_backend_lag > 0
            and self.remote.waiting >= self.config.max_backend_lag
        )
        result = self.tracker.process(frame, mapping_busy=busy)
        if result.keyframe_deferred:
            self.realtime.defer(result.keyframe_deferred)
        for stage, ms in result.timings_ms.items():
            self._timings[stage] = self._timings.get(stage, 0.0) + ms
        self._report_relocalization(result, attempts_before)
        if result.world_from_cam is None:  # no map yet: no pose, nothing for the back end
            self._frames.append(
                _FrameRecord(result.index, result.timestamp, result.status, -1, None)
            )
            self._frame_done(t0)
            self._emit_tracked(result, None)
            return result
        if result.is_keyframe:
            if self.config.localize_only:
                self._kf_poses[result.index] = result.world_from_cam.copy()
                self._localized_keyframe(result)
            else:
                self._keyframe(frame, result)
        if result.is_keyframe:
            # A keyframe is its own reference: it follows every revision of its back-end pose.
            kf, kf_from_cam = result.index, np.eye(4)
        else:
            kf = self.tracker.last_keyframe_index
            kf_pose = self._kf_poses.get(kf, result.world_from_cam)
            kf_from_cam = invert_se3(kf_pose) @ result.world_from_cam
        self._frames.append(
            _FrameRecord(result.index, result.timestamp, result.status, kf, kf_from_cam)
        )
        self._frame_done(t0)
        self._emit_tracked(result, self._kf_poses[kf] @ kf_from_cam)
        if result.status == "lost":
            self.events.emit(TrackingLost(result.index, result.timestamp, "too few inliers"))
        return result

    def _frame_done(self, t0: float) -> None:
        """Count a frame's processing time and the back end's lag after it."""
        self._last_pose_at = time.perf_counter()
        dt = self._last_pose_at - t0
        self._processing_s += dt
        self.realtime.frame(1e3 * dt, self.remote.waiting if self.remote is not None else 0)

    def _emit_tracked(self, result: FrameResult, world_from_cam: FloatArray | None) -> None:
        n = len(self._frames)
        fps = n / self._processing_s if self._processing_s > 0 else 0.0
        self.events.emit(
            FrameTracked(
                result.index - self._index_offset,
                result.timestamp,
                world_from_cam,
                result.status,
                result.is_keyframe,
                result.num_inliers,
                fps,
            )
        )
        moving = self._movers.event(result, result.index - self._index_offset)
        if moving is not None:  # after the frame's FrameTracked
            self.events.emit(moving)

    def _remember_colors(self, frame: StereoFrame, result: FrameResult) -> None:
        ids = result.observation_ids
        if not len(ids):
            return
        uv = np.round(result.observations[:, [0, 2]]).astype(np.int64)
        h, w = frame.left.shape
        uv[:, 0] = np.clip(uv[:, 0], 0, w - 1)
        uv[:, 1] = np.clip(uv[:, 1], 0, h - 1)
        grey = frame.left[uv[:, 1], uv[:, 0]]
        for lid, g in zip(ids.tolist(), grey.tolist(), strict=True):
            self._landmark_color.setdefault(lid, g)

    def _keyframe(self, frame: StereoFrame, result: FrameResult) -> None:
        """Map a keyframe, apply the corrections that came back, give the tracker its local
        map."""
        assert result.world_from_cam is not None
        index = result.index
        self._kf_poses[index] = result.world_from_cam.copy()
        self._kf_obs[index] = (result.observation_ids, result.observations)
        self._remember_colors(frame, result)
        if self.remote is None:
            self._new_landmarks[index] = (result.new_landmark_ids, result.new_landmark_positions)
        reference = result.previous_keyframe_index
        message = KeyframeMessage.from_result(
            result,
            self.tracker.landmark_ids,
            reference,
            self._kf_poses.get(reference),
        )
        t_be = time.perf_counter()
        if self.remote is not None:
            self.mapper.add_keyframe(result, self.tracker.landmark_ids)  # the mirror
            if self.detector is not None:
                keyframe = self.mapper.map.keyframes[index]
                self.detector.places.add(keyframe.id, keyframe.descriptors)
            self.remote.submit(message)
            # The keyframe is in the map now, at the front end's pose (the back end's revision
            # follows as a MapUpdated): viewers and sessions see it with its own frame.
            observations = len(result.observation_ids) + len(result.mono_ids)
            self.events.emit(
                KeyframeAdded(
                    index,
                    result.world_from_cam.copy(),
                    observations,
                    result.new_landmark_ids,
                    result.new_landmark_positions,
                )
            )
            corrections = self.remote.poll()
            self._time("backend", t_be)
        else:
            assert self.worker is not None
            loops_before = self.worker.loop_ms
            corrections = self.worker.handle([message])
            if self.backend is not None:
                self._timings["backend"] = self._timings.get("backend", 0.0) + (
                    1e3 * (time.perf_counter() - t_be) - (self.worker.loop_ms - loops_before)
                )
            if self.detector is not None:
                loops_ms = self.worker.loop_ms - loops_before
                self._timings["loops"] = self._timings.get("loops", 0.0) + loops_ms
        if self.backend is not None or self.remote is not None:  # VO has nothing to revise
            for correction in corrections:
                self._apply(correction)
        self.tracker.set_local_map(self.mapper.local_map(index, self.tracker.landmark_ids))

    def _time(self, stage: str, since: float) -> None:
        self._timings[stage] = self._timings.get(stage, 0.0) + 1e3 * (time.perf_counter() - since)

    def _backend_restarted(self, reason: str, keyframes: int) -> None:
        """The back-end process died and runs again from the mirror map."""
        event = BackendRestarted(
            self._current_index - self._index_offset, reason, keyframes, len(self.restarts) + 1
        )
        self.restarts.append(event)
        self.events.emit(event)

    def _localized_keyframe(self, result: FrameResult) -> None:
        """Localise-only mode: the map does not grow; the tracker searches the map's
        landmarks around the saved keyframe nearest to it."""
        assert result.world_from_cam is not None and self.detector is not None
        near = self.mapper.nearest_keyframes(result.world_from_cam, 3)
        if not near:
            return
        nearest = near[0]
        # Anchor the keyframe in the saved map: PnP against the nearest saved places.
        hits = self.detector.verify(keyframe_record(result), near)
        if hits:
            pose = max(hits, key=lambda h: h.num_inliers).world_from_cam
            self._kf_poses[result.index] = pose
            self.tracker.update_map({result.index: pose})
        self.tracker.set_local_map(self.mapper.local_map(nearest, self.tracker.landmark_ids))

    def _localize(
        self, index: int, meas: FloatArray, desc: NDArray[np.uint8]
    ) -> tuple[FloatArray, MapPoints, int, int] | None:
        """The tracker's relocaliser: a lost frame against the place database."""
        assert self.detector is not None
        hit = self.detector.relocalize(index, meas, desc)
        if hit is None:
            return None
        return hit.world_from_cam, hit.points, hit.match, hit.num_inliers

    def _report_relocalization(self, result: FrameResult, attempts_before: int) -> None:
        """Relocalized / RelocalizationFailed events for a frame that tried to relocalise."""
        tried = self.tracker.relocalize_attempts > attempts_before
        retracked = self._lost_since is not None and result.status == "tracking"
        if result.status == "relocalized" or retracked:
            if retracked:  # found again in the map through the motion prior after the loss
                keyframe, inliers = result.previous_keyframe_index, result.num_inliers
            else:
                keyframe, inliers = self.tracker.last_relocalization or (-1, 0)
            since = self._lost_since if self._lost_since is not None else result.index
            event = Relocalized(
                result.index,
                result.timestamp,
                result.world_from_cam.copy(),  # type: ignore[union-attr]
                keyframe,
                inliers,
                result.index - since,
            )
            self.relocalizations.append(event)
            self.events.emit(event)
            self._lost_since = None
        elif tried:
            if self._lost_since is None:
                self._lost_since = result.index - 1
            self.events.emit(
                RelocalizationFailed(
                    result.index,
                    result.timestamp,
                    result.index - self._lost_since,
                    "no verified place in the map",
                )
            )
        elif result.status != "lost":
            self._lost_since = None
        if result.status == "lost" and self._lost_since is None:
            self._lost_since = result.index

    def _rebase_later(self, revised: dict[int, FloatArray]) -> dict[int, FloatArray]:
        """Parallel mode: keyframes newer than the newest revised one (sent, not yet mapped)
        move with it, as the tracker moves them (`PoseHistory.correct`), so the frames attached
        to them keep their place. Returns those keyframes' new poses."""
        known = [k for k in revised if k in self._kf_poses]
        if not known:
            return {}
        ref = max(known)
        delta = revised[ref] @ invert_se3(self._kf_poses[ref])
        moved: dict[int, FloatArray] = {}
        for kf in reversed(self._kf_poses):  # keyframes were added in frame order
            if kf <= ref:
                break
            if kf not in revised:
                moved[kf] = delta @ self._kf_poses[kf]
        self._kf_poses.update(moved)
        return moved

    def _apply(self, correction: Correction) -> None:
        """Push a correction from mapping to the tracker, the mirror map and the subscribers."""
        revised = correction.pose_dict
        ids, pts = correction.landmark_ids, correction.landmarks
        if self.remote is not None:
            self.mapper.absorb(correction)
            self.mapper.map.set_poses(self._rebase_later(revised))
        loop = correction.loop
        if loop is not None:
            moved = {
                k: p for k, p in revised.items() if not np.allclose(p, self._kf_poses.get(k, p))
            }
            self._kf_poses.update(revised)
            self.tracker.relabel_landmarks(loop.pairs)
            self.tracker.update_map(revised, (ids, pts))
            event = LoopClosed(
                loop.query,
                loop.match,
                loop.inliers,
                loop.fused,
                loop.correction_m,
                loop.correction_deg,
                moved,
                loop.update_ms,
                loop.method,
            )
            self.loops.append(event)
            self.events.emit(event)
            self.events.emit(MapUpdated(revised, ids, pts, loop.update_ms))
            return
        self._kf_poses.update(revised)
        if len(correction.rejected):
            self.tracker.remove_landmarks(correction.rejected)
        self.tracker.update_map(revised, (ids, pts))
        if self.remote is None:  # sync mode: the keyframe and its revision come together
            for kf, accepted in zip(
                correction.keyframes.tolist(), correction.accepted.tolist(), strict=True
            ):
                new_ids, new_pts = self._new_landmarks.pop(kf)
                pose = revised.get(kf, self._kf_poses[kf])
                self.events.emit(KeyframeAdded(kf, pose, accepted, new_ids, new_pts))
        if self.backend is not None or self.remote is not None:
            self.events.emit(MapUpdated(revised, ids, pts, correction.update_ms))

    # ------------------------------------------------------------------ whole runs
    def run(
        self,
        frames: StereoSequence | Iterable[StereoFrame],
        progress: bool = False,
        should_stop: Callable[[], bool] | None = None,
        on_frame: Callable[[int, int], None] | None = None,
    ) -> PipelineResult:
        """Process every frame, then finish the map.

        Args:
            frames: a StereoSequence or any iterable of StereoFrame.
            progress: show a tqdm progress bar.
            should_stop: polled between frames; True stops the run (result.complete = False).
            on_frame: called with (frames done, total or -1) after every frame.

        Raises:
            NoMapError: the whole input was processed and no frame could start a map.
        The back-end process (parallel mode) is stopped at the end.
        """
        try:
            return self._run(frames, progress, should_stop, on_frame)
        finally:
            self.close()

    def _run(
        self,
        frames: StereoSequence | Iterable[StereoFrame],
        progress: bool,
        should_stop: Callable[[], bool] | None,
        on_frame: Callable[[int, int], None] | None,
    ) -> PipelineResult:
        total = len(frames) if hasattr(frames, "__len__") else -1  # type: ignore[arg-type]
        iterator: Iterable[StereoFrame] = frames
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total if total >= 0 else None, unit="frame", desc="vslam")
        t0 = time.perf_counter()
        complete = True
        decode_s = 0.0
        depth = self.config.prefetch_frames
        reader = Prefetcher(iterator, depth) if depth > 0 else None
        it = iter(reader if reader is not None else iterator)
        done = 0
        try:
            while True:
                if should_stop is not None and should_stop():
                    complete = False
                    break
                td = time.perf_counter()
                try:
                    frame = next(it)
                except StopIteration:
                    break
                decode_s += time.perf_counter() - td
                self.process(frame)
                done += 1
                if bar is not None:
                    bar.update(1)
                if on_frame is not None:
                    on_frame(done, total)
        finally:
            if reader is not None:
                reader.close()
            if bar is not None:
                bar.close()
        self._timings["decode"] = 1e3 * decode_s
        if complete and not self._kf_poses:
            need = self.config.frontend.min_init_landmarks
            raise NoMapError(
                f"none of the {len(self._frames)} frames could start a map: none had the "
                f"{need} stereo points a map needs (are the images black, over-exposed or "
                "without texture, or does the calibration not fit them?)"
            )
        return self.finish(complete=complete, started=t0)

    def finish(self, complete: bool = True, started: float | None = None) -> PipelineResult:
        """Final back-end iterations and the result (callable any time, e.g. for live sessions).

        Args:
            complete: the whole input was processed.
            started: perf_counter() time the run started (fps, the run rate, then covers
                decoding and these final iterations, and tracking_fps the time until the last
                frame's pose); by default both cover frame processing only.
        Returns:
            the result; before any frame started the map it has no rows (every frame processed
            so far is in `uninitialized_frames`).
        """
        iterations = self.config.final_iterations if complete else 0
        state = self._map_state(iterations)
        kf_poses = dict(self._kf_poses)
        kf_poses.update(state.pose_dict)
        ids, pts = state.landmark_ids, state.landmarks
        posed = [rec for rec in self._frames if rec.kf_from_cam is not None]
        n = len(posed)
        poses = np.empty((n, 4, 4))
        for i, rec in enumerate(posed):
            poses[i] = kf_poses[rec.keyframe] @ rec.kf_from_cam
        pos_of_index = {rec.index: i for i, rec in enumerate(posed)}
        # This run's keyframes (a reused map's earlier ones have no row here).
        kf_idx = np.array(sorted(k for k in kf_poses if k in pos_of_index), dtype=np.int64)
        kf_rows = np.array([pos_of_index[k] for k in kf_idx.tolist()], dtype=np.int64)
        colors = np.array([self._landmark_color.get(i, 128) for i in ids.tolist()], dtype=np.uint8)
        off = self._index_offset
        wall = time.perf_counter() - started if started is not None else self._processing_s
        tracked = self._processing_s
        if started is not None and self._last_pose_at is not None:
            tracked = self._last_pose_at - started
        processed = len(self._frames)
        timings = {k: v / max(processed, 1) for k, v in self._timings.items()}
        return PipelineResult(
            camera=self.camera,
            timestamps=np.array([r.timestamp for r in posed], dtype=np.float64),
            world_from_cam=poses,
            keyframe_indices=kf_rows,
            landmark_ids=ids,
            landmarks=pts,
            landmark_colors=colors,
            statuses=[r.status for r in posed],
            lost_frames=[r.index - off for r in posed if r.status == "lost"],
            timings_ms=timings,
            fps=processed / wall if wall > 0 else 0.0,
            complete=complete,
            tracking_fps=processed / tracked if tracked > 0 else 0.0,
            keyframe_observations={
                int(k) - off: self._kf_obs[k] for k in kf_idx.tolist() if k in self._kf_obs
            },
            frame_indices=np.array([r.index - off for r in posed], dtype=np.int64),
            uninitialized_frames=[r.index - off for r in self._frames if r.kf_from_cam is None],
            slam_map=self.mapper.map,
            stereo_calibration=self.tracker.disparity.record(),
            realtime=self.realtime.record(state, len(self.restarts)),
            config=self.config,
            keyframe_covariances={
                int(k) - off: cov
                for k, cov in zip(state.pose_ids.tolist(), state.pose_covariances, strict=True)
                if k in pos_of_index and np.isfinite(cov).all()
            },
        )

    def _map_state(self, iterations: int) -> MapState:
        """The whole map from mapping, after `iterations` extra back-end iterations; in parallel
        mode this waits for the back end to take every keyframe sent (and writes the mirror)."""
        if self.worker is not None:
            return self.worker.state(iterations if self.backend is not None else 0)
        assert self.remote is not None
        corrections, state = self.remote.state(iterations)
        for correction in corrections:
            self._apply(correction)
        self.mapper.map.set_poses(state.pose_dict)
        self.mapper.map.set_landmarks(state.landmark_ids, state.landmarks)
        return state

    def wait_ready(self, timeout_s: float = 120.0) -> bool:
        """Parallel mode: wait until the back-end process has started (about 1-3 s of imports;
        frames processed before then are mapped when it is up). True at once in sync mode."""
        return self.remote.wait_ready(timeout_s) if self.remote is not None else True

    def close(self) -> None:
        """Stop the back-end process (parallel mode; idempotent). `run` closes by itself."""
        if self.remote is not None:
            self._finalizer()

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_sequence(
    sequence: StereoSequence,
    config: PipelineConfig | None = None,
    progress: bool = False,
    subscribers: Iterable[Subscriber] = (),
) -> PipelineResult:
    """Convenience: build a Pipeline for `sequence.camera`, subscribe, run it to the end."""
    pipeline = Pipeline(sequence.camera, config)
    for callback in subscribers:
        pipeline.subscribe(callback)
    return pipeline.run(sequence, progress=progress)
