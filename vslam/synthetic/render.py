"""Rendered synthetic stereo image sequences with exact ground truth.

The scene is a closed, textured room (4 walls, floor, ceiling) with optional floor-to-ceiling
pillars, all planar quads. Each quad carries a seeded procedural texture (multi-scale noise,
random rectangles, discs, polygons and strokes of random grey levels: rich in corners, never
periodic) stored as a mip-map pyramid.

Rendering maps every quad into the image with its plane-to-image homography
(`cv2.warpPerspective`), with trilinear mip-mapping chosen from the homography's Jacobian, and
resolves visibility with a per-pixel inverse-depth z-buffer (inverse depth of a plane is affine in
pixel coordinates, so the depth is exact at every pixel centre). A mild Gaussian "optics" blur and
seeded Gaussian sensor noise are applied last.

Conventions: world z is up, the room spans x, y in [-L/2, L/2] and z in [0, H]; cameras use
OpenCV axes (x right, y down, z forward); pixel centres are at integer coordinates. The right
camera is the left one translated by +baseline along its own x axis:
`world_from_cam1 = world_from_cam0 @ T(+b, 0, 0)`.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from vslam.config import Config, ConfigError
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.se3 import look_at, make_se3, quat_xyzw_from_matrix
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = [
    "RenderConfig",
    "render_depth",
    "render_frame",
    "render_frames",
    "render_image",
    "render_stereo_pair",
    "right_camera_pose",
    "stereo_camera",
    "trajectory",
    "write_sequence",
]

_NEAR = 0.05  # metres: near clipping distance used for culling quads
_LOD_STEP = 8  # pixels: grid step of the level-of-detail map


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


# --------------------------------------------------------------------------------------------
# Trajectory
# --------------------------------------------------------------------------------------------


def _rot_z_cam(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return make_se3(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))


def _poses_at(config: RenderConfig, phase: FloatArray) -> FloatArray:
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
    return timestamps, _poses_at(config, phase)


# --------------------------------------------------------------------------------------------
# Scene and textures
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Quad:
    """A textured rectangle: X(s, t) = origin + s * axis_s + t * axis_t, s in [0, size_s] m.

    Seen from the front, axis_s points right and axis_t down in the image (like image x, y), so
    the normal axis_s x axis_t points away from the viewer; back faces are culled.
    `bounded` False means the quad may be treated as an infinite plane (room walls: from inside a
    convex room the nearest plane hit is always on the real wall).
    """

    origin: FloatArray
    axis_s: FloatArray
    axis_t: FloatArray
    size_s: float
    size_t: float
    pyramid: tuple[NDArray[np.uint8], ...]
    bounded: bool

    @property
    def normal(self) -> FloatArray:
        return np.cross(self.axis_s, self.axis_t)


@dataclass(frozen=True)
class _TexturedScene:
    quads: tuple[_Quad, ...]
    texel_size: float
    pillars: FloatArray  # (P, 4): centre x, centre y, half size x, half size y


def _noise_octaves(rng: np.random.Generator, h: int, w: int, cells: list[int]) -> np.ndarray:
    """(h, w) float32 sum of smooth random fields with the given cell sizes (texels), std 1."""
    out = np.zeros((h, w), np.float32)
    for cell in cells:
        small = rng.standard_normal((h // cell + 3, w // cell + 3)).astype(np.float32)
        big = cv2.resize(
            small, ((w // cell + 3) * cell, (h // cell + 3) * cell), interpolation=cv2.INTER_CUBIC
        )
        out += big[cell : cell + h, cell : cell + w] * math.sqrt(cell)
    out -= out.mean()
    out /= max(float(out.std()), 1e-6)
    return out


def _make_texture(rng: np.random.Generator, h: int, w: int, texel_size: float) -> np.ndarray:
    """(h, w) uint8 corner-rich, aperiodic texture for a surface of h x w texels."""
    px_per_m = 1.0 / texel_size
    base = 128.0 + 22.0 * _noise_octaves(rng, h, w, [max(2, int(c * px_per_m)) for c in (0.8, 0.2)])
    tex = np.clip(base, 0, 255).astype(np.uint8)

    area = h * w * texel_size**2
    n_shapes = int(70.0 * area) + 8
    # log-uniform sizes 3 cm .. 60 cm, painted largest first so small shapes sit on large ones
    sizes = np.sort(np.exp(rng.uniform(math.log(0.03), math.log(0.6), n_shapes)))[::-1] * px_per_m
    kinds = rng.integers(0, 6, n_shapes)
    centres = rng.uniform([0, 0], [w, h], (n_shapes, 2))
    greys = rng.integers(0, 256, n_shapes)
    angles = rng.uniform(0, math.pi, n_shapes)
    aspects = np.exp(rng.uniform(-0.9, 0.9, n_shapes))
    shift = 4  # sub-texel precision bits for cv2 drawing
    scale = 1 << shift
    for size, kind, (x, y), grey, ang, asp in zip(
        sizes, kinds, centres, greys, angles, aspects, strict=True
    ):
        g = int(grey)
        hs = size / 2.0
        if kind <= 1:  # rotated rectangle
            c, s = math.cos(ang), math.sin(ang)
            a, b = hs * math.sqrt(asp), hs / math.sqrt(asp)
            pts = np.array([[-a, -b], [a, -b], [a, b], [-a, b]]) @ np.array([[c, s], [-s, c]])
            pts = np.round((pts + [x, y]) * scale).astype(np.int32)
            cv2.fillPoly(tex, [pts], g, cv2.LINE_AA, shift)
        elif kind == 2:  # axis-aligned rectangle: sharp L corners
            a, b = hs * math.sqrt(asp), hs / math.sqrt(asp)
            pt1 = (round((x - a) * scale), round((y - b) * scale))
            pt2 = (round((x + a) * scale), round((y + b) * scale))
            cv2.rectangle(tex, pt1, pt2, g, -1, cv2.LINE_AA, shift)
        elif kind == 3:  # disc or ring
            centre = (round(x * scale), round(y * scale))
            thick = -1 if rng.random() < 0.6 else max(2, int(hs * 0.3))
            cv2.circle(tex, centre, round(hs * scale), g, thick, cv2.LINE_AA, shift)
        elif kind == 4:  # random convex-ish polygon (triangle .. hexagon)
            k = int(rng.integers(3, 7))
            phi = np.sort(rng.uniform(0, 2 * math.pi, k))
            rad = hs * rng.uniform(0.5, 1.0, k)
            pts = np.stack([x + rad * np.cos(phi), y + rad * np.sin(phi)], axis=1)
            cv2.fillPoly(tex, [np.round(pts * scale).astype(np.int32)], g, cv2.LINE_AA, shift)
        else:  # thick stroke
            c, s = math.cos(ang), math.sin(ang)
            p1 = (round((x - hs * c) * scale), round((y - hs * s) * scale))
            p2 = (round((x + hs * c) * scale), round((y + hs * s) * scale))
            cv2.line(tex, p1, p2, g, max(2, int(hs * 0.15)), cv2.LINE_AA, shift)

    # low-frequency shading and fine surface grain
    shade = 1.0 + 0.15 * _noise_octaves(rng, h, w, [max(2, int(1.5 * px_per_m))])
    grain = rng.standard_normal((h, w)).astype(np.float32) * 5.0
    out = tex.astype(np.float32) * shade + grain
    return np.clip(out, 0, 255).astype(np.uint8)


def _pyramid(tex: np.ndarray) -> tuple[NDArray[np.uint8], ...]:
    """Mip-map levels by cv2.pyrDown: level-k texel i has its centre at level-0 coordinate i*2^k."""
    levels = [tex]
    while min(levels[-1].shape) >= 16 and len(levels) < 9:
        levels.append(cv2.pyrDown(levels[-1]))
    return tuple(levels)


def _textured_quad(
    rng: np.random.Generator,
    origin: np.ndarray,
    axis_s: np.ndarray,
    axis_t: np.ndarray,
    size_s: float,
    size_t: float,
    texel_size: float,
    bounded: bool,
) -> _Quad:
    w = max(2, math.ceil(size_s / texel_size))
    h = max(2, math.ceil(size_t / texel_size))
    tex = _make_texture(rng, h, w, texel_size)
    return _Quad(
        np.asarray(origin, np.float64),
        np.asarray(axis_s, np.float64),
        np.asarray(axis_t, np.float64),
        float(size_s),
        float(size_t),
        _pyramid(tex),
        bounded,
    )


def _place_pillars(config: RenderConfig, rng: np.random.Generator) -> FloatArray:
    """(P, 4) pillars (cx, cy, half x, half y) at least 1.6 m from the camera path and the walls."""
    path = _poses_at(config, np.linspace(0.0, 1.0, 361))[:, :2, 3]
    sx, sy, _ = config.room_size
    pillars: list[list[float]] = []
    for _ in range(2000):
        if len(pillars) >= config.num_pillars:
            break
        hx, hy = rng.uniform(0.12, 0.25, 2)
        c = rng.uniform(
            [-sx / 2 + 0.6 + hx, -sy / 2 + 0.6 + hy], [sx / 2 - 0.6 - hx, sy / 2 - 0.6 - hy]
        )
        if np.min(np.linalg.norm(path - c, axis=1)) < 1.6 + max(hx, hy):
            continue
        if any(np.hypot(c[0] - p[0], c[1] - p[1]) < 2.0 for p in pillars):
            continue
        pillars.append([c[0], c[1], hx, hy])
    if len(pillars) < config.num_pillars:
        logger.warning("placed only %d of %d pillars", len(pillars), config.num_pillars)
    return np.array(pillars, dtype=np.float64).reshape(-1, 4)


def _scene_key(config: RenderConfig) -> RenderConfig:
    """The config with the fields that do not affect the scene normalised (for caching)."""
    return config.with_(
        width=1,
        height=1,
        fx=1.0,
        fy=1.0,
        cx=None,
        cy=None,
        baseline=1.0,
        num_frames=1,
        rate_hz=1.0,
        blur_sigma=0.0,
        noise_sigma=0.0,
    )


@functools.lru_cache(maxsize=4)
def _build_scene_cached(key: RenderConfig) -> _TexturedScene:
    sx, sy, sz = key.room_size
    tau = key.texel_size
    ex, ey, ez = np.eye(3)
    x0, x1, y0, y1 = -sx / 2, sx / 2, -sy / 2, sy / 2
    rng = np.random.default_rng([key.seed, 7])
    # room: s right and t down as seen from inside (normals point outward); walls read upright
    specs = [
        ((x0, y1, sz), ex, -ez, sx, sz),  # wall y = +L/2, seen from -y
        ((x1, y0, sz), -ex, -ez, sx, sz),  # wall y = -L/2
        ((x1, y1, sz), -ey, -ez, sy, sz),  # wall x = +L/2
        ((x0, y0, sz), ey, -ez, sy, sz),  # wall x = -L/2
        ((x0, y1, 0.0), ex, -ey, sx, sy),  # floor z = 0, seen from above
        ((x0, y0, sz), ex, ey, sx, sy),  # ceiling z = H, seen from below
    ]
    quads = []
    for i, (o, a, b, ls, lt) in enumerate(specs):
        quad_rng = np.random.default_rng([key.seed, 100 + i])
        quads.append(_textured_quad(quad_rng, o, a, b, ls, lt, tau, bounded=False))
    pillars = _place_pillars(key, rng)
    for j, (cx, cy, hx, hy) in enumerate(pillars):
        faces = [
            ((cx - hx, cy - hy, sz), ex, -ez, 2 * hx, sz),  # face y = cy - hy, normal -y
            ((cx + hx, cy + hy, sz), -ex, -ez, 2 * hx, sz),  # face y = cy + hy, normal +y
            ((cx + hx, cy - hy, sz), ey, -ez, 2 * hy, sz),  # face x = cx + hx, normal +x
            ((cx - hx, cy + hy, sz), -ey, -ez, 2 * hy, sz),  # face x = cx - hx, normal -x
        ]
        for k, (o, a, b, ls, lt) in enumerate(faces):
            quad_rng = np.random.default_rng([key.seed, 1000 + 10 * j + k])
            quads.append(_textured_quad(quad_rng, o, a, b, ls, lt, tau, bounded=True))
    logger.debug("built scene: %d quads, %d pillars", len(quads), len(pillars))
    return _TexturedScene(tuple(quads), tau, pillars)


def _build_scene(config: RenderConfig) -> _TexturedScene:
    return _build_scene_cached(_scene_key(config))


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------


def _clip_near(points_cam: FloatArray, near: float) -> FloatArray:
    """Sutherland-Hodgman clip of a convex polygon (K, 3) to z >= near."""
    out = []
    k = points_cam.shape[0]
    for i in range(k):
        p, q = points_cam[i], points_cam[(i + 1) % k]
        pin, qin = p[2] >= near, q[2] >= near
        if pin:
            out.append(p)
        if pin != qin:
            t = (near - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.array(out).reshape(-1, 3)


def _render(
    scene: _TexturedScene, cam: PinholeCamera, world_from_cam: np.ndarray, with_image: bool = True
) -> tuple[NDArray[np.float32] | None, NDArray[np.float32]]:
    """Noise-free render.

    Returns:
        image: (H, W) float32 grey levels (before blur and noise), or None.
        inv_depth: (H, W) float32 1 / z (z-depth along the optical axis, 1/m); 0 where no surface.
    """
    W, H = cam.width, cam.height
    K = cam.K
    T = np.asarray(world_from_cam, dtype=np.float64)
    R, c = T[:3, :3], T[:3, 3]
    best = np.zeros((H, W), np.float32)
    image = np.zeros((H, W), np.float32) if with_image else None
    tau = scene.texel_size
    # texel (level 0) -> plane metres, pixel-centre convention
    M = np.array([[tau, 0.0, 0.5 * tau], [0.0, tau, 0.5 * tau], [0.0, 0.0, 1.0]])
    us = np.arange(W, dtype=np.float64)
    vs = np.arange(H, dtype=np.float64)
    for q in scene.quads:
        n = q.normal
        d_c = float(n @ (q.origin - c))  # signed distance; > 0 when the camera sees the front
        if d_c <= 1e-9:
            continue  # back face or camera on the plane
        corners = np.array(
            [
                q.origin,
                q.origin + q.size_s * q.axis_s,
                q.origin + q.size_s * q.axis_s + q.size_t * q.axis_t,
                q.origin + q.size_t * q.axis_t,
            ]
        )
        poly = _clip_near((corners - c) @ R, _NEAR)
        if poly.shape[0] < 3:
            continue
        uv = poly[:, :2] / poly[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        u0 = max(0, math.floor(uv[:, 0].min()))
        u1 = min(W, math.ceil(uv[:, 0].max()) + 1)
        v0 = max(0, math.floor(uv[:, 1].min()))
        v1 = min(H, math.ceil(uv[:, 1].max()) + 1)
        if u1 <= u0 or v1 <= v0:
            continue
        w_roi, h_roi = u1 - u0, v1 - v0

        # inverse depth is affine in pixels: 1/z = n_c . ((u-cx)/fx, (v-cy)/fy, 1) / d_c
        n_c = R.T @ n
        A = n_c[0] / (cam.fx * d_c)
        B = n_c[1] / (cam.fy * d_c)
        C = (n_c[2] - n_c[0] * cam.cx / cam.fx - n_c[1] * cam.cy / cam.fy) / d_c
        idep = np.add.outer(
            (B * vs[v0:v1] + C).astype(np.float32), (A * us[u0:u1]).astype(np.float32)
        )
        best_roi = best[v0:v1, u0:u1]
        sel = idep > best_roi

        # homography: texture level-0 texel -> image pixel, then image ROI pixel -> texel
        H_tex_to_img = (
            K @ np.column_stack([R.T @ q.axis_s, R.T @ q.axis_t, R.T @ (q.origin - c)]) @ M
        )
        shift = np.array([[1.0, 0.0, u0], [0.0, 1.0, v0], [0.0, 0.0, 1.0]])
        H_roi_to_tex = np.linalg.inv(H_tex_to_img) @ shift
        H_roi_to_tex /= H_roi_to_tex[2, 2] if abs(H_roi_to_tex[2, 2]) > 1e-12 else 1.0

        if q.bounded:
            th, tw = q.pyramid[0].shape
            ones = np.full((th, tw), 255, np.uint8)
            inside = cv2.warpPerspective(
                ones,
                H_roi_to_tex,
                (w_roi, h_roi),
                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            sel &= inside > 0
        if not sel.any():
            continue
        np.copyto(best_roi, idep, where=sel)
        if image is None:
            continue
        val = _sample_mipmapped(q.pyramid, H_roi_to_tex, w_roi, h_roi)
        np.copyto(image[v0:v1, u0:u1], val, where=sel)
    return image, best


def _lod_map(H_roi_to_tex: FloatArray, w_roi: int, h_roi: int) -> NDArray[np.float32]:
    """(h_roi, w_roi) float32 mip level from the homography's Jacobian (texels per pixel)."""
    gw = max(1, -(-w_roi // _LOD_STEP))
    gh = max(1, -(-h_roi // _LOD_STEP))
    gu = (np.arange(gw) + 0.5) * (w_roi / gw) - 0.5
    gv = (np.arange(gh) + 0.5) * (h_roi / gh) - 0.5
    u, v = np.meshgrid(gu, gv)
    h = H_roi_to_tex
    w = h[2, 0] * u + h[2, 1] * v + h[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (h[0, 0] * u + h[0, 1] * v + h[0, 2]) / w
        t = (h[1, 0] * u + h[1, 1] * v + h[1, 2]) / w
        dsdu, dsdv = (h[0, 0] - s * h[2, 0]) / w, (h[0, 1] - s * h[2, 1]) / w
        dtdu, dtdv = (h[1, 0] - t * h[2, 0]) / w, (h[1, 1] - t * h[2, 1]) / w
        # singular values of the 2x2 Jacobian: major/minor texel footprint of one pixel
        a2 = dsdu**2 + dtdu**2 + dsdv**2 + dtdv**2
        det = np.abs(dsdu * dtdv - dsdv * dtdu)
        disc = np.sqrt(np.maximum(a2 * a2 - 4 * det * det, 0.0))
        major = np.sqrt(np.maximum((a2 + disc) / 2, 1e-12))
        minor = np.sqrt(np.maximum((a2 - disc) / 2, 1e-12))
        # geometric-mean footprint, but never minify the major axis by more than 2x
        lod = np.maximum(np.log2(np.sqrt(major * minor)), np.log2(major) - 1.0)
    lod = np.nan_to_num(lod, nan=0.0, posinf=20.0, neginf=0.0).astype(np.float32)
    if lod.shape != (h_roi, w_roi):
        lod = cv2.resize(lod, (w_roi, h_roi), interpolation=cv2.INTER_LINEAR)
    return lod


def _sample_mipmapped(
    pyramid: tuple[NDArray[np.uint8], ...], H_roi_to_tex: FloatArray, w_roi: int, h_roi: int
) -> NDArray[np.float32]:
    """(h_roi, w_roi) float32 trilinear mip-mapped texture lookup through the homography.

    Each level is warped only over the bounding box of the pixels that give it a weight.
    """
    lod = np.clip(_lod_map(H_roi_to_tex, w_roi, h_roi), 0.0, len(pyramid) - 1.0)
    lo, hi = int(np.floor(lod.min())), int(np.ceil(lod.max()))
    if lo == hi:
        scale = np.diag([0.5**lo, 0.5**lo, 1.0])
        return cv2.warpPerspective(
            pyramid[lo],
            scale @ H_roi_to_tex,
            (w_roi, h_roi),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT_101,
        ).astype(np.float32)
    out = np.zeros((h_roi, w_roi), np.float32)
    for level in range(lo, hi + 1):
        weight = np.maximum(np.float32(0.0), 1.0 - np.abs(lod - np.float32(level)))
        rows = np.flatnonzero(weight.any(axis=1))
        cols = np.flatnonzero(weight.any(axis=0))
        if rows.size == 0:
            continue
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        shift = np.array([[1.0, 0.0, c0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])
        scale = np.diag([0.5**level, 0.5**level, 1.0])
        warped = cv2.warpPerspective(
            pyramid[level],
            scale @ H_roi_to_tex @ shift,
            (int(c1 - c0), int(r1 - r0)),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT_101,
        )
        out[r0:r1, c0:c1] += weight[r0:r1, c0:c1] * warped
    return out


def _finish(
    image: NDArray[np.float32], config: RenderConfig, rng: np.random.Generator | None
) -> NDArray[np.uint8]:
    """Optics blur, sensor noise, quantisation to uint8."""
    if config.blur_sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), config.blur_sigma, borderType=cv2.BORDER_REPLICATE)
    if config.noise_sigma > 0 and rng is not None:
        image = image + rng.standard_normal(image.shape, dtype=np.float32) * np.float32(
            config.noise_sigma
        )
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def render_image(
    config: RenderConfig,
    world_from_cam: np.ndarray,
    rng: np.random.Generator | None = None,
) -> NDArray[np.uint8]:
    """Render one (H, W) uint8 image from a camera pose with the intrinsics of `config`.

    Args:
        world_from_cam: (4, 4) pose of an OpenCV camera.
        rng: noise generator; None renders without sensor noise.
    """
    image, _ = _render(_build_scene(config), stereo_camera(config).left, world_from_cam)
    assert image is not None
    return _finish(image, config, rng)


def render_depth(config: RenderConfig, world_from_cam: np.ndarray) -> FloatArray:
    """Exact z-depth (H, W) float64, metres, at every pixel centre (inf where nothing is hit)."""
    _, inv = _render(
        _build_scene(config), stereo_camera(config).left, world_from_cam, with_image=False
    )
    inv64 = inv.astype(np.float64)
    with np.errstate(divide="ignore"):
        return np.where(inv64 > 0, 1.0 / inv64, np.inf)


def _noise_rng(config: RenderConfig, frame_index: int, side: int) -> np.random.Generator:
    return np.random.default_rng([config.seed, 2, frame_index, side])


def render_stereo_pair(
    config: RenderConfig, world_from_cam0: np.ndarray, frame_index: int = 0
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """(left, right) (H, W) uint8 images for a left-camera pose; noise seeded by frame_index."""
    scene = _build_scene(config)
    cam = stereo_camera(config).left
    T1 = right_camera_pose(world_from_cam0, config.baseline)
    images = []
    for side, T in enumerate((world_from_cam0, T1)):
        img, _ = _render(scene, cam, T)
        assert img is not None
        images.append(_finish(img, config, _noise_rng(config, frame_index, side)))
    return images[0], images[1]


def render_frame(config: RenderConfig, index: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """(left, right) uint8 images of frame `index` of the sequence."""
    _, poses = trajectory(config)
    return render_stereo_pair(config, poses[index], index)


def render_frames(config: RenderConfig) -> Iterator[tuple[NDArray[np.uint8], NDArray[np.uint8]]]:
    """Yield (left, right) (H, W) uint8 images for every frame of `trajectory(config)`."""
    _, poses = trajectory(config)
    for i, T in enumerate(poses):
        yield render_stereo_pair(config, T, i)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _readme(config: RenderConfig) -> str:
    fields = "\n".join(
        f"- `{f.name}`: {getattr(config, f.name)!r}" for f in dataclasses.fields(config)
    )
    return (
        "# Synthetic stereo sequence\n\n"
        "Rendered by `vslam.synthetic.render.write_sequence` (textured room with pillars, "
        "homography-based ray casting with trilinear mip-mapping, Gaussian optics blur and "
        "seeded Gaussian sensor noise). Images are rectified and undistorted; ground truth is "
        "exact.\n\n"
        "Files: `calib.yaml` (fx, fy, cx, cy in pixels, baseline in metres, width, height, "
        "rate_hz), `left/`, `right/` (lossless 8-bit PNG, `%06d.png`), `times.txt` (seconds, one "
        "per line), `groundtruth.txt` (TUM format `t tx ty tz qx qy qz qw`, pose "
        "world_from_cam0 of the left camera, OpenCV camera axes, world z up). The right camera "
        "is the left one translated by +baseline along its own x axis.\n\n"
        "Reproduce with:\n\n"
        "```python\n"
        "from vslam.synthetic.render import RenderConfig, write_sequence\n"
        f"write_sequence({config!r}, out_dir)\n"
        "```\n\n"
        f"## Configuration\n\n{fields}\n"
    )


def write_sequence(config: RenderConfig, out_dir: Path, progress: bool = False) -> Path:
    """Render the sequence and write it in the project's folder format.

    Layout: `calib.yaml`, `left/000000.png ...`, `right/000000.png ...`, `times.txt`,
    `groundtruth.txt` (TUM, world_from_cam0), `README.md`.

    Returns:
        out_dir.
    """
    out_dir = Path(out_dir)
    (out_dir / "left").mkdir(parents=True, exist_ok=True)
    (out_dir / "right").mkdir(parents=True, exist_ok=True)
    cam = stereo_camera(config)
    timestamps, poses = trajectory(config)
    calib = {
        "fx": float(cam.left.fx),
        "fy": float(cam.left.fy),
        "cx": float(cam.left.cx),
        "cy": float(cam.left.cy),
        "baseline": float(cam.baseline),
        "width": int(cam.width),
        "height": int(cam.height),
        "rate_hz": float(config.rate_hz),
    }
    (out_dir / "calib.yaml").write_text(yaml.safe_dump(calib, sort_keys=False))
    (out_dir / "times.txt").write_text("".join(f"{t:.9f}\n" for t in timestamps))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T in zip(timestamps, poses, strict=True):
        q = quat_xyzw_from_matrix(T[:3, :3])
        vals = [t, *T[:3, 3], *q]
        lines.append(" ".join(f"{x:.9f}" for x in vals))
    (out_dir / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    (out_dir / "README.md").write_text(_readme(config))

    logger.info(
        "rendering %d stereo frames %dx%d to %s",
        config.num_frames,
        config.width,
        config.height,
        out_dir,
    )
    frames: Iterator[tuple[NDArray[np.uint8], NDArray[np.uint8]]] = render_frames(config)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, total=config.num_frames, desc="render", unit="frame")
    png = [cv2.IMWRITE_PNG_COMPRESSION, 9]
    for i, (left, right) in enumerate(frames):
        for side, img in (("left", left), ("right", right)):
            path = out_dir / side / f"{i:06d}.png"
            if not cv2.imwrite(str(path), img, png):
                raise OSError(f"could not write {path}")
    logger.info("wrote %s", out_dir)
    return out_dir
