"""Draws a `MapModel` into a viser scene: keyframe frustums, trajectory, ground truth, the
current camera with its image, the landmark cloud, loop edges, relocalisation marks and the
moving objects (`vslam.viewer.movers`).

Scene nodes are created once and then updated in place: a revised keyframe moves its existing
frustum (position / wxyz), the point cloud and polylines get new arrays. Only what changed since
the last draw (by the model's version counters) is sent. Not thread-safe: `SlamViewer` calls it
under its publish lock.
"""

from __future__ import annotations

import time

import numpy as np
import viser
from numpy.typing import NDArray

from vslam.types import FloatArray
from vslam.viewer.config import ViewerConfig
from vslam.viewer.model import MapModel
from vslam.viewer.movers import MoverDrawer
from vslam.viewer.points import (
    CURRENT_RGB,
    GROUND_TRUTH_RGB,
    LOOP_RGB,
    LOST_RGB,
    RELOCALIZED_RGB,
    TRAJECTORY_RGB,
    Rgb,
    age_color,
    height_colors,
    intensity_colors,
    voxel_downsample,
)
from vslam.viewer.viser_adapter import (
    chase_view,
    overview_view,
    polyline_segments,
    thumbnail_rgb,
    viser_pose,
)

__all__ = ["DEFAULT_SCALE_M", "SceneDrawer", "keyframe_node_name"]

KEYFRAMES_NODE = "/keyframes"
TRAJECTORY_NODE = "/trajectory"
GROUND_TRUTH_NODE = "/ground_truth"
CURRENT_NODE = "/current_camera"
POINTS_NODE = "/landmarks"
LOOPS_NODE = "/loops"
RELOCALIZATIONS_NODE = "/relocalizations"
DEFAULT_SCALE_M = 0.15


def keyframe_node_name(index: int) -> str:
    """Scene-node name of keyframe `index`'s frustum."""
    return f"{KEYFRAMES_NODE}/kf_{index:06d}"


class SceneDrawer:
    """The scene nodes of one viewer and how the model's state is drawn into them.

    Args:
        server: the viser server to draw in.
        config: drawing settings (point cap, sizes, initial visibility and colour mode).
        model: the map state to draw.
        fov, aspect: vertical field of view (radians) and width / height of the frustums.
        scale: frustum size, metres; None to choose it from the keyframe spacing once there are
            three keyframes (DEFAULT_SCALE_M until then).

    The panel's toggles set `follow`, `color_by`, `show_points` and `show_ground_truth`;
    `image_widget`, when set, also shows the current image.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        config: ViewerConfig,
        model: MapModel,
        fov: float,
        aspect: float,
        scale: float | None,
    ) -> None:
        self.server = server
        self.config = config
        self._model = model
        self._fov, self._aspect = fov, aspect
        self._scale = scale
        self.kf_handles: dict[int, viser.CameraFrustumHandle] = {}
        self.traj: viser.LineSegmentsHandle | None = None
        self.gt: viser.LineSegmentsHandle | None = None
        self.current: viser.CameraFrustumHandle | None = None
        self.points: viser.PointCloudHandle | None = None
        self.loops: viser.LineSegmentsHandle | None = None
        self.relocs: viser.PointCloudHandle | None = None
        self.reloc_labels: dict[int, viser.LabelHandle] = {}
        self.image_widget: viser.GuiImageHandle | None = None
        self._seen: dict[str, object] = {}
        self.shown_image_seq = 0
        self.points_shown = 0
        self.voxel = 0.0
        self._last_points_t = 0.0
        self._up_set = False
        self._overview_radius = 0.0
        self.follow = config.follow_camera
        self.color_by = config.color_by
        self.show_points = config.show_points
        self.show_ground_truth = config.show_ground_truth
        self.keyframes_root = server.scene.add_frame(
            KEYFRAMES_NODE, show_axes=False, visible=config.show_frustums
        )
        self.movers = MoverDrawer(server, model, 2 * self._point_size())

    def draw(
        self, image: tuple[int, NDArray[np.uint8]] | None, image_seq: int, force: bool
    ) -> None:
        """Bring every node up to date with the model (the caller batches it in `atomic()`).

        Args:
            image: (frame index, (H, W) uint8 left image) latest received, or None.
            image_seq: its sequence number (an image already shown is not re-sent).
            force: re-send the point cloud now even if it was sent less than
                1 / points_rate_hz seconds ago.
        """
        self._ensure_scale()
        self._update_up_and_overview()
        self._update_keyframes()
        self._update_trajectory()
        self._update_ground_truth()
        self._update_loops()
        self._update_relocalizations()
        self.movers.point_size = 2 * self._point_size()  # for the cloud when first drawn
        self.movers.draw(self._model.up)
        self._update_current(image, image_seq)
        self.update_points(force)

    def _changed(self, key: str, version: object) -> bool:
        if self._seen.get(key) == version:
            return False
        self._seen[key] = version
        return True

    def _ensure_scale(self) -> None:
        if self._scale is not None:
            return
        kfs = self._model.keyframe_indices
        if len(kfs) < 3:
            return  # decided once enough keyframes exist; DEFAULT_SCALE_M until then
        centres = np.array([self._model.keyframe_pose(k)[:3, 3] for k in kfs])
        spacing = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
        self._scale = float(np.clip(0.5 * spacing, 0.02, 5.0))
        for handle in self.kf_handles.values():  # drawn at DEFAULT_SCALE_M so far
            handle.scale = self._scale
        if self.current is not None:
            self.current.scale = 1.6 * self._scale

    def _point_size(self) -> float:
        """Landmark point size, metres."""
        return self.config.point_size or self.frustum_scale / 10.0

    @property
    def frustum_scale(self) -> float:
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
            eye, target = overview_view(centres, poses[:, :3, 2], m.up, 8 * self.frustum_scale)
            self.server.initial_camera.position = tuple(eye.tolist())
            self.server.initial_camera.look_at = tuple(target.tolist())
            self._overview_radius = max(radius, 1e-3)

    def _update_keyframes(self) -> None:
        m = self._model
        for index in m.take_removed_keyframes():
            handle = self.kf_handles.pop(index, None)
            if handle is not None:
                handle.remove()
        for index in m.take_dirty_keyframes():
            wxyz, position = viser_pose(m.keyframe_pose(index))
            handle = self.kf_handles.get(index)
            if handle is None:
                self.kf_handles[index] = self.server.scene.add_camera_frustum(
                    keyframe_node_name(index),
                    fov=self._fov,
                    aspect=self._aspect,
                    scale=self.frustum_scale,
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
                handle = self.kf_handles.get(index)
                if handle is not None:
                    handle.color = age_color(m.keyframe_age(index), span)

    def _age_span(self) -> int:
        return max(1, min(self.config.age_span, len(self._model.keyframe_indices) - 1))

    def _update_trajectory(self) -> None:
        m = self._model
        if m.num_frames < 2 or not self._changed("trajectory", m.frames_version):
            return
        positions = m.frame_poses()[:, :3, 3]
        self.traj = self._polyline(self.traj, TRAJECTORY_NODE, positions, TRAJECTORY_RGB, 2.5)

    def _update_loops(self) -> None:
        """One cyan segment per loop edge, between its keyframes' latest camera centres."""
        m = self._model
        if not self._changed("loops", (m.marks.version, m.frames_version)):
            return
        segments = m.loop_segments().astype(np.float32)
        if not len(segments):
            if self.loops is not None:
                self.loops.visible = False
            return
        if self.loops is None:
            self.loops = self.server.scene.add_line_segments(
                LOOPS_NODE, segments, colors=LOOP_RGB, thickness=3.0, thickness_units="screen"
            )
        elif not np.array_equal(self.loops.points, segments) or not self.loops.visible:
            self.loops.points = segments
            self.loops.visible = True

    def _update_relocalizations(self) -> None:
        """A purple point and a label with its frame index at every relocalised frame."""
        m = self._model
        if not self._changed("relocs", (m.marks.version, m.frames_version)):
            return
        idx, pos = m.relocalization_positions()
        if not len(idx):
            return
        points = pos.astype(np.float32)
        if self.relocs is None:
            self.relocs = self.server.scene.add_point_cloud(
                RELOCALIZATIONS_NODE,
                points,
                RELOCALIZED_RGB,
                point_size=0.5 * self.frustum_scale,
                point_shape="circle",
                precision="float32",
            )
        elif not np.array_equal(self.relocs.points, points):
            self.relocs.points = points
        for index, p in zip(idx.tolist(), pos, strict=True):
            label = self.reloc_labels.get(index)
            if label is None:
                self.reloc_labels[index] = self.server.scene.add_label(
                    f"{RELOCALIZATIONS_NODE}/frame_{index:06d}",
                    f"relocalised {index}",
                    position=p,
                )
            elif not np.allclose(label.position, p):
                label.position = p

    def _update_ground_truth(self) -> None:
        m = self._model
        key = m.ground_truth_version * 1_000_003 + m.num_frames
        if not self._changed("ground_truth", key):
            return
        positions = m.ground_truth_positions()
        if positions is None or len(positions) < 2:
            if self.gt is not None:
                self.gt.visible = False
            return
        self.gt = self._polyline(
            self.gt, GROUND_TRUTH_NODE, positions, GROUND_TRUTH_RGB, 7.0, self.show_ground_truth
        )

    def _polyline(
        self,
        handle: viser.LineSegmentsHandle | None,
        node: str,
        positions: FloatArray,
        color: Rgb,
        thickness: float,
        visible: bool | None = None,
    ) -> viser.LineSegmentsHandle:
        """Create the polyline node through (N, 3) positions, or give `handle` the new ones.

        Args:
            thickness: screen pixels. visible: also set the visibility (None: leave it).
        """
        segments = polyline_segments(positions, self.config.max_trajectory_points)
        if handle is None:
            return self.server.scene.add_line_segments(
                node,
                segments,
                colors=color,
                thickness=thickness,
                thickness_units="screen",
                visible=True if visible is None else visible,
            )
        handle.points = segments
        if visible is not None:
            handle.visible = visible
        return handle

    def _update_current(self, image: tuple[int, NDArray[np.uint8]] | None, seq: int) -> None:
        pose = self._model.current_pose()
        lost = self._model.status().status == "lost"
        if pose is not None:
            wxyz, position = viser_pose(pose)
            color = LOST_RGB if lost else CURRENT_RGB
            if self.current is None:
                self.current = self.server.scene.add_camera_frustum(
                    CURRENT_NODE,
                    fov=self._fov,
                    aspect=self._aspect,
                    scale=1.6 * self.frustum_scale,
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
                self.current.wxyz = wxyz
                self.current.position = position
                self.current.color = color
        if image is None or seq == self.shown_image_seq or self.current is None:
            return
        self.shown_image_seq = seq
        if self.config.thumbnail_width == 0:
            return
        thumb = thumbnail_rgb(image[1], self.config.thumbnail_width)
        self.current.image = thumb
        if self.image_widget is not None:
            self.image_widget.image = thumb
            self.image_widget.label = f"frame {image[0]}"

    def _points_key(self) -> str:
        return f"{self._model.landmarks_version}/{self.color_by}"

    def points_stale(self) -> bool:
        return self._seen.get("points") != self._points_key()

    def update_points(self, force: bool) -> None:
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
        pts, grey_f, self.voxel = voxel_downsample(pts, grey, self.config.max_points)
        if self.color_by == "intensity":
            colors = intensity_colors(grey_f)
        else:
            colors = height_colors(pts, m.up)
        self.points_shown = len(pts)
        if not len(pts):
            if self.points is not None:
                self.points.visible = False
            return
        points32 = pts.astype(np.float32)
        if self.points is None:
            self.points = self.server.scene.add_point_cloud(
                POINTS_NODE,
                points32,
                colors,
                point_size=self._point_size(),
                point_shape="circle",
                precision="float32",
                point_shading="flat",
                visible=self.show_points,
            )
        else:
            self.points.points = points32
            self.points.colors = colors
            self.points.visible = self.show_points

    def update_follow(self) -> None:
        pose = self._model.current_pose()
        if not self.follow or pose is None:
            return
        eye, target = chase_view(pose, self._model.up, 10 * self.frustum_scale)
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.position = eye
                client.camera.look_at = target
