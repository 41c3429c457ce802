"""A time slider for a replayed run: the scene as it stood at a chosen frame.

Moving the slider to frame row r shows the trajectory up to r, the keyframes made by then (later
ones are hidden) and the current camera at r's pose. The landmarks and the ground truth stay as
the run left them. A replay's model does not change after loading, so the viewer's own drawing
never redraws these nodes behind the slider's back.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from vslam.types import FloatArray
from vslam.viewer.viewer import SlamViewer
from vslam.viewer.viser_adapter import polyline_segments, viser_pose

__all__ = ["ReplayTimeline"]


class ReplayTimeline:
    """The "Time" slider of a replay, in its own GUI folder.

    Args:
        viewer: a viewer that has loaded and drawn the run (`replay_viewer`).
        frame_indices: (N,) frame index of each trajectory row.
        world_from_cam: (N, 4, 4) the run's poses, metres.
    """

    def __init__(
        self, viewer: SlamViewer, frame_indices: NDArray[np.int64], world_from_cam: FloatArray
    ) -> None:
        if len(frame_indices) != len(world_from_cam) or len(frame_indices) < 2:
            raise ValueError("a timeline needs two frames or more, each with a pose")
        self._viewer = viewer
        self._frames = np.asarray(frame_indices, dtype=np.int64)
        self._poses = np.asarray(world_from_cam, dtype=np.float64)
        last = len(self._frames) - 1
        with viewer.server.gui.add_folder("Replay"):
            self.slider = viewer.server.gui.add_slider(
                "Time (frame)", min=0, max=last, step=1, initial_value=last
            )
        self.slider.on_update(lambda _: self.show(int(self.slider.value)))

    @property
    def row(self) -> int:
        """The trajectory row the scene shows."""
        return int(self.slider.value)

    def show(self, row: int) -> None:
        """Draw the run as it stood at trajectory row `row` (clipped to the run)."""
        row = int(np.clip(row, 0, len(self._frames) - 1))
        viewer = self._viewer
        frame = int(self._frames[row])
        with viewer.server.atomic():
            trajectory = viewer.trajectory_handle
            if trajectory is not None:
                positions = self._poses[: row + 1, :3, 3]
                if row == 0:  # one point: a zero-length segment keeps the node valid
                    positions = np.repeat(positions, 2, axis=0)
                trajectory.points = polyline_segments(
                    positions, viewer.config.max_trajectory_points
                )
            for index, handle in viewer.keyframe_handles.items():
                handle.visible = index <= frame
            current = viewer.current_camera_handle
            if current is not None:
                current.wxyz, current.position = viser_pose(self._poses[row])
        viewer.server.flush()
