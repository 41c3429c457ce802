"""EuRoC MAV (ASL folder format) stereo sequences, rectified on the fly.

Layout (`path` is the dataset folder holding `mav0/`, or the `mav0/` folder itself):
    mav0/cam{0,1}/sensor.yaml   T_BS (body_from_sensor, `data: [16]`), intrinsics [fu, fv, cu, cv],
                                distortion_coefficients [k1, k2, p1, p2], resolution [w, h];
                                a leading `%YAML:1.0` line is tolerated.
    mav0/cam{0,1}/data.csv      `timestamp_ns,filename`; without it file names are timestamps.
    mav0/cam{0,1}/data/*.png    raw (distorted, unrectified) images.
    mav0/state_groundtruth_estimate0/data.csv   optional body poses (t_ns, p xyz, q wxyz, ...).

Images are rectified with cv2.stereoRectify (alpha=0, CALIB_ZERO_DISPARITY). Ground truth is
given for the *rectified* left camera: world_from_rect0 = world_from_body @ body_from_cam0 @
cam0_from_rect0, interpolated (linear position, slerp rotation) at the image timestamps.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import check_se3, invert_se3
from vslam.io.base import GrayImage, ImageStereoSequence, make_stereo_camera, parse_float
from vslam.io.errors import SequenceError
from vslam.io.safe_yaml import quote, read_opencv_yaml
from vslam.io.trajectory import read_euroc
from vslam.types import FloatArray

logger = logging.getLogger(__name__)


#: Image timestamps this far outside the ground-truth span (s) still get a (clamped) pose.
GT_EDGE_TOLERANCE_S = 1e-3


@dataclass(frozen=True)
class EurocCameraCalib:
    """Raw calibration of one EuRoC camera.

    Attributes:
        body_from_sensor: (4, 4) float64 T_BS, metres.
        K: (3, 3) float64 intrinsics, pixels.
        dist: (4,) or (5,) float64 radial-tangential distortion (k1, k2, p1, p2[, k3]).
        width, height: image size, pixels.
    """

    body_from_sensor: FloatArray
    K: FloatArray
    dist: FloatArray
    width: int
    height: int


def find_mav0(path: Path) -> Path:
    """The folder holding cam0/ and cam1/: `path/mav0`, or `path` itself."""
    if (path / "mav0").is_dir():
        return path / "mav0"
    if (path / "cam0" / "sensor.yaml").is_file() and (path / "cam1" / "sensor.yaml").is_file():
        return path
    raise SequenceError(f"{path}: not a EuRoC folder (no mav0/ and no cam0/, cam1/ sensor.yaml)")


def load_sensor_yaml(path: Path) -> dict[str, Any]:
    """Parse an EuRoC/OpenCV-style `sensor.yaml` (`vslam.io.safe_yaml.read_opencv_yaml`)."""
    return read_opencv_yaml(path)


def _numbers(data: dict[str, Any], key: str, count: tuple[int, ...], path: Path) -> FloatArray:
    if key not in data:
        raise SequenceError(f"{path}: missing key {key!r}")
    value = data[key]
    if isinstance(value, dict):
        if "data" not in value:
            raise SequenceError(f"{path}: {key} has no 'data' list")
        value = value["data"]
    if not isinstance(value, list):
        raise SequenceError(f"{path}: {key} must be a list of numbers, got {quote(value)}")
    if len(value) not in count:
        want = " or ".join(str(c) for c in count)
        raise SequenceError(f"{path}: {key} needs {want} numbers, got {len(value)}")
    return np.asarray([parse_float(str(v), f"{path} key {key!r}") for v in value])


def parse_camera_calib(path: Path) -> EurocCameraCalib:
    """Raw pinhole + radial-tangential calibration from a EuRoC `sensor.yaml`."""
    data = load_sensor_yaml(path)
    model = str(data.get("camera_model", "pinhole"))
    if model != "pinhole":
        raise SequenceError(f"{path}: unsupported camera_model {model!r} (only pinhole)")
    dist_model = str(data.get("distortion_model", "radial-tangential"))
    if dist_model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise SequenceError(
            f"{path}: unsupported distortion_model {dist_model!r} (only radial-tangential)"
        )
    try:  # a loose tolerance: sensor.yaml files carry rotations with few digits
        T = check_se3(_numbers(data, "T_BS", (16,), path).reshape(4, 4), "T_BS", atol=1e-4)
    except ValueError as exc:
        raise SequenceError(f"{path}: {exc}") from None
    fu, fv, cu, cv = _numbers(data, "intrinsics", (4,), path)
    if fu <= 0 or fv <= 0:
        raise SequenceError(f"{path}: focal lengths must be positive, got fu={fu}, fv={fv}")
    dist = (
        _numbers(data, "distortion_coefficients", (4, 5), path)
        if "distortion_coefficients" in data
        else np.zeros(4)
    )
    w, h = _numbers(data, "resolution", (2,), path)
    if w <= 0 or h <= 0 or w != int(w) or h != int(h):
        raise SequenceError(f"{path}: resolution must be two positive integers, got {w}x{h}")
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return EurocCameraCalib(T, K, dist, int(w), int(h))


def read_image_list(cam_dir: Path) -> dict[int, Path]:
    """timestamp_ns -> image path for one camera, from data.csv or from `data/` file names."""
    csv = cam_dir / "data.csv"
    data_dir = cam_dir / "data"
    out: dict[int, Path] = {}
    if csv.is_file():
        for lineno, raw in enumerate(csv.read_text(encoding="utf-8").splitlines(), start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            fields = [f.strip() for f in line.split(",")]
            if len(fields) < 2:
                raise SequenceError(f"{csv} line {lineno}: expected 'timestamp_ns,filename'")
            try:
                ns = int(fields[0])
            except ValueError as exc:
                raise SequenceError(
                    f"{csv} line {lineno}: cannot parse timestamp {fields[0]!r}"
                ) from exc
            out[ns] = data_dir / fields[1]
    else:
        if not data_dir.is_dir():
            raise SequenceError(f"{cam_dir}: neither data.csv nor data/ image folder exists")
        for p in data_dir.iterdir():
            if p.suffix.lower() != ".png":
                continue
            try:
                out[int(p.stem)] = p
            except ValueError as exc:
                raise SequenceError(
                    f"{p}: without data.csv image names must be nanosecond timestamps"
                ) from exc
    if not out:
        raise SequenceError(f"{cam_dir}: no images listed (empty data.csv or data/ folder)")
    return out


class EurocSequence(ImageStereoSequence):
    """A EuRoC MAV stereo sequence (see module docstring), rectified lazily per frame.

    Args:
        path: the dataset folder holding `mav0/`, or `mav0/` itself.
        max_frames: keep only the first `max_frames` stereo pairs (after ground-truth trimming).
        load_groundtruth: read `state_groundtruth_estimate0/data.csv` when present.
        trim_to_groundtruth: drop frames outside the ground-truth time span (otherwise, if any
            frame is outside it, the sequence has no ground truth).

    Attributes:
        rect_from_cam0: (4, 4) rotation of the rectified left camera w.r.t. the raw cam0.
        body_from_cam0: (4, 4) T_BS of the raw cam0.
    """

    layout = "euroc"

    def __init__(
        self,
        path: str | Path,
        max_frames: int | None = None,
        load_groundtruth: bool = True,
        trim_to_groundtruth: bool = True,
    ) -> None:
        root = Path(path)
        if not root.is_dir():
            raise SequenceError(f"{root}: sequence folder is missing")
        mav0 = find_mav0(root)
        c0 = parse_camera_calib(mav0 / "cam0" / "sensor.yaml")
        c1 = parse_camera_calib(mav0 / "cam1" / "sensor.yaml")
        if (c0.width, c0.height) != (c1.width, c1.height):
            raise SequenceError(
                f"{mav0}: cam0 resolution {c0.width}x{c0.height} differs from cam1 "
                f"{c1.width}x{c1.height}"
            )
        size = (c0.width, c0.height)
        camera, rect_from_cam0, maps = _rectify(c0, c1, size, mav0)

        left = read_image_list(mav0 / "cam0")
        right = read_image_list(mav0 / "cam1")
        common = sorted(set(left) & set(right))
        if not common:
            raise SequenceError(f"{mav0}: cam0 and cam1 share no image timestamp")
        dropped = len(left) + len(right) - 2 * len(common)
        if dropped:
            logger.info("%s: %d unpaired image(s) skipped", mav0, dropped)
        ns = np.asarray(common, dtype=np.int64)
        timestamps = ns.astype(np.float64) * 1e-9
        left_paths = [left[t] for t in common]
        right_paths = [right[t] for t in common]
        for p in (*left_paths, *right_paths):
            if not p.is_file():
                raise SequenceError(f"{p}: image file listed in data.csv is missing")

        self.body_from_cam0: FloatArray = c0.body_from_sensor
        self.rect_from_cam0: FloatArray = rect_from_cam0
        groundtruth = None
        gt_file = mav0 / "state_groundtruth_estimate0" / "data.csv"
        if load_groundtruth and gt_file.is_file():
            world_from_body, gt_t = read_euroc(gt_file)
            if world_from_body.shape[0] == 0:
                raise SequenceError(f"{gt_file}: ground-truth file has no poses")
            lo, hi = gt_t.min() - GT_EDGE_TOLERANCE_S, gt_t.max() + GT_EDGE_TOLERANCE_S
            covered = (timestamps >= lo) & (timestamps <= hi)
            if not covered.all() and trim_to_groundtruth:
                if not covered.any():
                    raise SequenceError(f"{gt_file}: ground truth does not overlap the images")
                keep = np.flatnonzero(covered)
                logger.info(
                    "%s: keeping %d of %d frames inside the ground-truth span",
                    mav0,
                    keep.size,
                    covered.size,
                )
                timestamps = timestamps[keep]
                left_paths = [left_paths[i] for i in keep]
                right_paths = [right_paths[i] for i in keep]
                covered = covered[keep]
            if covered.all():
                body = interpolate_poses(world_from_body, gt_t, timestamps)
                cam0_from_rect = invert_se3(rect_from_cam0)
                groundtruth = body @ c0.body_from_sensor @ cam0_from_rect
            else:
                logger.warning("%s: ground truth does not cover every frame; ignoring it", gt_file)

        maps_left, maps_right = maps
        super().__init__(
            name=(mav0.parent.resolve().name if mav0.name == "mav0" else mav0.resolve().name),
            root=root,
            camera=camera,
            left_paths=left_paths,
            right_paths=right_paths,
            timestamps=timestamps,
            groundtruth=groundtruth,
            raw_size=size,
            rectifier=(_Remap(*maps_left), _Remap(*maps_right)),
            max_frames=max_frames,
            size_source="resolution in sensor.yaml",
        )


class _Remap:
    """Callable applying a precomputed cv2.remap (picklable, unlike a lambda)."""

    def __init__(self, map1: np.ndarray, map2: np.ndarray) -> None:
        self.map1 = map1
        self.map2 = map2

    def __call__(self, img: GrayImage) -> GrayImage:
        return cv2.remap(img, self.map1, self.map2, cv2.INTER_LINEAR)


def _rectify(
    c0: EurocCameraCalib, c1: EurocCameraCalib, size: tuple[int, int], source: Path
) -> tuple[StereoCamera, FloatArray, tuple[tuple[np.ndarray, np.ndarray], ...]]:
    """Rectified StereoCamera, rect0_from_cam0 (4, 4) and remap tables for both cameras."""
    cam1_from_cam0 = invert_se3(c1.body_from_sensor) @ c0.body_from_sensor
    R = cam1_from_cam0[:3, :3]
    t = cam1_from_cam0[:3, 3]
    if np.linalg.norm(t) < 1e-9:
        raise SequenceError(f"{source}: cam0 and cam1 are at the same position (zero baseline)")
    try:
        R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
            c0.K,
            c0.dist.reshape(-1, 1),
            c1.K,
            c1.dist.reshape(-1, 1),
            size,
            np.ascontiguousarray(R),
            t.reshape(3, 1).copy(),
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=0,
        )
    except cv2.error as exc:
        raise SequenceError(f"{source}: stereo rectification failed ({exc})") from exc
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        raise SequenceError(f"{source}: vertical stereo rig is not supported")
    baseline = -P2[0, 3] / P2[0, 0]
    if baseline <= 0:
        raise SequenceError(
            f"{source}: cam1 is not to the right of cam0 (rectified baseline {baseline:.4f} m)"
        )
    camera = make_stereo_camera(
        P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], baseline, size[0], size[1], source
    )
    maps = tuple(
        cv2.initUndistortRectifyMap(c.K, c.dist, Rr, P[:3, :3], size, cv2.CV_16SC2)
        for c, Rr, P in ((c0, R1, P1), (c1, R2, P2))
    )
    rect_from_cam0 = np.eye(4)
    rect_from_cam0[:3, :3] = R1
    return camera, rect_from_cam0, maps  # type: ignore[return-value]


def interpolate_poses(poses: np.ndarray, times: np.ndarray, query: np.ndarray) -> FloatArray:
    """Poses at `query` times: linear translation, slerp rotation; clamped at the ends.

    Args:
        poses: (M, 4, 4) float64 world_from_x at `times` (M,) seconds (any order).
        query: (N,) float64 seconds.
    Returns:
        (N, 4, 4) float64.
    """
    order = np.argsort(times, kind="stable")
    t = np.asarray(times, dtype=np.float64)[order]
    T = np.asarray(poses, dtype=np.float64)[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, T = t[keep], T[keep]
    q = np.clip(np.asarray(query, dtype=np.float64), t[0], t[-1])
    out = np.tile(np.eye(4), (q.shape[0], 1, 1))
    for axis in range(3):
        out[:, axis, 3] = np.interp(q, t, T[:, axis, 3])
    if t.shape[0] == 1:
        out[:, :3, :3] = T[0, :3, :3]
    else:
        out[:, :3, :3] = Slerp(t, Rotation.from_matrix(T[:, :3, :3]))(q).as_matrix()
    return out
