"""`SlamViewer`: a viser scene of a live or finished run, updated without slowing tracking.

Threads: the pipeline calls `on_event` / `on_frame_image`, which only append to a list (or
keep the image by frame index) under a lock and return. A background publisher wakes `rate_hz`
times a second, folds everything received into a `MapModel` and pushes one batched scene
update (`server.atomic()`) describing the latest state; states in between are never sent.
What is drawn and how is `vslam.viewer.scene.SceneDrawer`; this module holds the threads, the
public API and the panel.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
import viser
from numpy.typing import NDArray

from vslam.frontend.mover_tracks import MovingObject
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.pipeline.events import Event, FrameTracked, KeyframeAdded
from vslam.types import FloatArray
from vslam.viewer.config import COLOR_MODES, ViewerConfig
from vslam.viewer.errors import KeyframeErrors
from vslam.viewer.model import MapModel, RunStatus
from vslam.viewer.scene import SceneDrawer
from vslam.viewer.viser_adapter import (
    frustum_fov_aspect,
    overview_view,
    server_url,
    start_server,
    stop_server,
)

log = logging.getLogger(__name__)

__all__ = ["SlamViewer", "ViewerStats"]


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


def cfg_thumb(config: ViewerConfig) -> bool:
    """The current image is shown (a thumbnail width is set)."""
    return config.thumbnail_width > 0


#: What the colours mean (vslam.viewer.points; the report's pictures use the same names).
LEGEND = (
    "**Legend** &nbsp;orange: estimate &middot; green, wider: ground truth &middot; "
    "cyan: loop closures &middot; purple: relocalised &middot; keyframes: by age, or by "
    "error (green to red) with ground truth &middot; blue: 3-sigma position ellipsoids, "
    "magnified (Uncertainty)"
)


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
        fov, aspect = frustum_fov_aspect(camera)
        scale: float | None = cfg.frustum_scale
        if scale is None and isinstance(camera, StereoCamera):
            scale = 1.5 * camera.baseline
        # Inputs from the pipeline thread (guarded by _inbox_lock).
        self._inbox_lock = threading.Lock()
        # Events (with the left image of a new keyframe) and model operations, in arrival order.
        self._inbox: list[tuple[Event, NDArray[np.uint8] | None] | Callable[[MapModel], None]] = []
        # The newest left images by frame index: {index: (arrival number, (H, W) uint8)}.
        self._images: OrderedDict[int, tuple[int, NDArray[np.uint8]]] = OrderedDict()
        self._image_seq = 0
        self._tracked: int | None = None  # frame index of the latest FrameTracked
        self._events = 0
        self._images_received = 0
        self._max_call_s = 0.0
        # Scene state (guarded by _publish_lock).
        self._publish_lock = threading.RLock()
        self._publishes = 0
        self._last_publish_ms = 0.0
        self._closed = False

        self.server = start_server(cfg.host, cfg.port, cfg.label)
        self._scene = SceneDrawer(self.server, cfg, self._model, fov, aspect, scale)
        #: A replay's time slider (`vslam.viewer.timeline.ReplayTimeline`), or None.
        self.timeline: Any = None
        #: The keyframes' ellipsoids (`vslam.viewer.uncertainty.UncertaintyView`), or None.
        self.uncertainty: Any = None
        self._errors = KeyframeErrors()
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
            if isinstance(event, FrameTracked):
                self._tracked = event.index
            elif isinstance(event, KeyframeAdded):
                kept = self._images.get(event.index)
                image = None if kept is None else kept[1]
            self._inbox.append((event, image))
            self._events += 1
            self._max_call_s = max(self._max_call_s, time.perf_counter() - t0)

    def on_frame_image(self, index: int, left: NDArray[np.uint8]) -> None:
        """Left image (H, W) uint8 of frame `index`, handed over when the frame is read.

        The newest `config.image_buffer` images are kept by frame index (a reference each):
        a source that decodes ahead of tracking hands images over before the frame's events,
        and a keyframe's grey levels must come from its own image.
        """
        t0 = time.perf_counter()
        with self._inbox_lock:
            self._image_seq += 1
            self._images[int(index)] = (self._image_seq, left)
            self._images.move_to_end(int(index))
            while len(self._images) > self.config.image_buffer:
                self._images.popitem(last=False)
            self._images_received += 1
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
            events, images, max_us = self._events, self._images_received, 1e6 * self._max_call_s
        with self._publish_lock:
            return ViewerStats(
                events=events,
                images=images,
                publishes=self._publishes,
                frustums=len(self._scene.kf_handles),
                points_shown=self._scene.points_shown,
                landmarks=self._model.num_landmarks,
                voxel_size=self._scene.voxel,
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
            return MappingProxyType(dict(self._scene.kf_handles))

    @property
    def points_handle(self) -> viser.PointCloudHandle | None:
        return self._scene.points

    @property
    def trajectory_handle(self) -> viser.LineSegmentsHandle | None:
        return self._scene.traj

    @property
    def ground_truth_handle(self) -> viser.LineSegmentsHandle | None:
        return self._scene.gt

    @property
    def current_camera_handle(self) -> viser.CameraFrustumHandle | None:
        return self._scene.current

    @property
    def loop_edges_handle(self) -> viser.LineSegmentsHandle | None:
        """The loop edges' line segments ((E, 2, 3): query keyframe centre, match centre)."""
        return self._scene.loops

    @property
    def relocalization_handle(self) -> viser.PointCloudHandle | None:
        """The points marking the relocalised frames."""
        return self._scene.relocs

    @property
    def relocalization_labels(self) -> Mapping[int, viser.LabelHandle]:
        """Read-only {frame index: label} of the relocalised frames."""
        with self._publish_lock:
            return MappingProxyType(dict(self._scene.reloc_labels))

    def add_marks(
        self,
        loops: Sequence[tuple[int, int]] = (),
        relocalized: Sequence[tuple[int, int]] = (),
    ) -> None:
        """Draw loop edges and relocalisation marks of a finished run (e.g. from summary.json).

        Args:
            loops: (query keyframe, match keyframe) frame-index pairs.
            relocalized: (frame index, keyframe it was localised against) pairs; each is drawn
                at that frame's pose, so the frame must be shown.
        """
        pairs = [(int(q), int(m)) for q, m in loops]
        relocs = [(int(i), int(m)) for i, m in relocalized]

        def mark(model: MapModel) -> None:
            for query, match in pairs:
                model.marks.add_loop(query, match)
            for index, match in relocs:
                model.marks.add_relocalization(index, match, np.full((4, 4), np.nan))

        self._queue_op(mark)

    @property
    def moving_object_boxes(self) -> Mapping[int, viser.BoxHandle]:
        """Read-only {object id: box} of the moving objects in the scene."""
        with self._publish_lock:
            return MappingProxyType(dict(self._scene.movers.boxes))

    @property
    def moving_object_labels(self) -> Mapping[int, viser.LabelHandle]:
        """Read-only {object id: label (id and speed)} of the moving objects in the scene."""
        with self._publish_lock:
            return MappingProxyType(dict(self._scene.movers.labels))

    @property
    def moving_points_handle(self) -> viser.PointCloudHandle | None:
        """The points of the moving objects (coloured by object id)."""
        return self._scene.movers.points

    def show_moving_objects(self, objects: Sequence[MovingObject]) -> None:
        """Show these moving objects (e.g. every track of a finished run as last seen) in place
        of those shown, until other objects are shown."""
        chosen = tuple(objects)
        self._queue_op(lambda model: model.set_moving_objects(chosen))

    @property
    def follow_camera(self) -> bool:
        """Browser cameras follow the current camera (the panel's toggle)."""
        return self._scene.follow

    @follow_camera.setter
    def follow_camera(self, enabled: bool) -> None:
        with self._publish_lock:
            self._scene.follow = bool(enabled)
            self._follow_checkbox.value = bool(enabled)
            self._scene.update_follow()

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

    def _current_image(self) -> tuple[tuple[int, NDArray[np.uint8]] | None, int]:
        """((frame index, left image) to show, its arrival number); caller holds _inbox_lock.

        The image of the latest tracked frame, else (a replay has images and no events, and
        a frame's image may be gone or not yet come) the newest one received.
        """
        if not self._images:
            return None, 0
        index = self._tracked
        if index is None or index not in self._images:
            index = next(reversed(self._images))
        seq, left = self._images[index]
        return (index, left), seq

    def _drain(self) -> tuple[bool, tuple[int, NDArray[np.uint8]] | None, int]:
        """Fold the inbox into the model; (anything folded, image to show, its arrival no.)."""
        with self._inbox_lock:
            items, self._inbox = self._inbox, []
            image, image_seq = self._current_image()
        for item in items:
            if isinstance(item, tuple):
                self._model.apply(*item)
            else:
                item(self._model)
        return bool(items), image, image_seq

    def _publish(self, force: bool) -> None:
        with self._publish_lock:
            if self._closed:
                return
            t0 = time.perf_counter()
            folded, image, image_seq = self._drain()
            scene = self._scene
            idle = not folded and image_seq == scene.shown_image_seq and not scene.points_stale()
            if idle and not force:
                return
            m = self._model
            with self.server.atomic():
                if image is not None and scene.image_widget is None and cfg_thumb(self.config):
                    self._add_image_widget()  # only once there is an image: no blank gap
                scene.draw(image, image_seq, force)
                self._errors.update(m)
                for index, color in self._errors.colors().items():
                    handle = scene.kf_handles.get(index)
                    if handle is not None and tuple(handle.color) != color:
                        handle.color = color
                self._update_panel(m.status())
                scene.update_follow()
            self.server.flush()
            self._publishes += 1
            self._last_publish_ms = 1e3 * (time.perf_counter() - t0)

    def _update_panel(self, s: RunStatus) -> None:
        self._g_frame.value = max(s.frame, 0)
        self._g_fps.value = round(s.fps, 1)
        self._g_keyframes.value = s.keyframes
        self._g_landmarks.value = s.landmarks
        self._g_loops.value = s.loops
        self._g_movers.value = s.moving_objects
        self._g_points.value = self._scene.points_shown
        lost = f", lost {s.lost}" if s.lost else ""
        relocs = f", relocalised {s.relocalizations}" if s.relocalizations else ""
        self._g_status.value = f"{s.status}{lost}{relocs}"
        self._g_ate.value = self._errors.text()

    def _add_image_widget(self) -> None:
        width = self.config.thumbnail_width
        with self.server.gui.add_folder("Current left image"):
            blank = np.full((width * 3 // 4, width, 3), 235, np.uint8)
            self._scene.image_widget = self.server.gui.add_image(blank, label="waiting")

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        cfg = self.config
        with gui.add_folder("Run"):
            self._g_frame = gui.add_number("Frame", 0, disabled=True)
            self._g_fps = gui.add_number("FPS", 0.0, step=0.1, disabled=True)
            self._g_keyframes = gui.add_number("Keyframes", 0, disabled=True)
            self._g_landmarks = gui.add_number("Landmarks", 0, disabled=True)
            self._g_loops = gui.add_number("Loops", 0, disabled=True)
            self._g_movers = gui.add_number(
                "Moving objects", 0, disabled=True, hint="in the latest frame"
            )
            self._g_points = gui.add_number(
                "Points shown", 0, disabled=True, hint=f"capped at {cfg.max_points}"
            )
            self._g_status = gui.add_text("Tracking", "waiting", disabled=True)
            self._g_ate = gui.add_text(
                "ATE", "no ground truth", disabled=True, hint="keyframes: green 0 to red 3x RMSE"
            )
        with gui.add_folder("Show"):
            self._points_checkbox = gui.add_checkbox("Points", cfg.show_points)
            self._frustums_checkbox = gui.add_checkbox("Keyframes", cfg.show_frustums)
            self._gt_checkbox = gui.add_checkbox("Ground truth", cfg.show_ground_truth)
            self._follow_checkbox = gui.add_checkbox("Follow camera", cfg.follow_camera)
            self._color_dropdown = gui.add_dropdown(
                "Colour points by", COLOR_MODES, initial_value=cfg.color_by
            )
            reset = gui.add_button("Reset view")
            gui.add_markdown(LEGEND)
        scene = self._scene

        @self._points_checkbox.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                scene.show_points = self._points_checkbox.value
                if scene.points is not None:
                    scene.points.visible = scene.show_points

        @self._frustums_checkbox.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                scene.keyframes_root.visible = self._frustums_checkbox.value

        @self._gt_checkbox.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                scene.show_ground_truth = self._gt_checkbox.value
                if scene.gt is not None:
                    scene.gt.visible = scene.show_ground_truth

        @self._follow_checkbox.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                scene.follow = self._follow_checkbox.value
                scene.update_follow()

        @self._color_dropdown.on_update
        def _(_: object) -> None:
            with self._publish_lock:
                scene.color_by = self._color_dropdown.value
                scene.update_points(force=True)

        @reset.on_click
        def _(event: viser.GuiEvent) -> None:
            with self._publish_lock:
                if event.client is None or self._model.num_frames == 0:
                    return
                poses = self._model.frame_poses()
                eye, target = overview_view(
                    poses[:, :3, 3], poses[:, :3, 2], self._model.up, 8 * scene.frustum_scale
                )
                with event.client.atomic():
                    event.client.camera.position = eye
                    event.client.camera.look_at = target
