"""Landmark-level synthetic scenes with exact ground truth for back-end tests and benchmarks.

`circle_scene` follows GTSAM's SFMdata (cameras on a circle looking at the centre) but at a
realistic size; `trajectory_scene` scatters landmarks along any path (e.g. KITTI 00's ground truth)
for long, open runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.se3 import exp_se3, invert_se3, look_at, transform_points
from vslam.types import FloatArray


@dataclass(frozen=True)
class FrameObservations:
    """What one camera sees.

    Attributes:
        landmark_ids: (K,) int64 indices into `Scene.landmarks`.
        stereo: (K, 3) float64 (uL, uR, v) pixels, noisy (outliers included).
        mono: (K, 2) float64 (u, v) pixels of the left camera, noisy (outliers included).
        is_outlier: (K,) bool, True where the measurement was replaced by a gross outlier.
    """

    landmark_ids: NDArray[np.int64]
    stereo: FloatArray
    mono: FloatArray
    is_outlier: NDArray[np.bool_]


@dataclass(frozen=True)
class Scene:
    """A synthetic scene.

    Attributes:
        camera: rectified stereo camera (the left camera is the monocular one).
        world_from_cam: (N, 4, 4) float64 true poses.
        landmarks: (M, 3) float64 true positions, metres, world frame.
        frames: N per-camera observations.
    """

    camera: StereoCamera
    world_from_cam: FloatArray
    landmarks: FloatArray
    frames: list[FrameObservations] = field(repr=False)

    @property
    def num_observations(self) -> int:
        return sum(len(f.landmark_ids) for f in self.frames)


def default_camera(width: int = 640, height: int = 480, baseline: float = 0.5) -> StereoCamera:
    """A 640x480 camera with a ~70 degree horizontal field of view."""
    return StereoCamera(
        PinholeCamera(
            fx=450.0, fy=450.0, cx=width / 2 - 0.5, cy=height / 2 - 0.5, width=width, height=height
        ),
        baseline=baseline,
    )


def kitti_like_camera() -> StereoCamera:
    """The rectified KITTI odometry cam0/cam1 pair (1226x370, 0.537 m baseline)."""
    return StereoCamera(PinholeCamera(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370), 0.5372)


def _observe(
    camera: StereoCamera,
    world_from_cam: FloatArray,
    landmarks: FloatArray,
    normals: FloatArray | None,
    max_view_angle_deg: float | FloatArray,
    max_range: float,
    min_disparity: float,
    pixel_noise: float,
    outlier_fraction: float,
    rng: np.random.Generator,
) -> list[FrameObservations]:
    frames: list[FrameObservations] = []
    # Outliers draw from their own stream so the same seed gives the same noise with or without.
    rng_outliers = np.random.default_rng(rng.integers(2**63))
    cams_from_world = invert_se3(world_from_cam)
    for cam_from_world, w_from_c in zip(cams_from_world, world_from_cam, strict=True):
        p_cam = transform_points(cam_from_world, landmarks)
        z = p_cam[:, 2]
        visible = (z > 0.1) & (np.linalg.norm(p_cam, axis=1) < max_range)
        meas = np.full((len(landmarks), 3), np.nan)
        meas[visible] = camera.project(p_cam[visible])
        with np.errstate(invalid="ignore"):
            visible &= camera.left.in_image(meas[:, [0, 2]], margin=2.0)
            visible &= (meas[:, 1] >= 2.0) & (meas[:, 0] - meas[:, 1] >= min_disparity)
        if normals is not None:
            # Descriptors only match within a limited change of viewpoint: a surface point is seen
            # when the ray to the camera is within max_view_angle_deg of its normal.
            to_cam = w_from_c[:3, 3] - landmarks
            cos_view = np.einsum("ij,ij->i", normals, to_cam) / np.linalg.norm(to_cam, axis=1)
            visible &= cos_view > np.cos(np.radians(max_view_angle_deg))
        ids = np.flatnonzero(visible).astype(np.int64)
        clean = meas[ids]
        k = len(ids)
        noise = rng.normal(0.0, pixel_noise, size=(k, 3)) if pixel_noise > 0 else np.zeros((k, 3))
        stereo = clean + noise
        mono = stereo[:, [0, 2]].copy()
        is_outlier = rng_outliers.random(k) < outlier_fraction
        n_out = int(is_outlier.sum())
        if n_out:
            w, h = camera.width, camera.height
            u = rng_outliers.uniform(0, w - 1, n_out)
            v = rng_outliers.uniform(0, h - 1, n_out)
            d = rng_outliers.uniform(1.0, 60.0, n_out)
            stereo[is_outlier] = np.stack([u, u - d, v], axis=1)
            mono[is_outlier] = np.stack([u, v], axis=1)
        frames.append(FrameObservations(ids, stereo, mono, is_outlier))
    return frames


def circle_scene(
    num_cameras: int = 100,
    num_landmarks: int = 2000,
    radius: float = 10.0,
    helix_height: float = 0.0,
    turns: float = 1.0,
    pixel_noise: float = 0.0,
    outlier_fraction: float = 0.0,
    max_range: float = 40.0,
    max_view_angle_deg: float = 60.0,
    camera: StereoCamera | None = None,
    seed: int = 0,
) -> Scene:
    """Cameras on a circle (or helix) around the origin, all looking at the centre.

    Landmarks lie on the surfaces of a few objects around the centre: a cylinder (radius 3 m),
    a box, and a ground disc, so every camera sees a few hundred of them from one side only.

    Args:
        num_cameras: N cameras evenly spaced over one revolution.
        num_landmarks: M landmarks.
        radius: camera circle radius, metres.
        helix_height: total rise of the camera path, metres (0 = circle).
        turns: revolutions the N cameras cover (more turns = revisits at the same spacing).
        pixel_noise: Gaussian sigma of every measurement component, pixels.
        outlier_fraction: fraction of measurements replaced by uniform random pixels.
        max_range: cameras see landmarks closer than this, metres.
        max_view_angle_deg: a landmark is seen when the ray to the camera is within this angle of
            its surface normal (so each landmark is tracked over a realistic arc of cameras).
        camera: stereo camera; defaults to `default_camera()`.
        seed: seeds every random draw.
    """
    if num_cameras < 2 or num_landmarks < 10:
        raise ValueError("circle_scene needs at least 2 cameras and 10 landmarks")
    rng = np.random.default_rng(seed)
    camera = camera or default_camera()
    n_cyl = num_landmarks // 2
    n_box = num_landmarks // 4
    n_ground = num_landmarks - n_cyl - n_box
    # Cylinder of radius 3 m, height -1.5..1.5 m (z up in the world).
    theta = rng.uniform(0, 2 * np.pi, n_cyl)
    zc = rng.uniform(-1.5, 1.5, n_cyl)
    cyl = np.stack([3.0 * np.cos(theta), 3.0 * np.sin(theta), zc], axis=1)
    cyl_n = np.stack([np.cos(theta), np.sin(theta), np.zeros(n_cyl)], axis=1)
    # Box faces (2 x 2 x 2 m) on top of the cylinder axis, offset to break symmetry.
    face = rng.integers(0, 6, n_box)
    uv = rng.uniform(-1.0, 1.0, (n_box, 2))
    box = np.zeros((n_box, 3))
    box_n = np.zeros((n_box, 3))
    for f in range(6):
        sel = face == f
        axis, sign = f // 2, 1.0 if f % 2 == 0 else -1.0
        others = [a for a in range(3) if a != axis]
        box[sel, axis] = sign
        box[sel, others[0]] = uv[sel, 0]
        box[sel, others[1]] = uv[sel, 1]
        box_n[sel, axis] = sign
    box = box + np.array([0.8, -0.5, 2.6])
    # Ground disc between the object and the cameras.
    r = np.sqrt(rng.uniform(3.5**2, (radius * 0.85) ** 2, n_ground))
    phi = rng.uniform(0, 2 * np.pi, n_ground)
    ground = np.stack([r * np.cos(phi), r * np.sin(phi), np.full(n_ground, -2.0)], axis=1)
    ground_n = np.tile([0.0, 0.0, 1.0], (n_ground, 1))
    landmarks = np.concatenate([cyl, box, ground])
    normals = np.concatenate([cyl_n, box_n, ground_n])

    angles = np.linspace(0, 2 * np.pi * turns, num_cameras, endpoint=False)
    heights = np.linspace(0.0, helix_height, num_cameras) if helix_height else np.zeros(num_cameras)
    poses = np.stack(
        [
            look_at(
                eye=[radius * np.cos(a), radius * np.sin(a), h + 0.5],
                target=[0.0, 0.0, h * 0.5],
                up=[0.0, 0.0, 1.0],
            )
            for a, h in zip(angles, heights, strict=True)
        ]
    )
    # The ground is seen at grazing angles from the cameras; give it a wider limit.
    view_limits = np.concatenate(
        [np.full(n_cyl + n_box, max_view_angle_deg), np.full(n_ground, 75.0)]
    )
    frames = _observe(
        camera,
        poses,
        landmarks,
        normals,
        view_limits,
        max_range,
        0.5,
        pixel_noise,
        outlier_fraction,
        rng,
    )
    return Scene(camera, poses, landmarks, frames)


def trajectory_scene(
    world_from_cam: np.ndarray,
    landmarks_per_metre: float = 8.0,
    corridor_halfwidth: float = 12.0,
    max_range: float = 40.0,
    pixel_noise: float = 1.0,
    outlier_fraction: float = 0.0,
    camera: StereoCamera | None = None,
    seed: int = 0,
) -> Scene:
    """Landmarks scattered along a given camera path (e.g. KITTI 00 ground truth).

    Landmarks are placed on both sides of the path on two "facades" (at 4..corridor_halfwidth m
    lateral offset) and on the road, in the camera frames' OpenCV axes (y down).

    Args:
        world_from_cam: (N, 4, 4) float64 camera poses along the path.
        landmarks_per_metre: landmark density along the path.
        corridor_halfwidth: maximum lateral offset of landmarks, metres.
        max_range: visibility range, metres.
        pixel_noise, outlier_fraction, camera, seed: as in `circle_scene`.
    """
    poses = np.asarray(world_from_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 2:
        raise ValueError(f"world_from_cam must be (N>=2, 4, 4), got {poses.shape}")
    rng = np.random.default_rng(seed)
    camera = camera or kitti_like_camera()
    positions = poses[:, :3, 3]
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(steps)])
    total = cum[-1]
    m = max(int(total * landmarks_per_metre), 10)
    s = rng.uniform(0, total, m)
    idx = np.clip(np.searchsorted(cum, s) - 1, 0, len(poses) - 2)
    frac = np.where(steps[idx] > 0, (s - cum[idx]) / np.maximum(steps[idx], 1e-12), 0.0)
    base = positions[idx] + frac[:, None] * (positions[idx + 1] - positions[idx])
    R = poses[idx, :3, :3]
    side = np.where(rng.random(m) < 0.5, -1.0, 1.0)
    lateral = side * rng.uniform(4.0, corridor_halfwidth, m)
    vertical = rng.uniform(-6.0, 1.5, m)  # y down: negative is above the camera
    forward = rng.uniform(-2.0, 2.0, m)
    offsets_cam = np.stack([lateral, vertical, forward], axis=1)
    landmarks = base + np.einsum("nij,nj->ni", R, offsets_cam)
    frames = _observe(
        camera, poses, landmarks, None, 90.0, max_range, 1.0, pixel_noise, outlier_fraction, rng
    )
    return Scene(camera, poses, landmarks, frames)


def load_kitti_poses(path: str) -> FloatArray:
    """(N, 4, 4) world_from_cam0 from a KITTI pose file (12 numbers per line, row-major 3x4)."""
    data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if data.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers per line, got {data.shape[1]}")
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :] = data.reshape(-1, 3, 4)
    return poses


def perturb_poses(
    world_from_cam: np.ndarray,
    sigma_rot: float,
    sigma_trans: float,
    seed: int = 0,
    keep_first: int = 1,
) -> FloatArray:
    """Poses with random right-multiplied perturbations (rad, m), seeded.

    The first `keep_first` poses are kept exact (1 fixes the gauge; 2 also fixes monocular scale).
    """
    rng = np.random.default_rng(seed)
    out = np.array(world_from_cam, dtype=np.float64, copy=True)
    for i in range(len(out)):
        if i < keep_first:
            continue
        xi = np.concatenate([rng.normal(0, sigma_rot, 3), rng.normal(0, sigma_trans, 3)])
        out[i] = out[i] @ exp_se3(xi)
    return out
