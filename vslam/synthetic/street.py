"""A textured street built around a camera path given as poses (e.g. KITTI 00 ground truth).

The world is the poses' world: KITTI axes, y down (the ground lies `camera_height` below the
path), x and z horizontal. Around the whole path of the poses file (not only the rendered frames,
so a short render sees the same street as a long one) the street has:

- a ground of 10 m cells within 60 m of the path, each two triangles, following the road's
  height as one continuous surface;
- buildings (textured boxes) on both sides at setbacks of 4-15 m, with gaps between them;
- far blocks 25-80 m from the path, taller than the buildings, seen above and between them;
- parked-car boxes at the kerb.

Nothing but the ground comes within `MIN_CLEARANCE` metres of any point of the path: pieces that
would (at crossings and turns) are dropped, as are pieces overlapping one placed before. The
geometry is seeded and cheap; textures (the room's procedural textures, `room.make_texture`) are
made on first use per quad and kept in a bounded cache, and every frame rasterises only the quads
in the camera's view, nearest first.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vslam.geometry.camera import PinholeCamera
from vslam.synthetic.room import Quad, TexturedScene, make_texture, texture_pyramid
from vslam.synthetic.scenes import load_kitti_poses
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = ["MIN_CLEARANCE", "StreetPlan", "street_plan", "street_scene", "visible_quads"]

#: Metres: the least horizontal distance from any path point to anything but the ground.
MIN_CLEARANCE = 2.5
NEAR_TEXEL = 0.02  # metres per texel: ground, buildings, cars
FAR_TEXEL = 0.06  # metres per texel: far blocks
GROUND_TILE = 10.0  # metres
GROUND_REACH = 60.0  # metres from the path covered by ground tiles

SKY_GREY = 190.0  # grey level where nothing is hit
_CAR = (4.2, 1.8, 1.5)  # length, width, height, metres
_KINDS = ("ground", "building", "far", "car")
#: Metres: quads of each kind farther than this from the camera are not drawn.
_REACH = {"ground": 60.0, "building": 200.0, "far": 300.0, "car": 90.0}
#: Texture feature scale per kind: the room's shapes (3-60 cm) are drawn this many times larger.
_FEATURE_SCALE = {"ground": 3.0, "building": 3.0, "far": 8.0, "car": 2.0}


@dataclass(frozen=True)
class StreetPlan:
    """The street's quads as arrays (textures are made later, per quad, on first use).

    Attributes:
        origin, axis_s, axis_t: (Q, 3) float64 quad corners and edge directions (unit), metres.
        size_s, size_t: (Q,) float64 edge lengths, metres.
        kind: (Q,) int index into ("ground", "building", "far", "car").
        corners: (Q, 4, 3) float64 the quad corners, metres.
        path: (N, 3) float64 camera centres of every pose of the file, metres.
    """

    origin: FloatArray
    axis_s: FloatArray
    axis_t: FloatArray
    size_s: FloatArray
    size_t: FloatArray
    kind: NDArray[np.int64]
    corners: FloatArray
    path: FloatArray

    def count(self, kind: str) -> int:
        """Number of quads of one kind."""
        return int(np.sum(self.kind == _KINDS.index(kind)))


class _Builder:
    """Collects quads; keeps the occupied footprint cells to keep pieces from overlapping."""

    def __init__(self, path_xz: FloatArray) -> None:
        self.tree = cKDTree(path_xz)
        self.occupied: set[tuple[int, int]] = set()
        self.rows: list[tuple[FloatArray, FloatArray, FloatArray, float, float, int]] = []

    def clearance(self, xz: FloatArray) -> float:
        """Least distance from the points (K, 2) to the path, metres."""
        d, _ = self.tree.query(xz)
        return float(np.min(d))

    def add_box(
        self,
        centre: FloatArray,
        forward: FloatArray,
        length: float,
        depth: float,
        ground_y: float,
        height: float,
        kind: str,
        clearance: float,
        top: bool = False,
    ) -> bool:
        """A box standing on the ground: footprint `length` along `forward` (unit xz), `depth`
        across, centre (2,) xz. Dropped (False) when it comes within `clearance` of the path or
        overlaps a box placed before."""
        across = np.array([-forward[1], forward[0]])
        a, b = np.meshgrid(
            np.linspace(-0.5, 0.5, max(2, math.ceil(length / 0.5) + 1)),
            np.linspace(-0.5, 0.5, max(2, math.ceil(depth / 0.5) + 1)),
        )
        pts = centre + np.outer(a.ravel() * length, forward) + np.outer(b.ravel() * depth, across)
        if self.clearance(pts) < clearance:
            return False
        cells = {(int(x), int(z)) for x, z in np.floor(pts).astype(int)}
        if cells & self.occupied:
            return False
        self.occupied |= cells
        hl, hd = length / 2, depth / 2
        xz = [
            centre - hl * forward - hd * across,
            centre + hl * forward - hd * across,
            centre + hl * forward + hd * across,
            centre - hl * forward + hd * across,
        ]
        top_y = ground_y - height
        below = 0.2 if kind == "car" else 2.0  # metres sunk into the ground, for its slope
        k = _KINDS.index(kind)
        for i in range(4):
            e0, e1 = xz[i], xz[(i + 1) % 4]
            # seen from outside, s runs along the edge (right) and t down (+y, KITTI's down);
            # the footprint corners run so that s x t points into the box
            axis_s = np.array([e1[0] - e0[0], 0.0, e1[1] - e0[1]])
            size = float(np.linalg.norm(axis_s))
            axis_s /= size
            normal = np.cross(axis_s, [0.0, 1.0, 0.0])
            inward = np.array([centre[0] - e0[0], 0.0, centre[1] - e0[1]])
            if normal @ inward < 0:  # footprint runs the other way round: swap the ends
                e0, e1 = e1, e0
                axis_s = -axis_s
            origin = np.array([e0[0], top_y, e0[1]])
            self.rows.append((origin, axis_s, np.array([0.0, 1.0, 0.0]), size, height + below, k))
        if top:  # seen from above: s along forward, t toward -across; s x t = +y (into the box)
            c0 = xz[3]
            origin = np.array([c0[0], top_y, c0[1]])
            fwd3 = np.array([forward[0], 0.0, forward[1]])
            acr3 = np.array([-across[0], 0.0, -across[1]])
            self.rows.append((origin, fwd3, acr3, length, depth, k))
        return True


def _resample(path_xz: FloatArray, step: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Path points every `step` metres of arc length: (M, 2) xz, (M, 2) unit tangents, (M,) arc."""
    seg = np.linalg.norm(np.diff(path_xz, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1], step)
    xz = np.stack([np.interp(s, arc, path_xz[:, 0]), np.interp(s, arc, path_xz[:, 1])], axis=1)
    tangent = np.gradient(xz, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return xz, tangent, s


def _ground_height(path: FloatArray, camera_height: float, xz: FloatArray) -> FloatArray:
    """(K,) ground y at horizontal points (K, 2): camera_height below a weighted mean height of
    all path points, weights (d^2 + (4 m)^2)^-3 of their distances d: a smooth surface that
    flat tiles follow, even between streets of different heights.

    Where the path passes a place twice at heights that disagree (ground-truth revisits differ
    by up to a metre) the ground lies between them.
    """
    out = np.empty(len(xz))
    p = path[:, [0, 2]]
    for i0 in range(0, len(xz), 512):
        chunk = xz[i0 : i0 + 512]
        d2 = ((chunk[:, None, :] - p[None]) ** 2).sum(axis=2)
        w = (d2 / 16.0 + 1.0) ** -3
        out[i0 : i0 + 512] = (w @ path[:, 1]) / w.sum(axis=1)
    return out + camera_height


def _ground_tiles(builder: _Builder, path: FloatArray, camera_height: float) -> None:
    """Tiles of a GROUND_TILE grid within GROUND_REACH of the path, tilted to the road height."""
    g = GROUND_TILE
    cells = set()
    reach = GROUND_REACH + g
    for x, z in path[:: max(1, len(path) // 4000), [0, 2]]:
        for i in range(math.floor((x - reach) / g), math.floor((x + reach) / g) + 1):
            for j in range(math.floor((z - reach) / g), math.floor((z + reach) / g) + 1):
                cells.add((i, j))
    cells_arr = np.array(sorted(cells), dtype=np.float64).reshape(-1, 2)
    centre_d, _ = builder.tree.query((cells_arr + 0.5) * g)
    cells_arr = cells_arr[centre_d <= GROUND_REACH + 0.75 * g]
    # corner heights, shared by neighbouring cells; each cell is two triangles, so the ground is
    # a continuous surface through them. Both triangles are seen from above (from -y) with
    # s x t = +y pointing into the ground; the second one's texture is the first one's turned
    # by 180 degrees, so the cell's texture runs on across the diagonal.
    steps = ((0, 0), (1, 0), (0, 1), (1, 1))
    corners = np.unique(np.concatenate([cells_arr + d for d in steps]), axis=0)
    heights = dict(
        zip(map(tuple, corners), _ground_height(path, camera_height, corners * g), strict=True)
    )
    k = _KINDS.index("ground")
    for i, j in cells_arr:
        a = np.array([i * g, heights[(i, j)], j * g])
        b = np.array([(i + 1) * g, heights[(i + 1, j)], j * g])
        c = np.array([i * g, heights[(i, j + 1)], (j + 1) * g])
        d = b + c - a  # (i + 1, j + 1) of the first triangle's parallelogram
        d[1] = heights[(i + 1, j + 1)]
        for origin, to_s, to_t in ((a, c, b), (d, b, c)):
            axis_s, axis_t = to_s - origin, to_t - origin
            size_s, size_t = float(np.linalg.norm(axis_s)), float(np.linalg.norm(axis_t))
            builder.rows.append((origin, axis_s / size_s, axis_t / size_t, size_s, size_t, k))


def _roadside(
    builder: _Builder, path: FloatArray, camera_height: float, rng: np.random.Generator
) -> None:
    """Parked cars first (nearest the road), then buildings, then the far blocks."""
    xz, tangent, _ = _resample(path[:, [0, 2]], 1.0)
    ground = _ground_height(path, camera_height, xz)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    m = len(xz)

    def place(
        at: int, side: int, offset: float, length: float, depth: float, height: float, kind: str
    ) -> bool:
        centre = xz[at] + side * offset * normal[at]
        clear = MIN_CLEARANCE + (0.1 if kind == "car" else 1.0 if kind == "building" else 15.0)
        return builder.add_box(
            centre, tangent[at], length, depth, ground[at], height, kind, clear, top=kind == "car"
        )

    for side in (-1, 1):
        a = int(rng.integers(0, 20))
        while a < m:
            if rng.random() < 0.5:
                place(a, side, 3.5, *_CAR, "car")
            a += int(rng.integers(8, 40))
    for side in (-1, 1):
        a = 0
        while a < m:
            length = float(rng.uniform(8.0, 25.0))
            depth = float(rng.uniform(8.0, 16.0))
            setback = float(rng.uniform(4.0, 15.0))
            height = float(rng.uniform(6.0, 18.0))
            at = min(m - 1, a + int(length / 2))
            place(at, side, setback + depth / 2, length, depth, height, "building")
            gap = rng.uniform(3.0, 12.0) if rng.random() < 0.35 else rng.uniform(0.0, 1.5)
            a += int(math.ceil(length + gap))
    for side in (-1, 1):
        a = int(rng.integers(0, 30))
        while a < m:
            length = float(rng.uniform(12.0, 35.0))
            depth = float(rng.uniform(10.0, 25.0))
            offset = float(rng.uniform(25.0, 80.0))
            height = float(rng.uniform(15.0, 40.0))
            place(a, side, offset + depth / 2, length, depth, height, "far")
            a += int(rng.uniform(15.0, 45.0))


@functools.lru_cache(maxsize=2)
def street_plan(poses_file: str, camera_height: float, seed: int) -> StreetPlan:
    """The street around every pose of `poses_file` (KITTI format), seeded.

    Raises:
        OSError, ValueError: the poses file cannot be read.
    """
    path = load_kitti_poses(poses_file)[:, :3, 3]
    rng = np.random.default_rng([seed, 11])
    builder = _Builder(path[:, [0, 2]])
    _ground_tiles(builder, path, camera_height)  # first: the two triangles of a cell are 2i, 2i+1
    _roadside(builder, path, camera_height, rng)
    origin, axis_s, axis_t, size_s, size_t, kind = (
        np.array(c) for c in zip(*builder.rows, strict=True)
    )
    corners = np.stack(
        [
            origin,
            origin + size_s[:, None] * axis_s,
            origin + size_s[:, None] * axis_s + size_t[:, None] * axis_t,
            origin + size_t[:, None] * axis_t,
        ],
        axis=1,
    )
    plan = StreetPlan(origin, axis_s, axis_t, size_s, size_t, kind, corners, path)
    logger.info(
        "street: %d ground tiles, %d building, %d far and %d car faces",
        *(plan.count(k) for k in _KINDS),
    )
    return plan


@functools.lru_cache(maxsize=768)
def _quad(poses_file: str, camera_height: float, seed: int, index: int) -> Quad:
    """Quad `index` of the plan with its texture, seeded by the index alone."""
    plan = street_plan(poses_file, camera_height, seed)
    kind = _KINDS[int(plan.kind[index])]
    texel = FAR_TEXEL if kind == "far" else NEAR_TEXEL
    w = max(2, math.ceil(plan.size_s[index] / texel))
    h = max(2, math.ceil(plan.size_t[index] / texel))
    if kind == "ground" and index % 2 == 1:  # the cell's second triangle
        tex = np.ascontiguousarray(
            np.rot90(_quad(poses_file, camera_height, seed, index - 1).pyramid[0], 2)
        )
    else:
        rng = np.random.default_rng([seed, 13, index])
        tex = make_texture(rng, h, w, texel / _FEATURE_SCALE[kind])
    mask = None
    if kind == "ground":  # a triangle: s / size_s + t / size_t <= 1, grown by 1.5 texels
        h, w = tex.shape
        cols, rows = (np.arange(w) + 0.5) * texel, (np.arange(h) + 0.5) * texel
        grow = 1.5 * texel
        inside = rows[:, None] / plan.size_t[index] + cols[None, :] / plan.size_s[index]
        mask = np.where(inside <= 1.0 + grow / min(plan.size_s[index], plan.size_t[index]), 255, 0)
        mask = mask.astype(np.uint8)
    return Quad(
        plan.origin[index],
        plan.axis_s[index],
        plan.axis_t[index],
        float(plan.size_s[index]),
        float(plan.size_t[index]),
        texture_pyramid(tex),
        bounded=True,
        texel_size=texel,
        mask=mask,
    )


def visible_quads(
    plan: StreetPlan, cam: PinholeCamera, world_from_cam: np.ndarray
) -> NDArray[np.intp]:
    """Indices of the quads facing the camera and (conservatively) inside its view, nearest first.

    A quad is kept when its front faces the camera, it is within its kind's reach (`_REACH`) and
    its corners, clipped to z >= 0.05 m, have an image bounding box that meets the image.
    """
    T = np.asarray(world_from_cam, dtype=np.float64)
    R, c = T[:3, :3], T[:3, 3]
    normal = np.cross(plan.axis_s, plan.axis_t)
    front = np.einsum("ij,ij->i", normal, plan.origin - c) > 1e-9
    pc = (plan.corners - c) @ R  # (Q, 4, 3) corners in the camera frame
    z = pc[..., 2]
    ahead = z.max(axis=1) > 0.05
    straddle = z.min(axis=1) <= 0.05
    with np.errstate(divide="ignore", invalid="ignore"):
        u = pc[..., 0] / z * cam.fx + cam.cx
        v = pc[..., 1] / z * cam.fy + cam.cy
    in_view = (
        (u.max(axis=1) >= 0)
        & (u.min(axis=1) <= cam.width)
        & (v.max(axis=1) >= 0)
        & (v.min(axis=1) <= cam.height)
    )
    centre = plan.corners.mean(axis=1)
    half_diagonal = 0.5 * np.hypot(plan.size_s, plan.size_t)
    dist = np.linalg.norm(centre - c, axis=1)
    reach = np.array([_REACH[k] for k in _KINDS])[plan.kind]
    keep = front & ahead & (straddle | in_view) & (dist - half_diagonal <= reach)
    idx = np.flatnonzero(keep)
    return idx[np.argsort(dist[idx], kind="stable")]


def street_scene(
    poses_file: str,
    camera_height: float,
    seed: int,
    cam: PinholeCamera,
    world_from_cam: np.ndarray,
) -> TexturedScene:
    """The street's textured quads in the view of one camera pose (world_from_cam (4, 4))."""
    plan = street_plan(poses_file, camera_height, seed)
    quads = tuple(
        _quad(poses_file, camera_height, seed, int(i))
        for i in visible_quads(plan, cam, world_from_cam)
    )
    return TexturedScene(quads, NEAR_TEXEL, np.zeros((0, 4)), background=SKY_GREY)
