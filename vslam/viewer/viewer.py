"""`SlamViewer`: a viser scene of a live or finished run, updated without slowing tracking.

Threads: the pipeline calls `on_event` / `on_frame_image`, which only append to a list (or
replace the latest image) under a lock and return. A background publisher wakes `rate_hz`
times a second, folds everything received into a `MapModel` and pushes one batched scene
update (`server.atomic()`) describing the latest state; states in between are never sent.
Scene nodes are created once and then updated in place: a revised keyframe moves its existing
frustum (position / wxyz), the point cloud and polylines get new arrays.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
import viser
from numpy.typing import NDArray

from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.pipeline.events import Event, KeyframeAdded
from vslam.types import FloatArray
from vslam.viewer.config import COLOR_MODES, ViewerConfig
from vslam.viewer.model import MapModel, RunStatus
from vslam.viewer.points import (
    CURRENT_RGB,
    GROUND_TRUTH_RGB,
    LOST_RGB,
    TRAJECTORY_RGB,
    age_color,
    height_colors,
    intensity_colors,
    voxel_downsample,
)
from vslam.viewer.viser_adapter import (
    chase_view,
    frustum_fov_aspect,
    overview_view,
    polyline_segments,
    server_url,
    start_server,
    stop_server,
    thumbnail_rgb,
    viser_pose,
)

log = logging.getLogger(__name__)


KEYFRAMES_NODE = "/keyframes"
TRAJECTORY_NODE = "/trajectory"
GROUND_TRUTH_NODE = "/ground_truth"
CURRENT_NODE = "/current_camera"
POINTS_NODE = "/landmarks"
DEFAULT_SCALE_M = 0.15


def keyframe_node_name(index: int) -> str:
    """Scene-node name of keyframe `index`'s frustum."""
    return f"{KEYFRAMES_NODE}/kf_{index:06d}"


@dataclass(frozen=True)
class ViewerStats:
    """What the viewer received and sent.

    Attributes:
        events: pipeline events received. images: left images received.
        publishes: scene updates pushed (each carries the latest state only).
        frustums: keyframe frustums in the scene. points_shown: points sent to the browser.
        landmarks: landmarks in the model (before the cap). voxel_size: metres used to
            downsample the cloud (0 = not downsampled).
        last_publish_ms: duration of the latest push. max_on_event_us: slowest `on_event` /
            `on_frame_image` call, microseconds. clients: browsers connected now.
    """

    events: int
    images: int
    publishes: int
    frustums: int
    points_shown: int
    landmarks: int
    voxel_size: float
    last_publish_ms: float
    max_on_event_us: float
    clients: int


class SlamViewer:
    """Browser viewer of a SLAM run (viser).

    Args:
        config: server and drawing settings (binds 127.0.0.1:8080 by default).
        camera: calibration of the run: frustum shape, default sizes (from the baseline) and
            landmark grey levels. None: a 60 degree 4:3 frustum, no grey levels.
        start: start the background publisher (False: call `sync()` yourself).

    Typical live use::

        viewer = SlamViewer(ViewerConfig(port=0), camera=seq.camera)
        pipeline.subscribe(viewer.on_event)
        for frame in tap_images(seq, viewer):  # passes each left image to the viewer
            pipeline.process(frame)
        viewer.show_result(pipeline.finish())  # final poses move the existing nodes
        print(viewer.url)
    """

    def __init__(
        self,
        config: ViewerConfig | None = None,
        camera: StereoCamera | PinholeCamera | None = None,
        start: bool = True,
    ) -> None:
        self.config = config or ViewerConfig()
        cfg = self.config
        intrinsics = camera.left if isinstance(camera, StereoCamera) else camera
        self._model = MapModel(intrinsics)
        self._fov, self._aspect = frustum_fov_aspect(camera)
        self._scale: float | None = cfg.frustum_scale
        if self._scale is None and isinstance(camera, StereoCamera):
            self._scale = 1.5 * camera.baseline
        # Inputs from the pipeline thread (guarded by _inbox_lock).
        self._inbox_lock = threading.Lock()
        # Events (with the left image of a new keyframe) and model operations, in arrival order.
        self._inbox: list[tuple[Event, NDArray[np.uint8] | None] | Callable[[MapModel], None]] = []
        self._image: tuple[int, NDArray[np.uint8]] | None = None
        self._image_seq = 0
        self._events = 0
        self._images = 0
        self._max_call_s = 0.0
        # Scene state (guarded by _publish_lock).
        self._publish_lock = threading.RLock()
        self._kf_handles: dict[int, viser.CameraFrustumHandle] = {}
        self._traj: viser.LineSegmentsHandle | None = None
        self._gt: viser.LineSegmentsHandle | None = None
        self._current: viser.CameraFrustumHandle | None = None
        self._points: viser.PointCloudHandle | None = None
        self._seen: dict[str, object] = {}
        self._shown_image_seq = 0
        self._points_shown = 0
        self._voxel = 0.0
        self._last_points_t = 0.0
        self._publishes = 0
        self._last_publish_ms = 0.0
        self._up_set = False
        self._overview_radius = 0.0
        self._follow = cfg.follow_camera
        self._color_by = cfg.color_by
        self._closed = False

        self.server = start_server(cfg.host, cfg.port, cfg.label)
        self._keyframes_root = self.server.scene.add_frame(
            KEYFRAMES_NODE, show_axes=False, visible=cfg.show_frustums
        )
        self._build_gui()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if start:
            self._thread = threading.Thread(target=self._run, name="vslam-viewer", daemon=True)
            self._thread.start()
        log.info("viewer at %s", self.url)

    # ------------------------------------------------------------------ public API
    @property
    def url(self) -> str:
        """http://host:port/ to open in a browser."""
        return server_url(self.server)

    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        """The port actually bound (differs from the configured one for port 0 or a busy port)."""
        return self.server.get_port()

    @property
    def num_clients(self) -> int:
        """Browsers connected now."""
        return len(self.server.get_clients())

    def on_event(self, event: Event) -> None:
        """Pipeline subscriber: record the event and return at once (never blocks on viser)."""
        t0 = time.perf_counter()
        if self._closed:
            return
        with self._inbox_lock:
            image = None
            if isinstance(event, KeyframeAdded) and self._image is not None:
                if self._image[0] == event.index:
                    image = self._image[1]
            self._inbox.append((event, image))
            self._events += 1
            self._max_call_s = max(self._max_call_s, time.perf_counter() - t0)

    def on_frame_image(self, index: int, left: NDArray[np.uint8]) -> None:
        """Latest left image (H, W) uint8 of frame `index` (only the newest one is kept)."""
        t0 = time.perf_counter()
        with self._inbox_lock:
            self._image = (int(index), left)
            self._image_seq += 1
            self._images += 1
            self._max_call_s = max(self._max_call_s, time.perf_counter() - t0)

    def attach(self, pipeline: Any) -> Callable[[], None]:
        """Subscribe to a `Pipeline`'s events; returns the unsubscribe function."""
        return pipeline.subscribe(self.on_event)

    def set_ground_truth(self, world_from_cam: np.ndarray | None) -> None:
        """Ground truth (N, 4, 4) world_from_cam per frame index, drawn in another colour.

        It is anchored to the estimate at the first frame and drawn up to the latest frame.
        """
        gt = None if world_from_cam is None else np.array(world_from_cam, dtype=np.float64)
        self._queue_op(lambda model: model.set_ground_truth(gt))

    def show_result(self, result: Any, groundtruth: np.ndarray | None = None) -> None:
        """Show a `PipelineResult` (e.g. after `finish()`: the final optimised poses).

        Keyframes already in the scene are moved, not re-created.

        Args:
            result: PipelineResult (world_from_cam (N, 4, 4), keyframe_indices (K,) rows,
                landmarks (L, 3), landmark_colors (L,), landmark_ids, fps, lost_frames).
            groundtruth: optional (N, 4, 4) ground truth per frame index.
        """
        poses = np.array(result.world_from_cam, dtype=np.float64)
        rows = np.asarray(result.keyframe_indices, dtype=np.int64)
        pts = np.array(result.landmarks, dtype=np.float64)
        grey = np.array(result.landmark_colors, dtype=np.uint8)
        ids = np.array(result.landmark_ids, dtype=np.int64)
        statuses = list(result.statuses)
        fps, lost = float(result.fps), len(result.lost_frames)

        def load(model: MapModel) -> None:
            # Rows are frame positions in the run; map them to the frame indices seen live.
            live = model.frame_indices()
            idx = live if len(live) == len(poses) else np.arange(len(poses), dtype=np.int64)
            model.load_run(
                idx,
                poses,
                idx[rows],
                pts,
                grey,
                ids,
                fps=fps,
                status=statuses[-1] if statuses else None,
                lost=lost,
            )
            if groundtruth is not None:
                model.set_ground_truth(groundtruth)

        self._queue_op(load)

    def load_run(
        self,
        frame_indices: np.ndarray,
        world_from_cam: np.ndarray,
        keyframe_indices: np.ndarray,
        landmarks: np.ndarray,
        landmark_grey: np.ndarray | None = None,
        groundtruth: np.ndarray | None = None,
        image: tuple[int, NDArray[np.uint8]] | None = None,
        fps: float | None = None,
        lost: int | None = None,
    ) -> None:
        """Show a finished run from arrays (see `MapModel.load_run`); used by `replay_viewer`.

        Args:
            frame_indices: (N,) frame indices. world_from_cam: (N, 4, 4).
            keyframe_indices: (K,) frame indices of keyframes. landmarks: (L, 3) metres.
            landmark_grey: (L,) uint8. groundtruth: (M, 4, 4) per frame index.
            image: (frame index, (H, W) uint8 left image) shown on the current camera.
            fps, lost: panel values.
        """
        args = [np.array(a) for a in (frame_indices, world_from_cam, keyframe_indices, landmarks)]
        grey = None if landmark_grey is None else np.array(landmark_grey, dtype=np.uint8)
        gt = None if groundtruth is None else np.array(groundtruth, dtype=np.float64)

        def load(model: MapModel) -> None:
            model.load_run(*args, landmark_grey=grey, fps=fps, status="finished", lost=lost)
            model.set_ground_truth(gt)

        self._queue_op(load)
        if image is not None:
            self.on_frame_image(*image)

    def sync(self) -> None:
        """Fold everything received and push it to the scene now (blocking)."""
        self._publish(force=True)

    def stats(self) -> ViewerStats:
        with self._inbox_lock:
            events, images, max_us = self._events, self._images, 1e6 * self._max_call_s
        with self._publish_lock:
            return ViewerStats(
                events=events,
                images=images,
                publishes=self._publishes,
                frustums=len(self._kf_handles),
                points_shown=self._points_shown,
                landmarks=self._model.num_landmarks,
                voxel_size=self._voxel,
                last_publish_ms=self._last_publish_ms,
                max_on_event_us=max_us,
                clients=self.num_clients,
            )

    def landmarks(self) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.uint8]]:
        """(ids (L,), positions (L, 3) metres, grey (L,) uint8) of the landmarks last pushed
        (before the point cap)."""
        with self._publish_lock:
            ids, pts, grey = self._model.landmark_table()
            return ids.copy(), pts.copy(), grey.copy()

    def status(self) -> RunStatus:
        """Panel counters of the state last pushed."""
        with self._publish_lock:
            return self._model.status()

    @property
    def keyframe_handles(self) -> Mapping[int, viser.CameraFrustumHandle]:
        """Read-only {frame index: frustum handle} of the keyframes in the scene."""
        with self._publish_lock:
            return MappingProxyType(dict(self._kf_handles))

    @property
    def points_handle(self) -> viser.PointCloudHandle | None:
        return self._points

    @property
    def trajectory_handle(self) -> viser.LineSegmentsHandle | None:
        return self._traj

    @property
    def ground_truth_handle(self) -> viser.LineSegmentsHandle | None:
        return self._gt

    @property
    def current_camera_handle(self) -> viser.CameraFrustumHandle | None:
        return self._current

    @property
    def follow_camera(self) -> bool:
        """Browser cameras follow the current camera (the panel's toggle)."""
        return self._follow

    @follow_camera.setter
    def follow_camera(self, enabled: bool) -> None:
        with self._publish_lock:
            self._follow = bool(enabled)
            self._follow_checkbox.value = bool(enabled)
            self._update_follow()

    def wait(self, timeout: float | None = None) -> None:
        """Block until Ctrl+C (or `timeout` seconds), keeping the viewer served."""
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while not self._closed and (deadline is None or time.monotonic() < deadline):
                time.sleep(0.2)
        except KeyboardInterrupt:
            log.info("viewer interrupted")

    def close(self) -> None:
        """Stop the publisher and the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        stop_server(self.server)

    def __enter__(self) -> SlamViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ publisher
    def _queue_op(self, op: Callable[[MapModel], None]) -> None:
        with self._inbox_lock:
            self._inbox.append(op)

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        while not self._stop.wait(period):
            try:
                self._publish(force=False)
            except Exception:  # keep serving; a drawing bug must not kill the viewer
                log.exception("viewer update failed")

    def _drain(self) -> tuple[bool, tuple[int, NDArray[np.uint8]] | None, int]:
        """Fold the inbox into the model; (anything folded, latest image, its sequence no.)."""
        with self._inbox_lock:
            items, self._inbox = self._inbox, []
            image, image_seq = self._image, self._image_seq
        for item in items:
            if isinstance(item, tuple):
                self._model.apply(*item)
            else:
                item(self._model)
        return bool(items), image, image_seq

    def _changed(self, key: str, version: object) -> bool:
        if self._seen.get(key) == version:
            return False
        self._seen[key] = version
        return True

    def _publish(self, force: bool) -> None:
        with self._publish_lock:
            if self._closed:
                return
            t0 = time.perf_counter()
            folded, image, image_seq = self._drain()
            idle = not folded and image_seq == self._shown_image_seq and not self._points_stale()
            if idle and not force:
                return
            m = self._model
            with self.server.atomic():
                self._ensure_scale()
                self._update_up_and_overview()
                self._update_keyframes()
                self._update_trajectory()
                self._update_ground_truth()
                self._update_current(image, image_seq)
                self._update_points(force)
                self._update_panel(m.status())
                self._update_follow()
            self.server.flush()
            self._publishes += 1
            self._last_publish_ms = 1e3 * (time.perf_counter() - t0)

    def _ensure_scale(self) -> None:
        if self._scale is not None:
            return
        kfs = self._model.keyframe_indices
        if len(kfs) < 3:
            return  # decided once enough keyframes exist; DEFAULT_SCALE_M until then
        centres = np.array([self._model.keyframe_pose(k)[:3, 3] for k in kfs])
        spacing = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
        self._scale = float(np.clip(0.5 * spacing, 0.02, 5.0))
        for handle in self._kf_handles.values():  # drawn at DEFAULT_SCALE_M so far
            handle.scale = self._scale
        if self._current is not None:
            self._current.scale = 1.6 * self._scale

    @property
    def _frustum_scale(self) -> float:
        return self._scale if self._scale is not None else DEFAULT_SCALE_M

    def _update_up_and_overview(self) -> None:
        m = self._model
        if m.num_frames == 0:
            return
        if not self._up_set:
            self.server.scene.set_up_direction(tuple(m.up.tolist()))
            self.server.initial_camera.up = tuple(m.up.tolist())
            self._up_set = True
        if not self._changed("overview", m.frames_version):
            return
        poses = m.frame_poses()
        centres = poses[:, :3, 3]
        radius = float(np.linalg.norm(centres - centres.mean(axis=0), axis=1).max())
        if radius > 1.5 * self._overview_radius or self._overview_radius == 0.0:
            # Browsers that connect from now on start with the whole run in view.
            eye, target = overview_view(centres, poses[:, :3, 2], m.up, 8 * self._frustum_scale)
            self.server.initial_camera.position = tuple(eye.tolist())
            self.server.initial_camera.look_at = tuple(target.tolist())
            self._overview_radius = max(radius, 1e-3)

    def _update_keyframes(self) -> None:
        m = self._model
        for index in m.take_removed_keyframes():
            handle = self._kf_handles.pop(index, None)
            if handle is not None:
                handle.remove()
        for index in m.take_dirty_keyframes():
            wxyz, position = viser_pose(m.keyframe_pose(index))
            handle = self._kf_handles.get(index)
            if handle is None:
                self._kf_handles[index] = self.server.scene.add_camera_frustum(
                    keyframe_node_name(index),
                    fov=self._fov,
                    aspect=self._aspect,
                    scale=self._frustum_scale,
                    thickness=1.5,
                    thickness_units="screen",
                    color=age_color(m.keyframe_age(index), self._age_span()),
                    wxyz=wxyz,
                    position=position,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            else:  # a revised pose moves the existing node
                handle.wxyz = wxyz
                handle.position = position
        if self._changed("kf_colors", m.keyframes_version):
            # Colours run from new to old over min(age_span, K - 1) keyframes, so once there are
            # more than age_span keyframes only the newest age_span + 2 change colour.
            order = m.keyframe_indices
            span = self._age_span()
            recolor = order if len(order) <= span + 2 else order[-(span + 2) :]
            for index in recolor:
                handle = self._kf_handles.get(index)
                if handle is not None:
                    handle.color = age_color(m.keyframe_age(index), span)

    def _age_span(self) -> int:
        return max(1, min(self.config.age_span, len(self._model.keyframe_indices) - 1))

    def _update_trajectory(self) -> None:
        m = self._model
        if m.num_frames < 2 or not self._changed("trajectory", m.frames_version):
            return
        segments = polyline_segments(m.frame_poses()[:, :3, 3], self.config.max_trajectory_points)
        if self._traj is None:
            self._traj = self.server.scene.add_line_segments(
                TRAJECTORY_NODE,
                segments,
                colors=TRAJECTORY_RGB,
                thickness=4.0,
                thickness_units="screen",
            )
        else:
            self._traj.points = segments

    def _update_ground_truth(self) -> None:
        m = self._model
        key = m.ground_truth_version * 1_000_003 + m.num_frames
        if not self._changed("ground_truth", key):
            return
        positions = m.ground_truth_positions()
        if positions is None or len(positions) < 2:
            if self._gt is not None:
                self._gt.visible = False
            return
        segments = polyline_segments(positions, self.config.max_trajectory_points)
        if self._gt is None:
            self._gt = self.server.scene.add_line_segments(
                GROUND_TRUTH_NODE,
                segments,
                colors=GROUND_TRUTH_RGB,
                thickness=1.5,
                thickness_units="screen",
                visible=self._gt_checkbox.value,
            )
        else:
            self._gt.points = segments
            self._gt.visible = self._gt_checkbox.value

    def _update_current(self, image: tuple[int, NDArray[np.uint8]] | None, seq: int) -> None:
        pose = self._model.current_pose()
        lost = self._model.status().status == "lost"
        if pose is not None:
            wxyz, position = viser_pose(pose)
            color = LOST_RGB if lost else CURRENT_RGB
            if self._current is None:
                self._current = self.server.scene.add_camera_frustum(
                    CURRENT_NODE,
                    fov=self._fov,
                    aspect=self._aspect,
                    scale=1.6 * self._frustum_scale,
                    thickness=3.5,
                    thickness_units="screen",
                    color=color,
                    wxyz=wxyz,
                    position=position,
                    jpeg_quality=80,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            else:
                self._current.wxyz = wxyz
                self._current.position = position
                self._current.color = color
        if image is None or seq == self._shown_image_seq or self._current is None:
            return
        self._shown_image_seq = seq
        if self.config.thumbnail_width == 0:
            return
        thumb = thumbnail_rgb(image[1], self.config.thumbnail_width)
        self._current.image = thumb
        if self._image_widget is not None:
            self._image_widget.image = thumb
            self._image_widget.label = f"frame {image[0]}"

    def _points_key(self) -> str:
        return f"{self._model.landmarks_version}/{self._color_by}"

    def _points_stale(self) -> bool:
        return self._seen.get("points") != self._points_key()

    def _update_points(self, force: bool) -> None:
        m = self._model
        key = self._points_key()
        if self._seen.get("points") == key:
            return
        now = time.monotonic()
        if not force and now - self._last_points_t < 1.0 / self.config.points_rate_hz:
            return  # a big cloud is re-sent at most points_rate_hz times a second
        self._seen["points"] = key
        self._last_points_t = now
        pts, grey = m.landmarks()
        pts, grey_f, self._voxel = voxel_downsample(pts, grey, self.config.max_points)
        if self._color_by == "intensity":
            colors = intensity_colors(grey_f)
        else:
            colors = height_colors(pts, m.up)
        self._points_shown = len(pts)
        if not len(pts):
            if self._points is not None:
                self._points.visible = False
            return
        points32 = pts.astype(np.float32)
        if self._points is None:
            self._points = self.server.scene.add_point_cloud(
                POINTS_NODE,
                points32,
                colors,
                point_size=self.config.point_size or self._frustum_scale / 10.0,
                point_shape="circle",
                precision="float32",
                point_shading="flat",
                visible=self._points_checkbox.value,
            )
        else:
            self._points.points = points32
            self._points.colors = colors
            self._points.visible = self._points_checkbox.value

    def _update_panel(self, s: RunStatus) -> None:
        self._g_frame.value = max(s.frame, 0)
        self._g_fps.value = round(s.fps, 1)
        self._g_keyframes.value = s.keyframes
        self._g_landmarks.value = s.landmarks
        self._g_points.value = self._points_shown
        lost = f", lost {s.lost}" if s.lost else ""
        self._g_status.value = f"{s.status}{lost}"

    def _update_follow(self) -> None:
        pose = self._model.current_pose()
        if not self._follow or pose is None:
            return
        eye, target = chase_view(pose, self._model.up, 10 * self._frustum_scale)
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.position = eye
                client.camera.look_at = target

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        cfg = self.config
        with gui.add_folder("Run"):
            self._g_frame = gui.add_number("Frame", 0, disabled=True)
            self._g_fps = gui.add_number("FPS", 0.0, step=0.1, disabled=True)
            self._g_keyframes = gui.add_number("Keyframes", 0, disabled=True)
            self._g_landmarks = gui.add_number("Landmarks", 0, disabled=True)
            self._g_points = gui.add_number(
                "Points shown", 0, disabled=True, hint=f"capped at {cfg.max_points}"
            )
            self._g_status = gui.add_text("Tracking", "waiting", disabled=True)
        with gui.add_folder("Show"):
            self._points_checkbox = gui.add_checkbox("Points", cfg.show_points)
            self._frustums_checkbox = gui.add_checkbox("Keyframes", cfg.show_frustums)
            self._gt_checkbox = gui.add_checkbox("Ground truth", cfg.show_ground_truth)
            self._follow_checkbox = gui.add_checkbox("Follow camera", cfg.follow_camera)
            self._color_dropdown = gui.add_dropdown(
                "Colour points by", COLOR_MODES, initial_value=cfg.color_by
            )
            reset = gui.add_button("Reset view")
        self._image_widget = None
        if cfg.thumbnail_width > 0:
            with gui.add_folder("Current left image"):
                blank = np.full((cfg.thumbnail_width * 3 // 4, cfg.thumbnail_width, 3), 235)
                self._image_widget = gui.add_image(blank.astype(np.uint8), label="waiting")

        @self._points_checkbox.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                if self._points is not None:
                    self._points.visible = self._points_checkbox.value

        @self._frustums_checkbox.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                self._keyframes_root.visible = self._frustums_checkbox.value

        @self._gt_checkbox.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                if self._gt is not None:
                    self._gt.visible = self._gt_checkbox.value

        @self._follow_checkbox.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                self._follow = self._follow_checkbox.value
                self._update_follow()

        @self._color_dropdown.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                self._color_by = self._color_dropdown.value
                self._update_points(force=True)

        @reset.on_click
        def _(event: viser.GuiEvent) -> None:
            with self._publish_lock:
                if event.client is None or self._model.num_frames == 0:
                    return
                poses = self._model.frame_poses()
                eye, target = overview_view(
                    poses[:, :3, 3], poses[:, :3, 2], self._model.up, 8 * self._frustum_scale
                )
                with event.client.atomic():
                    event.client.camera.position = eye
                    event.client.camera.look_at = target
