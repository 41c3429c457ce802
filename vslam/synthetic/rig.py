"""What a rendered stereo sequence is: its `RenderConfig`, its stereo rig and its camera path.

Conventions: world z is up, the room spans x, y in [-L/2, L/2] and z in [0, H]; cameras use
OpenCV axes (x right, y down, z forward); pixel centres are at integer coordinates. The right
camera is the left one translated by +baseline along its own x axis:
`world_from_cam1 = world_from_cam0 @ T(+b, 0, 0)`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vslam.config import Config, ConfigError, lookup_preset
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.se3 import look_at, make_se3
from vslam.synthetic.scenes import load_kitti_poses
from vslam.types import FloatArray

__all__ = [
    "KITTI00_POSES_ENV",
    "MOVER_FIELDS",
    "PRESETS",
    "RenderConfig",
    "block_distance",
    "kitti00_config",
    "loop_path",
    "path_xy",
    "poses_at",
    "right_camera_pose",
    "stereo_camera",
    "trajectory",
]

TRAJECTORIES = ("circle", "line", "loop", "poses")
SCENES = ("room", "street")
#: The environment variable that names KITTI odometry 00's ground-truth poses file
#: (KITTI_00_gt.txt) for the "kitti00" preset when no file is passed.
KITTI00_POSES_ENV = "VSLAM_KITTI00_POSES"
MOVER_LAYOUTS = ("random", "crossing")
#: The fields that only shape the movers (the static scene ignores them).
MOVER_FIELDS = (
    "movers",
    "mover_speed",
    "mover_size",
    "mover_distance",
    "mover_yaw_rate_deg",
    "mover_layout",
)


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
            turned `heading_offset_deg` to the left) or "loop" (counter-clockwise laps of a
            rounded rectangle `loop_size` about the room centre, starting mid-way along its -y
            side, camera facing the direction of travel turned `heading_offset_deg` to the left,
            i.e. toward the inside) or "poses" (rows `first_frame` .. `first_frame +
            num_frames - 1` of `poses_file`, exactly; only with the street scene).
        radius: circle radius, metres.
        turns: how much of the circle (or laps of the loop) the sequence covers (1 = once
            around, frames spaced by turns * 360 / num_frames degrees; e.g. 0.25 for a slower
            quarter-circle sequence, 1.1 for a loop whose last tenth revisits its start).
        line_length: length of the line trajectory, metres.
        loop_size: (x, y) outer extents of the loop trajectory, metres.
        corner_radius: radius of the loop's four rounded corners, metres.
        block_size: (x, y) footprint of a textured floor-to-ceiling block at the room centre,
            metres; (0, 0) for none.
        room_size: (size x, size y, height), metres.
        camera_height: mean camera height above the floor, metres.
        heading_offset_deg: yaw of the look direction from the nominal one, degrees.
        height_amplitude: amplitude of a smooth vertical oscillation (two periods), metres.
        pitch_amplitude_deg, roll_amplitude_deg: amplitudes of smooth pitch/roll oscillations.
        num_pillars: number of textured floor-to-ceiling pillars placed away from the path.
        texel_size: texture resolution on every surface, metres per texel (level 0).
        blur_sigma: Gaussian optics blur, pixels (0 disables).
        noise_sigma: additive Gaussian sensor noise, grey levels (0 disables).
        seed: seeds textures, pillar placement, movers and noise.
        movers: number of independently moving textured boxes (`vslam.synthetic.movers`;
            room scene only).
        mover_speed: speed of every mover, m/s.
        mover_size: nominal (length, width, height) of a mover box, metres; "random" movers
            scale each axis by a seeded factor in [0.75, 1.25], "crossing" ones use it as is.
        mover_distance: how far in front of the camera a mover crosses its view, metres
            (random movers: a seeded factor in [0.7, 1.3] of it).
        mover_yaw_rate_deg: random movers spin about their vertical axis at a seeded rate in
            [-rate, +rate], degrees per second.
        mover_layout: "random" (each mover crosses the view at a seeded frame, point and
            heading) or "crossing" (mover k crosses the optical axis square-on at frame
            (k + 1) * num_frames / (movers + 1), moving to the camera's left).
        scene: "room" (the textured room above) or "street" (`vslam.synthetic.street`: ground,
            buildings, far blocks and parked cars around every pose of `poses_file`, in that
            file's world, whose y axis points down; `camera_height` is the path's height above
            the ground; the room fields are unused).
        poses_file: KITTI pose file (row-major 3x4 world_from_cam0 per line) of the "poses"
            trajectory.
        first_frame: the row of `poses_file` that is frame 0 of the sequence.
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
    loop_size: tuple[float, float] = (7.0, 5.0)
    corner_radius: float = 1.0
    block_size: tuple[float, float] = (0.0, 0.0)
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
    movers: int = 0
    mover_speed: float = 1.0
    mover_size: tuple[float, float, float] = (1.0, 0.6, 1.0)
    mover_distance: float = 2.0
    mover_yaw_rate_deg: float = 0.0
    mover_layout: str = "random"
    scene: str = "room"
    poses_file: str | None = None
    first_frame: int = 0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"image size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0 or self.baseline <= 0:
            raise ConfigError("fx, fy and baseline must be positive")
        if self.num_frames <= 0 or self.rate_hz <= 0:
            raise ConfigError("num_frames and rate_hz must be positive")
        if self.trajectory not in TRAJECTORIES:
            raise ConfigError(
                f"trajectory must be one of {', '.join(TRAJECTORIES)}, got {self.trajectory!r}"
            )
        sx, sy, sz = self.room_size
        if min(sx, sy, sz) <= 0 or not 0 < self.camera_height < sz:
            raise ConfigError("room_size must be positive and camera_height inside the room")
        if self.trajectory == "circle" and self.radius >= min(sx, sy) / 2 - 0.3:
            raise ConfigError("the circle trajectory must stay inside the room")
        lx, ly = self.loop_size
        if not 0 < self.corner_radius <= min(lx, ly) / 2:
            raise ConfigError("corner_radius must be positive and at most half the loop_size")
        if self.trajectory == "loop" and (lx >= sx - 0.6 or ly >= sy - 0.6):
            raise ConfigError("the loop trajectory must stay inside the room")
        bx, by = self.block_size
        if min(bx, by) < 0 or (min(bx, by) == 0) != (max(bx, by) == 0):
            raise ConfigError(f"block_size must be (0, 0) or positive, got {self.block_size}")
        if bx > 0 and block_distance(self, path_xy(self, np.linspace(0, 1, 721))).min() < 0.5:
            raise ConfigError("the camera path must pass at least 0.5 m from the block")
        if self.turns <= 0:
            raise ConfigError(f"turns must be positive, got {self.turns}")
        if self.texel_size <= 0 or self.noise_sigma < 0 or self.blur_sigma < 0:
            raise ConfigError("texel_size must be positive, noise_sigma and blur_sigma >= 0")
        if self.scene not in SCENES:
            raise ConfigError(f"scene must be one of {', '.join(SCENES)}, got {self.scene!r}")
        if (self.scene == "street") != (self.trajectory == "poses"):
            raise ConfigError('the "street" scene goes with the "poses" trajectory, and only it')
        if self.trajectory == "poses" and not self.poses_file:
            raise ConfigError('the "poses" trajectory needs a poses_file')
        if self.first_frame < 0:
            raise ConfigError(f"first_frame must be >= 0, got {self.first_frame}")
        self._check_movers()

    def _check_movers(self) -> None:
        if not 0 <= self.movers <= 255:
            raise ConfigError(f"movers must be in 0..255, got {self.movers}")
        if self.movers and self.scene != "room":
            raise ConfigError(f"movers are placed in the room scene only, not in {self.scene!r}")
        if self.mover_speed <= 0 or self.mover_yaw_rate_deg < 0:
            raise ConfigError("mover_speed must be positive and mover_yaw_rate_deg >= 0")
        if min(self.mover_size) <= 0 or self.mover_size[2] >= self.room_size[2]:
            raise ConfigError(
                f"mover_size must be positive and lower than the room, got {self.mover_size}"
            )
        if max(self.mover_size[:2]) >= min(self.room_size[:2]) / 2:
            raise ConfigError(f"mover_size {self.mover_size} does not fit the room")
        if self.mover_distance <= 0.3 + self.mover_size[1] / 2:
            raise ConfigError("mover_distance must keep the movers more than 0.3 m from the camera")
        if self.mover_layout not in MOVER_LAYOUTS:
            raise ConfigError(
                f"mover_layout must be one of {', '.join(MOVER_LAYOUTS)}, got {self.mover_layout!r}"
            )

    @classmethod
    def preset(cls, name: str) -> RenderConfig:
        """The named preset: a key of :data:`PRESETS` ("default", "loop", "movers",
        "mover_crossing", "kitti00")."""
        return lookup_preset(PRESETS, name, "render")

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


def _loop_preset() -> RenderConfig:
    """A 12 x 10 m room with a 3 x 1 m block at its centre; the camera drives 1.1 laps of a
    7 x 5 m rounded rectangle around it (400 frames a lap), looking where it goes."""
    return RenderConfig(
        trajectory="loop",
        num_frames=440,
        turns=1.1,
        room_size=(12.0, 10.0, 4.0),
        loop_size=(7.0, 5.0),
        corner_radius=1.0,
        block_size=(3.0, 1.0),
        heading_offset_deg=0.0,
    )


def _movers_preset() -> RenderConfig:
    """The default circle with five movers crossing the view; compare with `movers=0`."""
    return RenderConfig(movers=5, mover_size=(1.0, 0.7, 1.2), mover_distance=2.6)


def _mover_crossing_preset() -> RenderConfig:
    """The default circle with one long box, as tall as the camera, crossing 1.5 m in front of
    it half-way round; compare with `movers=0`."""
    return RenderConfig(
        movers=1, mover_layout="crossing", mover_size=(2.5, 0.5, 1.5), mover_distance=1.5
    )


def kitti00_config(poses_file: str | os.PathLike[str] | None = None) -> RenderConfig:
    """KITTI odometry 00, frames 0-600 (about 390 m with four turns of about 90 degrees), with
    its left camera, baseline and frame rate, through a rendered street along `poses_file`.

    Args:
        poses_file: KITTI 00's ground truth (KITTI_00_gt.txt, 4541 poses) or another KITTI pose
            file; None takes it from the environment variable `VSLAM_KITTI00_POSES`. The
            library has no copy of it and looks for it nowhere else.

    Raises:
        ConfigError: no poses file was passed and `VSLAM_KITTI00_POSES` is not set.
    """
    if poses_file is None:
        poses_file = os.environ.get(KITTI00_POSES_ENV) or None
    if poses_file is None:
        raise ConfigError(
            "the kitti00 preset renders along KITTI odometry 00's ground truth, which is not "
            "part of vslam: pass its file (KITTI_00_gt.txt): `vslam synth --poses FILE`, "
            f"kitti00_config(FILE), or set {KITTI00_POSES_ENV}=FILE"
        )
    return RenderConfig(
        width=1241,
        height=376,
        fx=718.856,
        fy=718.856,
        cx=607.1928,
        cy=185.2157,
        baseline=0.5372,
        num_frames=601,
        rate_hz=10.0,
        trajectory="poses",
        scene="street",
        poses_file=os.fspath(poses_file),
        camera_height=1.65,
    )


#: Named render presets: "default" (the circle in the 10 m room), "loop" (a closed loop),
#: "movers" (the circle with movers covering up to about 30 % of the image),
#: "mover_crossing" (the circle with one mover filling about half the image for about 10 frames)
#: and "kitti00" (a street along KITTI 00's ground truth, whose file `VSLAM_KITTI00_POSES` names:
#: see `kitti00_config`).
PRESETS: dict[str, Callable[[], RenderConfig]] = {
    "default": RenderConfig,
    "loop": _loop_preset,
    "movers": _movers_preset,
    "mover_crossing": _mover_crossing_preset,
    "kitti00": kitti00_config,
}


def loop_path(config: RenderConfig, lap: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Points of the loop trajectory (z ignored) at lap coordinates (0 = start, 1 = one lap).

    The rounded rectangle of `config.loop_size` with corners of `config.corner_radius`, centred
    on the origin, travelled counter-clockwise at constant speed from (0, -loop_size[1] / 2).

    Returns:
        xy: (N, 2) float64 positions, metres.
        heading: (N,) float64 direction of travel, radians from +x toward +y (unwrapped).
    """
    r = config.corner_radius
    hx, hy = config.loop_size[0] / 2 - r, config.loop_size[1] / 2 - r
    # pieces in travel order: (length, start x, start y, start heading, turns at a corner)
    quarter = 0.5 * math.pi * r
    pieces = [(hx, 0.0, -hy - r, 0.0, False)]
    corners = [(hx, -hy), (hx, hy), (-hx, hy), (-hx, -hy)]
    after = [2 * hy, 2 * hx, 2 * hy, hx]  # the straight after each corner; the last one ends at 0
    for k, ((cx, cy), length) in enumerate(zip(corners, after, strict=True)):
        h0 = 0.5 * math.pi * k  # heading entering the corner; (cx, cy) is the arc's centre
        pieces.append((quarter, cx, cy, h0, True))
        pieces.append(
            (length, cx + r * math.cos(h0), cy + r * math.sin(h0), h0 + 0.5 * math.pi, False)
        )
    total = sum(p[0] for p in pieces)
    lap = np.asarray(lap, dtype=np.float64)
    s = np.mod(lap, 1.0) * total
    xy = np.empty((lap.shape[0], 2))
    heading = np.empty(lap.shape[0])
    start = 0.0
    for length, x0, y0, h0, is_arc in pieces:
        sel = (s >= start) & (s <= start + length)
        d = s[sel] - start
        if is_arc:
            ang = h0 - 0.5 * math.pi + d / r  # polar angle about the arc centre
            xy[sel] = np.stack([x0 + r * np.cos(ang), y0 + r * np.sin(ang)], axis=1)
            heading[sel] = h0 + d / r
        else:
            xy[sel] = np.stack([x0 + d * math.cos(h0), y0 + d * math.sin(h0)], axis=1)
            heading[sel] = h0
        start += length
    heading += 2.0 * math.pi * np.floor(lap)  # whole laps keep the heading unwrapped
    return xy, heading


def path_xy(config: RenderConfig, phase: FloatArray) -> FloatArray:
    """(N, 2) horizontal camera positions, metres, at path phases in [0, 1] (as `poses_at`)."""
    phase = np.asarray(phase, dtype=np.float64)
    if config.trajectory == "loop":
        return loop_path(config, phase * config.turns)[0]
    if config.trajectory == "circle":
        a = 2.0 * math.pi * phase * config.turns
        return config.radius * np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.stack([config.line_length * (phase - 0.5), np.full_like(phase, -1.0)], axis=1)


def block_distance(config: RenderConfig, xy: FloatArray) -> FloatArray:
    """(N,) distance of horizontal positions `xy` (N, 2) from the central block, metres."""
    half = np.asarray(config.block_size, dtype=np.float64) / 2
    excess = np.maximum(np.abs(np.asarray(xy, dtype=np.float64)) - half, 0.0)
    return np.linalg.norm(excess, axis=1)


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
    laps = config.turns if config.trajectory in ("circle", "loop") else 1.0
    if config.trajectory == "loop":
        loop_heading = loop_path(config, np.asarray(phase, dtype=np.float64) * laps)[1]
    xy = path_xy(config, phase)
    for i, p in enumerate(phase):
        a = 2.0 * math.pi * p * laps
        z = config.camera_height + config.height_amplitude * math.sin(2.0 * a)
        eye = np.array([xy[i, 0], xy[i, 1], z])
        if config.trajectory == "circle":
            yaw = a + offset  # outward radial direction is yaw = a; motion is toward +a
        elif config.trajectory == "loop":
            yaw = loop_heading[i] + offset
        else:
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

    Raises:
        ConfigError: the poses file has too few rows for the frames asked for.
        OSError, ValueError: the poses file cannot be read.

    Returns:
        timestamps: (N,) float64 seconds, i / rate_hz.
        world_from_cam0: (N, 4, 4) float64.
    """
    n = config.num_frames
    timestamps = np.arange(n, dtype=np.float64) / config.rate_hz
    if config.trajectory == "poses":
        assert config.poses_file is not None
        poses = load_kitti_poses(config.poses_file)
        first = config.first_frame
        if first + n > len(poses):
            raise ConfigError(
                f"{config.poses_file} has {len(poses)} poses; frames {first}..{first + n - 1} "
                "were asked for"
            )
        return timestamps, poses[first : first + n]
    if config.trajectory in ("circle", "loop"):
        phase = np.arange(n, dtype=np.float64) / n  # a full turn never repeats frame 0
    else:
        phase = np.arange(n, dtype=np.float64) / max(n - 1, 1)
    return timestamps, poses_at(config, phase)
