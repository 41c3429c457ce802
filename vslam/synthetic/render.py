"""Rendered synthetic stereo image sequences with exact ground truth.

The public entry points: render images, depth maps and stereo frames of the textured room
(`vslam.synthetic.room`) or street (`vslam.synthetic.street`), rasterised by
`vslam.synthetic.raster`, along the camera path of a
`RenderConfig` (`vslam.synthetic.rig`), with a mild Gaussian "optics" blur and seeded Gaussian
sensor noise applied last, and write a whole sequence in the project's folder format.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from vslam.geometry.se3 import quat_xyzw_from_matrix
from vslam.synthetic.movers import LABELS_DIR, mover_quads, mover_tracks, write_movers
from vslam.synthetic.raster import rasterise
from vslam.synthetic.rig import RenderConfig, right_camera_pose, stereo_camera, trajectory
from vslam.synthetic.room import TexturedScene, build_scene
from vslam.synthetic.street import street_scene
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = [
    "RenderConfig",
    "cached_sequence",
    "render_depth",
    "render_frame",
    "render_frames",
    "render_image",
    "render_labels",
    "render_stereo_pair",
    "right_camera_pose",
    "stereo_camera",
    "trajectory",
    "write_sequence",
]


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


def _scene(config: RenderConfig, world_from_cam: np.ndarray) -> TexturedScene:
    """The quads to rasterise for one camera pose: the whole room, or the street in view."""
    if config.scene == "street":
        assert config.poses_file is not None
        cam = stereo_camera(config).left
        return street_scene(
            config.poses_file, config.camera_height, config.seed, cam, world_from_cam
        )
    return build_scene(config)


def render_image(
    config: RenderConfig,
    world_from_cam: np.ndarray,
    rng: np.random.Generator | None = None,
    frame_index: int = 0,
) -> NDArray[np.uint8]:
    """Render one (H, W) uint8 image from a camera pose with the intrinsics of `config`.

    Args:
        world_from_cam: (4, 4) pose of an OpenCV camera.
        rng: noise generator; None renders without sensor noise.
        frame_index: the frame whose movers are drawn (none without movers).
    """
    image, _ = rasterise(
        _scene(config, world_from_cam),
        stereo_camera(config).left,
        world_from_cam,
        dynamic=mover_quads(config, frame_index),
    )
    assert image is not None
    return _finish(image, config, rng)


def render_depth(
    config: RenderConfig, world_from_cam: np.ndarray, frame_index: int = 0
) -> FloatArray:
    """Exact z-depth (H, W) float64, metres, at every pixel centre (inf where nothing is hit),
    movers of frame `frame_index` included."""
    _, inv = rasterise(
        _scene(config, world_from_cam),
        stereo_camera(config).left,
        world_from_cam,
        with_image=False,
        dynamic=mover_quads(config, frame_index),
    )
    inv64 = inv.astype(np.float64)
    with np.errstate(divide="ignore"):
        return np.where(inv64 > 0, 1.0 / inv64, np.inf)


def render_labels(config: RenderConfig, index: int, side: int = 0) -> NDArray[np.int32]:
    """(H, W) int32 object id seen at each pixel of frame `index`: 0 for the static scene, k
    for mover k (`vslam.synthetic.movers`); side 0 is the left camera, 1 the right one.

    Raises:
        ValueError: side is neither 0 nor 1.
    """
    if side not in (0, 1):
        raise ValueError(f"side must be 0 (left) or 1 (right), got {side}")
    _, poses = trajectory(config)
    T = poses[index] if side == 0 else right_camera_pose(poses[index], config.baseline)
    labels = np.zeros((config.height, config.width), np.int32)
    rasterise(
        _scene(config, T),
        stereo_camera(config).left,
        T,
        with_image=False,
        dynamic=mover_quads(config, index),
        labels=labels,
    )
    return labels


def _noise_rng(config: RenderConfig, frame_index: int, side: int) -> np.random.Generator:
    return np.random.default_rng([config.seed, 2, frame_index, side])


def render_stereo_pair(
    config: RenderConfig, world_from_cam0: np.ndarray, frame_index: int = 0
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """(left, right) (H, W) uint8 images for a left-camera pose; noise seeded by frame_index,
    which also says where the movers are."""
    cam = stereo_camera(config).left
    T1 = right_camera_pose(world_from_cam0, config.baseline)
    dynamic = mover_quads(config, frame_index)
    images = []
    for side, T in enumerate((world_from_cam0, T1)):
        img, _ = rasterise(_scene(config, T), cam, T, dynamic=dynamic)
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
    scene = (
        "a textured street (ground, buildings, far blocks, parked cars) around the poses of "
        f"{config.poses_file}, in that file's world (y down)"
        if config.scene == "street"
        else "textured room with pillars, optionally a central block, world z up"
    )
    return (
        "# Synthetic stereo sequence\n\n"
        f"Rendered by `vslam.synthetic.render.write_sequence` ({scene}; "
        "homography-based ray casting with trilinear mip-mapping, Gaussian optics blur and "
        "seeded Gaussian sensor noise). Images are rectified and undistorted; ground truth is "
        "exact.\n\n"
        "Files: `calib.yaml` (fx, fy, cx, cy in pixels, baseline in metres, width, height, "
        "rate_hz), `left/`, `right/` (lossless 8-bit PNG, `%06d.png`), `times.txt` (seconds, one "
        "per line), `groundtruth.txt` (TUM format `t tx ty tz qx qy qz qw`, pose "
        "world_from_cam0 of the left camera, OpenCV camera axes). The right camera "
        "is the left one translated by +baseline along its own x axis.\n\n"
        + (
            "Movers (independently moving textured boxes): `movers.json` (per frame, per "
            "object: id, world_from_object pose of the box centre, size, velocity, yaw rate, "
            "pixels; read with `vslam.synthetic.movers.read_movers`) and `labels/` (uint8 "
            "object id per left-image pixel, 0 = static; `read_labels`).\n\n"
            if config.movers
            else ""
        )
        + "Reproduce with:\n\n"
        "```python\n"
        "from vslam.synthetic.render import RenderConfig, write_sequence\n"
        f"write_sequence({config!r}, out_dir)\n"
        "```\n\n"
        f"## Configuration\n\n{fields}\n"
    )


def write_sequence(config: RenderConfig, out_dir: Path, progress: bool = False) -> Path:
    """Render the sequence and write it in the project's folder format.

    Layout: `calib.yaml`, `left/000000.png ...`, `right/000000.png ...`, `times.txt`,
    `groundtruth.txt` (TUM, world_from_cam0), `README.md`; with movers also `movers.json`
    (per-frame poses, sizes and velocities, `vslam.synthetic.movers.write_movers`) and
    `labels/000000.png ...` (uint8 mover id per left-image pixel, 0 = static).

    Raises:
        ConfigError: the movers cannot be placed.

    Returns:
        out_dir.
    """
    out_dir = Path(out_dir)
    mover_tracks(config)  # refuses movers that cannot be placed before anything is written
    for side in ("left", "right", LABELS_DIR) if config.movers else ("left", "right"):
        (out_dir / side).mkdir(parents=True, exist_ok=True)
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
    pixels = np.zeros((config.num_frames, config.movers), np.int64)
    for i, (left, right) in enumerate(frames):
        images = [("left", left), ("right", right)]
        if config.movers:
            labels = render_labels(config, i)
            pixels[i] = np.bincount(labels.ravel(), minlength=config.movers + 1)[1:]
            images.append((LABELS_DIR, labels.astype(np.uint8)))
        for side, img in images:
            path = out_dir / side / f"{i:06d}.png"
            if not cv2.imwrite(str(path), img, png):
                raise OSError(f"could not write {path}")
    if config.movers:
        write_movers(config, out_dir, pixels)
        share = pixels.sum(axis=1) / (config.width * config.height)
        logger.info(
            "movers cover %.1f %% of the left image (median), %.1f %% at most",
            100 * np.median(share),
            100 * share.max(),
        )
    logger.info("wrote %s", out_dir)
    return out_dir


def cached_sequence(config: RenderConfig, cache_dir: Path, progress: bool = False) -> Path:
    """The folder-format sequence of `config` under `cache_dir`, rendered only the first time.

    The folder is `cache_dir / "<trajectory>-<digest>"`, the digest hashing every field that
    differs from its default, so a field added later (at its default) keeps existing caches
    valid. A sequence is rendered into a temporary sibling folder and renamed into place when
    complete, so an interrupted render is never reused.

    Returns:
        The sequence folder.
    """
    changed = [
        (f.name, getattr(config, f.name))
        for f in dataclasses.fields(config)
        if getattr(config, f.name) != f.default
    ]
    digest = hashlib.sha256(repr(changed).encode()).hexdigest()[:12]
    cache_dir = Path(cache_dir)
    out = cache_dir / f"{config.trajectory}-{digest}"
    if out.is_dir():
        logger.info("reusing the rendered sequence %s", out)
        return out
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=cache_dir))
    try:
        write_sequence(config, tmp, progress=progress)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out
