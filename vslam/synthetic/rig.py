"""What a rendered stereo sequence is: its `RenderConfig`, its stereo rig and its camera path.

Conventions: world z is up, the room spans x, y in [-L/2, L/2] and z in [0, H]; cameras use
OpenCV axes (x right, y down, z forward); pixel centres are at integer coordinates. The right
camera is the left one translated by +baseline along its own x axis:
`world_from_cam1 = world_from_cam0 @ T(+b, 0, 0)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vslam.config import Config, ConfigError
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.se3 import look_at, make_se3
from vslam.types import FloatArray

__all__ = ["RenderConfig", "poses_at", "right_camera_pose", "stereo_camera", "trajectory"]


@dataclass(frozen=True)
class RenderConfig(Config):
    """Parameters of a rendered stereo sequence.

    Attributes:
        width, height: image size, pixels.
        fx, fy: focal lengths, pixels.
        cx, cy: principal point, pixels; None for the image centre ((W - 1) / 2, (H - 1) / 2).
        baseline: stereo baseline, metres.
        num_frames: number of stereo frames.
        rate_hz: frame rate; timestamps are i / rate_hz seconds.
        trajectory: "circle" (once around a horizontal circle of `radius` about the room centre,
            camera facing outward, turned `heading_offset_deg` toward the direction of motion) or
            "line" (a straight run of `line_length` along +x at y = -1 m, camera facing forward,
            turned `heading_offset_deg` to the left).
        radius: circle radius, metres.
        turns: how much of the circle the sequence covers (1 = once around, frames spaced by
            turns * 360 / num_frames degrees; e.g. 0.25 for a slower quarter-circle sequence).
        line_length: length of the line trajectory, metres.
        room_size: (size x, size y, height), metres.
        camera_height: mean camera height above the floor, metres.
        heading_offset_deg: yaw of the look direction from the nominal one, degrees.
        height_amplitude: amplitude of a smooth vertical oscillation (two periods), metres.
        pitch_amplitude_deg, roll_amplitude_deg: amplitudes of smooth pitch/roll oscillations.
        num_pillars: number of textured floor-to-ceiling pillars placed away from the path.
        texel_size: texture resolution on every surface, metres per texel (level 0).
        blur_sigma: Gaussian optics blur, pixels (0 disables).
        noise_sigma: additive Gaussian sensor noise, grey levels (0 disables).
        seed: seeds textures, pillar placement and noise.
    """

    width: int = 640
    height: int = 480
    fx: float = 450.0
    fy: float = 450.0
    cx: float | None = None
    cy: float | None = None
    baseline: float = 0.12
    num_frames: int = 120
    rate_hz: float = 10.0
    trajectory: str = "circle"
    radius: float = 2.0
    turns: float = 1.0
    line_length: float = 6.0
    room_size: tuple[float, float, float] = (10.0, 10.0, 4.0)
    camera_height: float = 1.5
    heading_offset_deg: float = 30.0
    height_amplitude: float = 0.1
    pitch_amplitude_deg: float = 4.0
    roll_amplitude_deg: float = 2.0
    num_pillars: int = 4
    texel_size: float = 0.005
    blur_sigma: float = 0.5
    noise_sigma: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"image size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0 or self.baseline <= 0:
            raise ConfigError("fx, fy and baseline must be positive")
        if self.num_frames <= 0 or self.rate_hz <= 0:
            raise ConfigError("num_frames and rate_hz must be positive")
        if self.trajectory not in ("circle", "line"):
            raise ConfigError(f"trajectory must be 'circle' or 'line', got {self.trajectory!r}")
        sx, sy, sz = self.room_size
        if min(sx, sy, sz) <= 0 or not 0 < self.camera_height < sz:
            raise ConfigError("room_size must be positive and camera_height inside the room")
        if self.trajectory == "circle" and self.radius >= min(sx, sy) / 2 - 0.3:
            raise ConfigError("the circle trajectory must stay inside the room")
        if self.turns <= 0:
            raise ConfigError(f"turns must be positive, got {self.turns}")
        if self.texel_size <= 0 or self.noise_sigma < 0 or self.blur_sigma < 0:
            raise ConfigError("texel_size must be positive, noise_sigma and blur_sigma >= 0")

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy) pixels, resolving None to the image centre."""
        cx = (self.width - 1) / 2.0 if self.cx is None else float(self.cx)
        cy = (self.height - 1) / 2.0 if self.cy is None else float(self.cy)
        return cx, cy

    def resized(self, width: int, height: int) -> RenderConfig:
        """Same field of view at another image size (focal lengths scaled with the width)."""
        f = width / self.width
        return self.with_(
            width=width, height=height, fx=self.fx * f, fy=self.fy * f, cx=None, cy=None
        )


def stereo_camera(config: RenderConfig) -> StereoCamera:
    """The rectified stereo camera of `config`."""
    cx, cy = config.principal_point
    left = PinholeCamera(config.fx, config.fy, cx, cy, config.width, config.height)
    return StereoCamera(left, config.baseline)


def right_camera_pose(world_from_cam0: np.ndarray, baseline: float) -> FloatArray:
    """world_from_cam1 (4, 4) of the right camera: cam0 translated by +baseline along its x."""
    T = np.eye(4)
    T[0, 3] = baseline
    return np.asarray(world_from_cam0, dtype=np.float64) @ T


def _rot_z_cam(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return make_se3(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))


def poses_at(config: RenderConfig, phase: FloatArray) -> FloatArray:
    """world_from_cam0 (N, 4, 4) at path phases in [0, 1] (fraction of the whole path)."""
    out = np.empty((phase.shape[0], 4, 4))
    offset = math.radians(config.heading_offset_deg)
    pitch_amp = math.radians(config.pitch_amplitude_deg)
    roll_amp = math.radians(config.roll_amplitude_deg)
    for i, p in enumerate(phase):
        a = 2.0 * math.pi * p * (config.turns if config.trajectory == "circle" else 1.0)
        z = config.camera_height + config.height_amplitude * math.sin(2.0 * a)
        if config.trajectory == "circle":
            eye = np.array([config.radius * math.cos(a), config.radius * math.sin(a), z])
            yaw = a + offset  # outward radial direction is yaw = a; motion is toward +a
        else:
            x = config.line_length * (p - 0.5)
            eye = np.array([x, -1.0, z])
            yaw = offset
        pitch = pitch_amp * math.sin(3.0 * a)
        roll = roll_amp * math.sin(a + 1.0)
        look = np.array(
            [math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)]
        )
        out[i] = look_at(eye, eye + look, up=(0.0, 0.0, 1.0)) @ _rot_z_cam(roll)
    return out


def trajectory(config: RenderConfig) -> tuple[FloatArray, FloatArray]:
    """Timestamps and true poses of the left camera.

    Returns:
        timestamps: (N,) float64 seconds, i / rate_hz.
        world_from_cam0: (N, 4, 4) float64.
    """
    n = config.num_frames
    timestamps = np.arange(n, dtype=np.float64) / config.rate_hz
    if config.trajectory == "circle":
        phase = np.arange(n, dtype=np.float64) / n  # a full turn never repeats frame 0
    else:
        phase = np.arange(n, dtype=np.float64) / max(n - 1, 1)
    return timestamps, poses_at(config, phase)
