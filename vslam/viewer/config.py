"""Settings of the browser viewer (one frozen dataclass, validated on construction)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from vslam.config import Config, ConfigError

ColorBy = Literal["height", "intensity"]
COLOR_MODES: tuple[str, ...] = ("height", "intensity")


@dataclass(frozen=True)
class ViewerConfig(Config):
    """How the viewer serves and draws a run.

    Attributes:
        host: interface to bind. 127.0.0.1 (this machine only) by default; viser's own default
            is every interface, which this overrides. Use "0.0.0.0" deliberately.
        port: TCP port; 0 picks a free one. When the port is taken viser tries the next ones,
            so read `SlamViewer.port` / `SlamViewer.url` for the port actually bound.
        max_points: most landmarks sent to the browser; beyond it the cloud is voxel-downsampled.
        rate_hz: how often the latest state is pushed to the browser; the states in between are
            dropped, never queued.
        points_rate_hz: how often the (large) point cloud may be re-sent while it changes.
        color_by: initial point colouring: "height" (along the up axis) or "intensity" (grey
            level of the landmark in the image it was created in).
        frustum_scale: keyframe frustum depth, metres; None = 1.5 x the stereo baseline (or half
            the median keyframe spacing when the camera is unknown).
        point_size: point size, metres; None = frustum_scale / 10.
        thumbnail_width: width in pixels of the current-image thumbnail (0 disables it).
        image_buffer: newest left images kept by frame index, so that a keyframe's grey levels
            and the current image are those of their own frame when the frames are decoded
            ahead of tracking (`PipelineConfig.prefetch_frames`); must exceed how far ahead.
        age_span: keyframes are coloured from "new" to "old" over this many keyframes.
        max_trajectory_points: the trajectory polyline is decimated to at most this many points.
        show_points, show_frustums, show_ground_truth, follow_camera: initial panel toggles.
        label: title of the browser tab / panel.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    max_points: int = 200_000
    rate_hz: float = 10.0
    points_rate_hz: float = 2.0
    color_by: ColorBy = "height"
    frustum_scale: float | None = None
    point_size: float | None = None
    thumbnail_width: int = 320
    image_buffer: int = 16
    age_span: int = 30
    max_trajectory_points: int = 20_000
    show_points: bool = True
    show_frustums: bool = True
    show_ground_truth: bool = True
    follow_camera: bool = False
    label: str = "vslam"

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be in 0..65535, got {self.port}")
        if self.image_buffer < 1:
            raise ConfigError(f"image_buffer must be >= 1 image, got {self.image_buffer}")
        if self.max_points < 1:
            raise ConfigError(f"max_points must be >= 1, got {self.max_points}")
        if self.rate_hz <= 0 or self.points_rate_hz <= 0:
            raise ConfigError("rate_hz and points_rate_hz must be positive")
        if self.color_by not in COLOR_MODES:
            raise ConfigError(f"color_by must be one of {COLOR_MODES}, got {self.color_by!r}")
        for name in ("frustum_scale", "point_size"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ConfigError(f"{name} must be positive, got {value}")
        if self.thumbnail_width < 0 or self.age_span < 1 or self.max_trajectory_points < 2:
            raise ConfigError("thumbnail_width >= 0, age_span >= 1, max_trajectory_points >= 2")
