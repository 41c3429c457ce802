"""The textured room a synthetic sequence is rendered from, built once per scene and cached.

The scene is a closed, textured room (4 walls, floor, ceiling) with optional floor-to-ceiling
pillars and an optional floor-to-ceiling block at the room centre (for a loop around it), all
planar quads. Each quad carries a seeded procedural texture (multi-scale noise,
random rectangles, discs, polygons and strokes of random grey levels: rich in corners, never
periodic) stored as a mip-map pyramid. Axes as in `vslam.synthetic.rig`.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.synthetic.rig import MOVER_FIELDS, RenderConfig, path_xy
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = ["Quad", "TexturedScene", "build_scene", "make_texture", "texture_pyramid"]


@dataclass(frozen=True)
class Quad:
    """A textured rectangle: X(s, t) = origin + s * axis_s + t * axis_t, s in [0, size_s] m.

    Seen from the front, axis_s points right and axis_t down in the image (like image x, y), so
    the normal axis_s x axis_t points away from the viewer; back faces are culled.
    `bounded` False means the quad may be treated as an infinite plane (room walls: from inside a
    convex room the nearest plane hit is always on the real wall). `texel_size` (metres per
    level-0 texel) overrides the scene's for this quad, and `mask` (uint8, the shape of the
    level-0 texture, 0 outside) cuts a bounded quad to a shape, e.g. a triangle.
    """

    origin: FloatArray
    axis_s: FloatArray
    axis_t: FloatArray
    size_s: float
    size_t: float
    pyramid: tuple[NDArray[np.uint8], ...]
    bounded: bool
    texel_size: float | None = None
    mask: NDArray[np.uint8] | None = None

    @property
    def normal(self) -> FloatArray:
        return np.cross(self.axis_s, self.axis_t)


@dataclass(frozen=True)
class TexturedScene:
    """The quads of the room, its pillars and its block; texel_size is metres per level-0 texel,
    background the grey level where no quad is hit."""

    quads: tuple[Quad, ...]
    texel_size: float
    pillars: FloatArray  # (P, 4): centre x, centre y, half size x, half size y
    background: float = 0.0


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


def make_texture(rng: np.random.Generator, h: int, w: int, texel_size: float) -> np.ndarray:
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


def texture_pyramid(tex: np.ndarray) -> tuple[NDArray[np.uint8], ...]:
    """Mip-map levels by cv2.pyrDown: level-k texel i has its centre at level-0 coordinate i*2^k."""
    levels = [tex]
    while min(levels[-1].shape) >= 16 and len(levels) < 9:
        levels.append(cv2.pyrDown(levels[-1]))
    return tuple(levels)


def _box_faces(
    cx: float, cy: float, hx: float, hy: float, height: float, top: bool = False
) -> list[tuple[tuple[float, float, float], FloatArray, FloatArray, float, float]]:
    """(origin, axis_s, axis_t, size_s, size_t) of the 4 outward side faces of a box standing
    on z = 0 (floor-to-ceiling when `height` is the room's), and its top face if `top`."""
    ex, ey, ez = np.eye(3)
    faces = [
        ((cx - hx, cy - hy, height), ex, -ez, 2 * hx, height),  # face y = cy - hy, normal -y
        ((cx + hx, cy + hy, height), -ex, -ez, 2 * hx, height),  # face y = cy + hy, normal +y
        ((cx + hx, cy - hy, height), ey, -ez, 2 * hy, height),  # face x = cx + hx, normal +x
        ((cx - hx, cy + hy, height), -ey, -ez, 2 * hy, height),  # face x = cx - hx, normal -x
    ]
    if top:  # seen from above, like the floor
        faces.append(((cx - hx, cy + hy, height), ex, -ey, 2 * hx, 2 * hy))
    return faces


def _textured_quad(
    rng: np.random.Generator,
    origin: np.ndarray,
    axis_s: np.ndarray,
    axis_t: np.ndarray,
    size_s: float,
    size_t: float,
    texel_size: float,
    bounded: bool,
) -> Quad:
    w = max(2, math.ceil(size_s / texel_size))
    h = max(2, math.ceil(size_t / texel_size))
    tex = make_texture(rng, h, w, texel_size)
    return Quad(
        np.asarray(origin, np.float64),
        np.asarray(axis_s, np.float64),
        np.asarray(axis_t, np.float64),
        float(size_s),
        float(size_t),
        texture_pyramid(tex),
        bounded,
    )


def _place_pillars(config: RenderConfig, rng: np.random.Generator) -> FloatArray:
    """(P, 4) pillars (cx, cy, half x, half y) at least 1.6 m from the camera path, 0.6 m from the
    walls and 0.5 m from the block."""
    path = path_xy(config, np.linspace(0.0, 1.0, 361))
    block_half = np.asarray(config.block_size, dtype=np.float64) / 2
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
        gap = np.abs(c) - (block_half + [hx, hy])
        if block_half.any() and gap.max() < 0.5:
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
        **{name: getattr(RenderConfig, name) for name in MOVER_FIELDS},
    )


@functools.lru_cache(maxsize=4)
def _build_scene_cached(key: RenderConfig) -> TexturedScene:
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
        for k, (o, a, b, ls, lt) in enumerate(_box_faces(cx, cy, hx, hy, sz)):
            quad_rng = np.random.default_rng([key.seed, 1000 + 10 * j + k])
            quads.append(_textured_quad(quad_rng, o, a, b, ls, lt, tau, bounded=True))
    bx, by = key.block_size
    if bx > 0:
        for k, (o, a, b, ls, lt) in enumerate(_box_faces(0.0, 0.0, bx / 2, by / 2, sz)):
            quad_rng = np.random.default_rng([key.seed, 500 + k])
            quads.append(_textured_quad(quad_rng, o, a, b, ls, lt, tau, bounded=True))
    logger.debug("built scene: %d quads, %d pillars", len(quads), len(pillars))
    return TexturedScene(tuple(quads), tau, pillars)


def build_scene(config: RenderConfig) -> TexturedScene:
    """The textured room of `config`, cached by the fields that shape it."""
    return _build_scene_cached(_scene_key(config))
