"""Pinhole and rectified stereo camera models, vectorised over point arrays.

Conventions: OpenCV camera axes (x right, y down, z forward), pixels with the
origin at the centre of the top-left pixel, metres for 3D quantities.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vslam.types import FloatArray

#: Focal length bounds, as multiples of the larger image side. 0.1x is a 157 degree field of
#: view across that side (2 atan(5)); a rectified pinhole image cannot show much more (a fisheye
#: must be rectified first). 100x is a 0.6 degree telephoto; a longer focal length leaves no
#: parallax to track over a whole image. Real rigs sit near 0.5x..2x (KITTI 0.58x, EuRoC 0.61x).
FOCAL_FACTOR_RANGE: tuple[float, float] = (0.1, 100.0)
#: Stereo baseline bounds, metres. 1 mm is below the smallest stereo modules (phones, endoscopes:
#: a few millimetres); at 700 px focal length it gives 0.7 px of disparity at 1 m, so no depth.
#: 10 m is beyond any rigid rig (cars ~0.5 m, survey rigs a few metres); a value in millimetres
#: given as metres (537.2 for KITTI's 0.5372) lands above it.
BASELINE_RANGE_M: tuple[float, float] = (1e-3, 10.0)


class CalibrationError(ValueError):
    """A calibration value is missing its sense (not finite, not positive, out of range).

    Attributes:
        field: the offending value's name (fx, fy, cx, cy, baseline, width or height).
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _num(value: float) -> str:
    """`value` as typed, without a trailing ".0" (1e+300, 5e-324, -707, 0.5372)."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def _bound(value: float) -> str:
    """A range bound for a message, 6 significant digits (122.6, 122600)."""
    return f"{value:.6g}"


def check_stereo_calibration(
    fx: float, fy: float, cx: float, cy: float, baseline: float, width: int, height: int
) -> None:
    """Check that a rectified stereo calibration makes physical sense, at the door.

    Every input (the CLI's sequence readers, a job's calib.txt / calib.yaml, a live session's
    calibration) goes through this one check, so an absurd value is refused with a message
    naming it before any work starts.

    Args:
        fx, fy: focal lengths, pixels: finite, within FOCAL_FACTOR_RANGE x max(width, height).
        cx, cy: principal point, pixels: inside the image, [-0.5, width - 0.5] x
            [-0.5, height - 0.5] (pixel-centre convention).
        baseline: metres, within BASELINE_RANGE_M.
        width, height: image size, pixels: positive integers.
    Raises:
        CalibrationError: the first value out of range; `field` names it.
    """
    for name, side in (("width", width), ("height", height)):
        ok = isinstance(side, int | np.integer) and not isinstance(side, bool) and side > 0
        if not ok:
            raise CalibrationError(
                name, f"{name} = {side!r} must be a positive whole number of pixels"
            )
    values = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "baseline": baseline}
    for name, value in values.items():
        if isinstance(value, bool) or not np.isfinite(value):
            raise CalibrationError(name, f"{name} = {value!r} is not a finite number")
    for name, unit, why in (
        ("fx", "px", ""),
        ("fy", "px", ""),
        ("baseline", "m", " (the right camera to the right of the left one)"),
    ):
        if values[name] <= 0:
            raise CalibrationError(
                name, f"{name} = {_num(values[name])} {unit} must be positive{why}"
            )
    side = max(int(width), int(height))
    lo, hi = FOCAL_FACTOR_RANGE[0] * side, FOCAL_FACTOR_RANGE[1] * side
    for name in ("fx", "fy"):
        if not lo <= values[name] <= hi:
            raise CalibrationError(
                name,
                f"{name} = {_num(values[name])} px is outside {_bound(FOCAL_FACTOR_RANGE[0])} "
                f"to {_bound(FOCAL_FACTOR_RANGE[1])} times the larger image side ({_bound(lo)} "
                f"to {_bound(hi)} px for {width}x{height})",
            )
    for name, size in (("cx", width), ("cy", height)):
        if not -0.5 <= values[name] <= size - 0.5:
            raise CalibrationError(
                name,
                f"{name} = {_num(values[name])} px is outside the image (-0.5 to "
                f"{_bound(size - 0.5)} px)",
            )
    b_lo, b_hi = BASELINE_RANGE_M
    if not b_lo <= baseline <= b_hi:
        hint = " (metres, not millimetres?)" if baseline > b_hi else ""
        raise CalibrationError(
            "baseline",
            f"baseline = {_num(baseline)} m is outside {_bound(b_lo)} to {_bound(b_hi)} m{hint}",
        )


def _as_points(points: np.ndarray, dim: int, name: str) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {arr.shape}")
    return arr


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics with optional OpenCV distortion coefficients.

    Attributes:
        fx, fy: focal lengths, pixels.
        cx, cy: principal point, pixels.
        width, height: image size, pixels (0 when unknown).
        dist: OpenCV distortion (k1, k2, p1, p2[, k3...]); empty for none.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0
    dist: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise ValueError(f"camera {name} must be finite, got {value}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width < 0 or self.height < 0:
            raise ValueError(f"image size must be non-negative, got {self.width}x{self.height}")

    @property
    def K(self) -> FloatArray:
        """(3, 3) intrinsic matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def has_distortion(self) -> bool:
        return any(abs(c) > 0 for c in self.dist)

    def project(self, points_cam: np.ndarray) -> FloatArray:
        """Project camera-frame points to pixels (distortion applied when present).

        Args:
            points_cam: (N, 3) float64, metres, camera frame; z must be > 0.
        Returns:
            (N, 2) float64 pixels (u, v). Points with z <= 0 give NaN.
        """
        pts = _as_points(points_cam, 3, "points_cam")
        z = pts[:, 2]
        valid = z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(valid, pts[:, 0] / z, np.nan)
            y = np.where(valid, pts[:, 1] / z, np.nan)
        if self.has_distortion:
            x, y = self._distort(x, y)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=1)

    def _distort(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        d = list(self.dist) + [0.0] * (5 - len(self.dist))
        k1, k2, p1, p2, k3 = d[:5]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd

    def unproject(self, pixels: np.ndarray) -> FloatArray:
        """Back-project pixels to normalised rays with z = 1 (undistorting when needed).

        Args:
            pixels: (N, 2) float64 (u, v).
        Returns:
            (N, 3) float64 rays in the camera frame, z = 1.
        """
        uv = _as_points(pixels, 2, "pixels")
        if self.has_distortion:
            import cv2

            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
            und = cv2.undistortPoints(
                uv.reshape(-1, 1, 2), self.K, np.asarray(self.dist), None, None, None, criteria
            )
            xy = und.reshape(-1, 2).astype(np.float64)
        else:
            xy = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        return np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> NDArray[np.bool_]:
        """(N,) bool: pixel lies inside the image (needs width/height) with a margin."""
        uv = _as_points(pixels, 2, "pixels")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("in_image needs the camera's width and height")
        with np.errstate(invalid="ignore"):
            return (
                np.isfinite(uv).all(axis=1)
                & (uv[:, 0] >= -0.5 + margin)
                & (uv[:, 0] <= self.width - 0.5 - margin)
                & (uv[:, 1] >= -0.5 + margin)
                & (uv[:, 1] <= self.height - 0.5 - margin)
            )

    def scaled(self, factor: float) -> PinholeCamera:
        """Intrinsics for the image resized by `factor` (pixel-centre convention)."""
        return PinholeCamera(
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            width=round(self.width * factor),
            height=round(self.height * factor),
            dist=self.dist,
        )


@dataclass(frozen=True)
class StereoCamera:
    """A rectified stereo pair: identical left/right intrinsics, right camera at +baseline on x.

    `cam1_from_cam0` is a pure translation of (-baseline, 0, 0): a point at x in the left frame is
    at x - baseline in the right frame. Measurements follow GTSAM's StereoPoint2 (uL, uR, v).

    Attributes:
        left: pinhole intrinsics of the (rectified, undistorted) left camera.
        baseline: metres, > 0.
    """

    left: PinholeCamera
    baseline: float

    def __post_init__(self) -> None:
        if not np.isfinite(self.baseline) or self.baseline <= 0:
            raise ValueError(
                f"stereo baseline must be a positive number of metres, got {self.baseline}"
            )
        if self.left.has_distortion:
            raise ValueError("a rectified stereo camera must have no distortion; rectify first")

    @property
    def fx(self) -> float:
        return self.left.fx

    @property
    def width(self) -> int:
        return self.left.width

    @property
    def height(self) -> int:
        return self.left.height

    @property
    def cam1_from_cam0(self) -> FloatArray:
        """(4, 4) SE(3) of the right camera relative to the left."""
        T = np.eye(4)
        T[0, 3] = -self.baseline
        return T

    def project(self, points_cam: np.ndarray) -> FloatArray:
        """Project left-camera-frame points to stereo measurements.

        Args:
            points_cam: (N, 3) float64, metres, left camera frame.
        Returns:
            (N, 3) float64 (uL, uR, v), pixels; NaN rows where z <= 0.
        """
        pts = _as_points(points_cam, 3, "points_cam")
        uv = self.left.project(pts)
        with np.errstate(divide="ignore", invalid="ignore"):
            disparity = np.where(pts[:, 2] > 0, self.left.fx * self.baseline / pts[:, 2], np.nan)
        return np.stack([uv[:, 0], uv[:, 0] - disparity, uv[:, 1]], axis=1)

    def disparity_to_depth(self, disparity: np.ndarray) -> FloatArray:
        """Depth (m) from disparity (px); NaN for non-positive disparity."""
        d = np.asarray(disparity, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(d > 0, self.left.fx * self.baseline / d, np.nan)

    def triangulate(self, measurements: np.ndarray) -> FloatArray:
        """Triangulate stereo measurements into left-camera-frame points.

        Args:
            measurements: (N, 3) float64 (uL, uR, v), pixels.
        Returns:
            (N, 3) float64, metres, left camera frame; NaN rows where uL - uR <= 0.
        """
        m = _as_points(measurements, 3, "measurements")
        depth = self.disparity_to_depth(m[:, 0] - m[:, 1])
        x = (m[:, 0] - self.left.cx) / self.left.fx * depth
        y = (m[:, 2] - self.left.cy) / self.left.fy * depth
        return np.stack([x, y, depth], axis=1)

    def scaled(self, factor: float) -> StereoCamera:
        return StereoCamera(self.left.scaled(factor), self.baseline)
