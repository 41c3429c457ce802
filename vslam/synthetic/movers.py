"""Independently moving textured boxes in a rendered sequence, and their exact ground truth.

A mover is a rigid box standing on the floor, with the same seeded procedural textures as the
room (`vslam.synthetic.room`) on its four sides and its top. It slides at `mover_speed` back
and forth along a straight segment of its own (at most MAX_SEGMENT long, turning round at its
ends), optionally spinning about its vertical axis, and never comes within `CLEARANCE` of the
cameras, the walls, the pillars, the block or another mover. Its object frame has its origin at
the box centre, x along its length, y along its width and z up; its size is (length, width,
height) in metres.

The motion is placed for the room (`_place_tracks`, from the camera path of the config); a
`MoverTrack` itself only knows its segment, so other scenes can place tracks of their own.

Ground truth: `mover_states(config, index)` per frame, `movers.json` written by
`vslam.synthetic.render.write_sequence` (layout in `write_movers`) and read back by
`read_movers`; `labels/%06d.png` (uint8 object id per left-image pixel, 0 = static) read back by
`read_labels`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.config import ConfigError
from vslam.synthetic.rig import RenderConfig, right_camera_pose, trajectory
from vslam.synthetic.room import Quad, _box_faces, _textured_quad, build_scene
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = [
    "CLEARANCE",
    "MAX_SEGMENT",
    "MOVERS_FILE",
    "MoverState",
    "MoverTrack",
    "mover_quads",
    "mover_states",
    "mover_tracks",
    "read_coverage",
    "read_labels",
    "read_movers",
    "write_movers",
]

#: Metres a mover keeps from the cameras, the walls, the pillars, the block and other movers.
CLEARANCE = 0.3
#: Metres: the longest segment a mover slides along before it turns round.
MAX_SEGMENT = 3.0
MOVERS_FILE = "movers.json"
LABELS_DIR = "labels"
_FORMAT = "vslam-movers-1"
_ATTEMPTS = 200  # placement attempts per random mover
_ROUNDS = 8  # fresh starts of the placement of all random movers


@dataclass(frozen=True)
class MoverState:
    """Where one mover is at one instant.

    Attributes:
        object_id: id of the mover, 1..movers (the value of its pixels in the label mask).
        world_from_object: (4, 4) float64 pose of the box centre (x along its length, z up).
        size: (3,) float64 (length, width, height) of the box, metres.
        velocity: (3,) float64 velocity of the box centre in the world frame, m/s.
        yaw_rate: angular velocity about the world z axis, rad/s.
    """

    object_id: int
    world_from_object: FloatArray
    size: FloatArray
    velocity: FloatArray
    yaw_rate: float

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form (the `objects` entries of `movers.json`)."""
        return {
            "id": int(self.object_id),
            "world_from_object": [[float(v) for v in row] for row in self.world_from_object],
            "size": [float(v) for v in self.size],
            "velocity": [float(v) for v in self.velocity],
            "yaw_rate": float(self.yaw_rate),
        }


@dataclass(frozen=True)
class MoverTrack:
    """The motion of one mover: back and forth along a horizontal segment at constant speed.

    The centre is at `start + s * direction` (z = height / 2) with the arc position s running
    from 0 to `length` and back (a triangle wave of period 2 * length / speed); s equals
    `offset` (mod 2 * length, unfolded) at t = 0. The yaw is `yaw0 + yaw_rate * t`.

    Attributes:
        object_id: id of the mover (> 0).
        size: (3,) (length, width, height), metres.
        start: (2,) one end of the segment, metres (world xy).
        direction: (2,) unit vector from `start` to the other end.
        length: segment length, metres (> 0).
        offset: unfolded arc position at t = 0, metres, in [0, 2 * length).
        speed: m/s.
        yaw0: yaw of the box's length axis at t = 0, radians from +x toward +y.
        yaw_rate: rad/s.
    """

    object_id: int
    size: FloatArray
    start: FloatArray
    direction: FloatArray
    length: float
    offset: float
    speed: float
    yaw0: float
    yaw_rate: float

    def motion(self, times: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centre xy (T, 2), yaw (T,) radians and direction sign (T,) (+1 toward the far end
        of the segment, -1 back) at times (T,) seconds."""
        m = np.mod(self.offset + self.speed * np.asarray(times, dtype=np.float64), 2 * self.length)
        back = m > self.length
        s = np.where(back, 2.0 * self.length - m, m)
        xy = self.start + s[:, None] * self.direction
        return xy, self.yaw0 + self.yaw_rate * np.asarray(times), np.where(back, -1.0, 1.0)

    def state(self, t: float) -> MoverState:
        """The mover at time t, seconds."""
        xy, yaw, sign = self.motion(np.array([t]))
        c, n = math.cos(yaw[0]), math.sin(yaw[0])
        T = np.eye(4)
        T[:3, :3] = [[c, -n, 0.0], [n, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = [xy[0, 0], xy[0, 1], self.size[2] / 2.0]
        velocity = np.zeros(3)
        velocity[:2] = sign[0] * self.speed * self.direction
        return MoverState(self.object_id, T, self.size.copy(), velocity, self.yaw_rate)

    @property
    def reach(self) -> float:
        """Radius of the box footprint's circumscribed circle, metres."""
        return math.hypot(self.size[0], self.size[1]) / 2.0

    def footprints(self, times: FloatArray, grow: float = 0.0) -> NDArray[np.float32]:
        """(T, 4, 2) float32 corners of the floor footprint, grown by `grow` metres on every
        side, at times (T,) seconds (world xy, metres)."""
        xy, yaw, _ = self.motion(times)
        hx, hy = self.size[0] / 2.0 + grow, self.size[1] / 2.0 + grow
        corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        c, n = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        x = c * corners[:, 0] - n * corners[:, 1] + xy[:, :1]
        y = n * corners[:, 0] + c * corners[:, 1] + xy[:, 1:]
        return np.stack([x, y], axis=2).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Placement in the room
# --------------------------------------------------------------------------------------------


def _sample_times(config: RenderConfig) -> FloatArray:
    """Frame times and the midpoints between them, seconds: where clearances are checked."""
    return np.arange(2 * config.num_frames - 1, dtype=np.float64) / (2.0 * config.rate_hz)


def _camera_xy(config: RenderConfig) -> FloatArray:
    """(2, 2N - 1, 2) horizontal positions of the left and right cameras at the sample times,
    metres."""
    times = _sample_times(config)
    _, poses = trajectory(config)
    # midpoints between frames: the average of neighbouring positions (close enough at a
    # camera speed of a few cm per frame)
    left = poses[:, :2, 3]
    right = np.array([right_camera_pose(T, config.baseline)[:2, 3] for T in poses])
    out = []
    for xy in (left, right):
        mids = 0.5 * (xy[1:] + xy[:-1])
        both = np.empty((times.shape[0], 2))
        both[0::2], both[1::2] = xy, mids
        out.append(both)
    return np.stack(out)


def _camera_distance(track: MoverTrack, times: FloatArray, cameras: FloatArray) -> FloatArray:
    """(T,) smallest horizontal distance of the cameras from the box footprint at each time.

    Args:
        cameras: (C, T, 2) world xy of C cameras at the times (T,).
    """
    xy, yaw, _ = track.motion(times)
    d = cameras - xy  # (C, T, 2)
    c, n = np.cos(yaw), np.sin(yaw)
    local = np.stack([c * d[..., 0] + n * d[..., 1], -n * d[..., 0] + c * d[..., 1]], axis=-1)
    excess = np.maximum(np.abs(local) - track.size[:2] / 2.0, 0.0)
    return np.linalg.norm(excess, axis=-1).min(axis=0)


def _overlaps(a: NDArray[np.float32], b: NDArray[np.float32]) -> bool:
    """Whether two convex polygons (K, 2) overlap with a positive area."""
    area, _ = cv2.intersectConvexConvex(a, b)
    return area > 1e-9


def _obstacles(config: RenderConfig) -> FloatArray:
    """(P, 4) floor rectangles (centre x, centre y, half x, half y) of the pillars and the
    block, metres."""
    rects = [list(p) for p in build_scene(config).pillars]
    if config.block_size[0] > 0:
        rects.append([0.0, 0.0, config.block_size[0] / 2, config.block_size[1] / 2])
    return np.array(rects, dtype=np.float64).reshape(-1, 4)


def _segment(
    config: RenderConfig,
    point: FloatArray,
    direction: FloatArray,
    size: FloatArray,
    obstacles: FloatArray,
) -> tuple[float, float] | None:
    """Arc range (s_min, s_max) around 0 of the line `point + s * direction` on which a box of
    `size` keeps CLEARANCE from the walls and the obstacle rectangles (P, 4) at any yaw; None
    if `point` itself does not."""
    reach = math.hypot(size[0], size[1]) / 2.0 + CLEARANCE
    half = np.asarray(config.room_size[:2], dtype=np.float64) / 2.0 - reach
    if np.any(np.abs(point) >= half):
        return None
    lo, hi = -math.inf, math.inf
    for k in range(2):
        if abs(direction[k]) > 1e-12:
            a = (-half[k] - point[k]) / direction[k]
            b = (half[k] - point[k]) / direction[k]
            lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    # the free run through s = 0 on a 1 cm grid (the box's circumscribed disc vs the rectangles)
    s = np.concatenate([np.arange(0.0, lo, -0.01)[::-1], np.arange(0.01, hi, 0.01)])
    pts = point + s[:, None] * direction
    free = np.ones(s.shape[0], bool)
    for cx, cy, hx, hy in obstacles:
        excess = np.maximum(np.abs(pts - [cx, cy]) - [hx, hy], 0.0)
        free &= np.linalg.norm(excess, axis=1) >= reach
    zero = int(np.argmin(np.abs(s)))
    if not free[zero]:
        return None
    blocked = np.flatnonzero(~free)
    before, after = blocked[blocked < zero], blocked[blocked > zero]
    first = before[-1] + 1 if before.size else 0
    last = after[0] - 1 if after.size else s.shape[0] - 1
    return float(s[first]), float(s[last])


def _track_through(
    config: RenderConfig,
    obstacles: FloatArray,
    object_id: int,
    size: FloatArray,
    point: FloatArray,
    heading: float,
    t_cross: float,
    yaw_rate: float,
) -> MoverTrack | None:
    """The track that passes `point` at time `t_cross` heading `heading` (radians), or None
    if the walls and the obstacle rectangles (P, 4) leave it less than 0.5 m of segment."""
    direction = np.array([math.cos(heading), math.sin(heading)])
    span = _segment(config, point, direction, size, obstacles)
    if span is None or span[1] - span[0] < 0.5:
        return None
    # at most MAX_SEGMENT, centred on `point` where the walls allow
    s_min = max(span[0], -MAX_SEGMENT / 2)
    s_max = min(span[1], s_min + MAX_SEGMENT)
    s_min = max(span[0], s_max - MAX_SEGMENT)
    length = s_max - s_min
    offset = (-s_min - config.mover_speed * t_cross) % (2.0 * length)
    return MoverTrack(
        object_id=object_id,
        size=size,
        start=point + s_min * direction,
        direction=direction,
        length=float(length),
        offset=float(offset),
        speed=float(config.mover_speed),
        yaw0=heading - yaw_rate * t_cross,
        yaw_rate=yaw_rate,
    )


def _clear(
    config: RenderConfig,
    track: MoverTrack,
    placed: list[MoverTrack],
    cameras: FloatArray,
) -> bool:
    """Whether `track` keeps CLEARANCE from the cameras (C, T, 2) and the `placed` movers at
    every sample time."""
    times = _sample_times(config)
    if _camera_distance(track, times, cameras).min() < CLEARANCE:
        return False
    xy, _, _ = track.motion(times)
    grown = track.footprints(times, CLEARANCE)
    for other in placed:
        other_xy, _, _ = other.motion(times)
        gap = np.linalg.norm(xy - other_xy, axis=1)
        near = np.flatnonzero(gap < track.reach + other.reach + CLEARANCE)
        if near.size == 0:
            continue
        feet = other.footprints(times[near])
        if any(_overlaps(grown[i], f) for i, f in zip(near, feet, strict=True)):
            return False
    return True


def _view_frame(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Horizontal position (2,) and unit forward direction (2,) of a camera pose (4, 4)."""
    forward = T[:2, 2] / max(float(np.linalg.norm(T[:2, 2])), 1e-9)
    return T[:2, 3].copy(), forward


def _place_tracks(config: RenderConfig, round_: int) -> tuple[MoverTrack, ...] | None:
    """Seeded tracks of the `config.movers` movers of the room (see `RenderConfig`), placed
    one by one; None if a random mover finds no room (`round_` seeds another try)."""
    cameras = _camera_xy(config)
    obstacles = _obstacles(config)
    _, poses = trajectory(config)
    n = config.num_frames
    placed: list[MoverTrack] = []
    for k in range(config.movers):
        object_id = k + 1
        if config.mover_layout == "crossing":
            frame = min(n - 1, round((k + 1) * n / (config.movers + 1)))
            eye, forward = _view_frame(poses[frame])
            left = np.array([-forward[1], forward[0]])
            point = eye + config.mover_distance * forward
            size = np.asarray(config.mover_size, dtype=np.float64)
            track = _track_through(
                config,
                obstacles,
                object_id,
                size,
                point,
                math.atan2(left[1], left[0]),
                frame / config.rate_hz,
                0.0,
            )
            if track is None or not _clear(config, track, placed, cameras):
                raise ConfigError(
                    f"mover {object_id} cannot cross the view at frame {frame} "
                    f"{config.mover_distance} m ahead without touching the room, a pillar, "
                    "another mover or the camera path; change mover_size or mover_distance"
                )
            placed.append(track)
            continue
        rng = np.random.default_rng([config.seed, 31, round_, k])
        for _ in range(_ATTEMPTS):
            # stratified crossing frames spread the movers over the sequence
            frame = min(n - 1, int((k + rng.random()) * n / config.movers))
            eye, forward = _view_frame(poses[frame])
            left = np.array([-forward[1], forward[0]])
            d = config.mover_distance * rng.uniform(0.7, 1.3)
            point = eye + d * forward + d * rng.uniform(-0.4, 0.4) * left
            size = np.asarray(config.mover_size, dtype=np.float64) * rng.uniform(0.75, 1.25, 3)
            size[2] = min(size[2], config.room_size[2] - CLEARANCE)
            rate = math.radians(config.mover_yaw_rate_deg) * rng.uniform(-1.0, 1.0)
            # across the view (the room's free space is mostly a ring around the camera path)
            heading = math.atan2(left[1], left[0]) + rng.uniform(-0.7, 0.7)
            heading += math.pi * float(rng.integers(0, 2))
            track = _track_through(
                config, obstacles, object_id, size, point, heading, frame / config.rate_hz, rate
            )
            if track is not None and _clear(config, track, placed, cameras):
                placed.append(track)
                break
        else:
            return None
    return tuple(placed)


@functools.lru_cache(maxsize=8)
def mover_tracks(config: RenderConfig) -> tuple[MoverTrack, ...]:
    """The tracks of the movers of `config` (empty without movers), cached per config.

    Raises:
        ConfigError: the movers cannot be placed clear of the cameras and the room.
    """
    if config.movers == 0:
        return ()
    for round_ in range(_ROUNDS):
        tracks = _place_tracks(config, round_)
        if tracks is not None:
            logger.debug("placed %d movers in round %d", len(tracks), round_)
            return tracks
    raise ConfigError(
        f"could not place {config.movers} movers clear of the camera path, the pillars and "
        "each other; use fewer or smaller movers"
    )


# --------------------------------------------------------------------------------------------
# Rendering hooks
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _object_quads(config: RenderConfig) -> tuple[tuple[Quad, ...], ...]:
    """Per mover, its textured faces in the object frame (centre at the origin)."""
    out = []
    for track in mover_tracks(config):
        hx, hy, h = track.size[0] / 2.0, track.size[1] / 2.0, track.size[2]
        faces = []
        for f, (o, a, b, ls, lt) in enumerate(_box_faces(0.0, 0.0, hx, hy, h, top=True)):
            rng = np.random.default_rng([config.seed, 37, track.object_id, f])
            origin = np.asarray(o, dtype=np.float64) - [0.0, 0.0, h / 2.0]
            faces.append(_textured_quad(rng, origin, a, b, ls, lt, config.texel_size, True))
        out.append(tuple(faces))
    return tuple(out)


def mover_states(config: RenderConfig, index: int) -> list[MoverState]:
    """Every mover at frame `index` (time index / rate_hz), in id order."""
    t = index / config.rate_hz
    return [track.state(t) for track in mover_tracks(config)]


def mover_quads(config: RenderConfig, index: int) -> list[tuple[int, Quad]]:
    """(object id, quad in the world frame) of every mover face at frame `index`."""
    out = []
    for state, faces in zip(mover_states(config, index), _object_quads(config), strict=True):
        R, t = state.world_from_object[:3, :3], state.world_from_object[:3, 3]
        for q in faces:
            moved = dataclasses.replace(
                q, origin=R @ q.origin + t, axis_s=R @ q.axis_s, axis_t=R @ q.axis_t
            )
            out.append((state.object_id, moved))
    return out


# --------------------------------------------------------------------------------------------
# Ground-truth files
# --------------------------------------------------------------------------------------------


def write_movers(config: RenderConfig, out_dir: Path, pixels: NDArray[np.int64]) -> Path:
    """Write `movers.json` for the sequence of `config` into `out_dir`.

    Layout: {"format": "vslam-movers-1", "rate_hz", "width", "height", "frames": [{"index",
    "timestamp" (s), "coverage" (share of left-image pixels on movers), "objects": [{"id",
    "world_from_object" (4x4 rows, box centre, metres), "size" (length, width, height, m),
    "velocity" (world m/s), "yaw_rate" (rad/s), "pixels" (left-image pixels it covers)}]}]}.

    Args:
        pixels: (num_frames, movers) left-image pixel count of each mover per frame.
    Returns:
        The file's path.
    """
    area = config.width * config.height
    frames = []
    for i in range(config.num_frames):
        objects = []
        for k, state in enumerate(mover_states(config, i)):
            entry = state.as_dict()
            entry["pixels"] = int(pixels[i, k])
            objects.append(entry)
        frames.append(
            {
                "index": i,
                "timestamp": i / config.rate_hz,
                "coverage": float(pixels[i].sum()) / area,
                "objects": objects,
            }
        )
    doc = {
        "format": _FORMAT,
        "rate_hz": config.rate_hz,
        "width": config.width,
        "height": config.height,
        "frames": frames,
    }
    path = Path(out_dir) / MOVERS_FILE
    path.write_text(json.dumps(doc, indent=1))
    return path


def _read_doc(folder: Path) -> dict | None:
    """The parsed `movers.json` of a sequence folder; None if it has none."""
    path = Path(folder) / MOVERS_FILE
    if not path.is_file():
        return None
    doc = json.loads(path.read_text())
    if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
        raise ValueError(f"{path}: not a {_FORMAT} file")
    return doc


def read_movers(folder: Path) -> list[list[MoverState]]:
    """The movers of every frame of a rendered sequence folder, from its `movers.json`.

    Returns:
        Per frame (in frame order), the movers in id order; empty lists for a sequence without
        movers (no `movers.json`).
    Raises:
        ValueError: the file is not a movers file of this format.
    """
    doc = _read_doc(folder)
    if doc is None:
        return []
    return [
        [
            MoverState(
                object_id=int(o["id"]),
                world_from_object=np.asarray(o["world_from_object"], dtype=np.float64),
                size=np.asarray(o["size"], dtype=np.float64),
                velocity=np.asarray(o["velocity"], dtype=np.float64),
                yaw_rate=float(o["yaw_rate"]),
            )
            for o in frame["objects"]
        ]
        for frame in doc["frames"]
    ]


def read_coverage(folder: Path) -> FloatArray:
    """(N,) share of each frame's left-image pixels on movers, from `movers.json` (empty for
    a sequence without movers).

    Raises:
        ValueError: the file is not a movers file of this format.
    """
    doc = _read_doc(folder)
    frames = [] if doc is None else doc["frames"]
    return np.array([float(f["coverage"]) for f in frames], dtype=np.float64)


def read_labels(folder: Path, index: int) -> NDArray[np.int32]:
    """(H, W) int32 object id per left-image pixel of frame `index` (0 = static scene).

    Raises:
        FileNotFoundError: the sequence has no label mask for that frame.
    """
    path = Path(folder) / LABELS_DIR / f"{index:06d}.png"
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise FileNotFoundError(f"{path}: no label mask")
    return mask.astype(np.int32)
