"""KITTI odometry stereo sequences (`image_0/`, `image_1/`) and the `image_l/`, `image_r/` variant.

Layout:
    calib.txt   `P0: 12 numbers` / `P1: 12 numbers` (other keys ignored), or two lines of
                12 numbers without a prefix (P0 then P1); row-major 3x4 projection matrices.
    times.txt   optional, one timestamp (s) per line; 10 Hz spacing from 0 when absent.
    poses.txt   optional (or `poses_path`), 12 numbers per line, row-major 3x4 world_from_cam0.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.io.base import (
    ImageStereoSequence,
    image_size,
    list_images,
    make_stereo_camera,
    parse_float,
)
from vslam.io.errors import SequenceError
from vslam.io.trajectory import read_kitti
from vslam.types import FloatArray

logger = logging.getLogger(__name__)


#: (left folder, right folder) pairs tried in order.
KITTI_IMAGE_DIRS: tuple[tuple[str, str], ...] = (("image_0", "image_1"), ("image_l", "image_r"))
DEFAULT_RATE_HZ = 10.0


def parse_kitti_calib(path: Path) -> tuple[FloatArray, FloatArray]:
    """(P0, P1), each (3, 4) float64, from a KITTI `calib.txt`.

    Accepts `P0: ...` / `P1: ...` keyed lines (other keys ignored) or, when no line has a key,
    the first two lines of 12 numbers.
    """
    keyed, plain = read_calib_lines(path)
    if keyed:
        missing = [k for k in ("P0", "P1") if k not in keyed]
        if missing:
            raise SequenceError(
                f"{path}: missing {' and '.join(missing)} projection matrix "
                f"(found keys {sorted(keyed)})"
            )
        entries = [keyed["P0"], keyed["P1"]]
    else:
        if len(plain) < 2:
            raise SequenceError(
                f"{path}: expected two lines of 12 numbers (P0 and P1), found {len(plain)} line(s)"
            )
        entries = plain[:2]
    P0, P1 = (
        calib_numbers(path, name, lineno, fields, 12).reshape(3, 4)
        for name, (lineno, fields) in zip(("P0", "P1"), entries, strict=True)
    )
    return P0, P1


#: One calibration line: (1-based line number, whitespace-separated fields after the key).
CalibLine = tuple[int, list[str]]


def read_calib_lines(path: Path) -> tuple[dict[str, CalibLine], list[CalibLine]]:
    """The lines of a KITTI-style calibration file: `key: fields` lines by key, and the lines
    without a key in order. Blank lines and `#` comments are skipped; fields are not parsed.

    Raises:
        SequenceError: the file is missing or unreadable.
    """
    if not path.is_file():
        raise SequenceError(f"{path}: calibration file is missing")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SequenceError(f"{path}: cannot read calibration file ({exc})") from exc
    keyed: dict[str, CalibLine] = {}
    plain: list[CalibLine] = []
    for lineno, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        head, sep, rest = line.partition(":")
        if sep and head.strip() and not _is_number(head.strip()):
            keyed[head.strip()] = (lineno, rest.split())
        else:
            plain.append((lineno, line.split()))
    return keyed, plain


def calib_numbers(path: Path, name: str, lineno: int, fields: list[str], count: int) -> FloatArray:
    """(count,) float64 from the fields of calibration entry `name` on line `lineno` of `path`.

    Raises:
        SequenceError: not exactly `count` fields, or one is not a finite number.
    """
    if len(fields) != count:
        raise SequenceError(
            f"{path} line {lineno}: {name} needs {count} numbers, got {len(fields)}"
        )
    return np.asarray([parse_float(f, f"{path} line {lineno}") for f in fields], dtype=np.float64)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def stereo_camera_from_projections(
    P0: np.ndarray,
    P1: np.ndarray,
    width: int,
    height: int,
    source: Path | str,
    names: tuple[str, str] = ("P0", "P1"),
) -> StereoCamera:
    """Rectified StereoCamera from left/right (3, 4) projection matrices.

    fx = P0[0,0], fy = P0[1,1], cx = P0[0,2], cy = P0[1,2];
    baseline = (P0[0,3] - P1[0,3]) / P1[0,0] (= -P1[0,3] / P1[0,0] when P0[0,3] = 0), metres.
    `names` are the matrices' keys in `source`, for the error messages.
    """
    n0, n1 = names
    fx, fy, cx, cy = P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2]
    if P1[0, 0] <= 0 or fx <= 0 or fy <= 0:
        raise SequenceError(
            f"{source}: focal lengths must be positive, got {n0} fx={fx}, fy={fy}, "
            f"{n1} fx={P1[0, 0]}"
        )
    tol = 1e-6 * max(1.0, abs(fx))
    diffs = {
        "fx": P1[0, 0] - fx,
        "fy": P1[1, 1] - fy,
        "cx": P1[0, 2] - cx,
        "cy": P1[1, 2] - cy,
    }
    bad = [k for k, d in diffs.items() if abs(d) > tol]
    if bad:
        raise SequenceError(
            f"{source}: {n0} and {n1} intrinsics differ in {', '.join(bad)}; "
            "images must be rectified to a common camera"
        )
    if abs(P1[1, 3] - P0[1, 3]) > tol or abs(P1[2, 3] - P0[2, 3]) > 1e-9:
        raise SequenceError(f"{source}: {n1} is not a horizontal stereo partner of {n0}")
    baseline = (P0[0, 3] - P1[0, 3]) / P1[0, 0]
    return make_stereo_camera(fx, fy, cx, cy, baseline, width, height, source)


def _read_times(path: Path) -> FloatArray:
    values = []
    for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        values.append(parse_float(line.split()[0], f"{path} line {lineno}"))
    return np.asarray(values, dtype=np.float64)


class KittiSequence(ImageStereoSequence):
    """A KITTI odometry sequence folder (see module docstring).

    Args:
        path: the sequence folder (holding calib.txt and the two image folders).
        max_frames: keep only the first `max_frames` frames.
        poses_path: ground-truth file (KITTI format); defaults to `path/poses.txt` if present.
        rate_hz: frame rate used for timestamps when `times.txt` is absent.
    """

    layout = "kitti"

    def __init__(
        self,
        path: str | Path,
        max_frames: int | None = None,
        poses_path: str | Path | None = None,
        rate_hz: float = DEFAULT_RATE_HZ,
    ) -> None:
        root = Path(path)
        if not root.is_dir():
            raise SequenceError(f"{root}: sequence folder is missing")
        dirs = next(
            ((root / l, root / r) for l, r in KITTI_IMAGE_DIRS if (root / l).is_dir()), None
        )
        if dirs is None:
            wanted = " or ".join(f"{l}/ + {r}/" for l, r in KITTI_IMAGE_DIRS)
            raise SequenceError(f"{root}: no KITTI image folders ({wanted})")
        left = list_images(dirs[0], "left")
        right = list_images(dirs[1], "right")
        if len(left) != len(right):
            raise SequenceError(
                f"{root}: left/right image count mismatch: {len(left)} in {dirs[0].name}/ vs "
                f"{len(right)} in {dirs[1].name}/"
            )
        calib = root / "calib.txt"
        P0, P1 = parse_kitti_calib(calib)
        width, height = image_size(left[0])
        camera = stereo_camera_from_projections(P0, P1, width, height, calib)

        times_path = root / "times.txt"
        if times_path.is_file():
            timestamps = _read_times(times_path)
            if timestamps.shape[0] != len(left):
                raise SequenceError(
                    f"{times_path}: {timestamps.shape[0]} timestamps for {len(left)} frames"
                )
        else:
            if not rate_hz > 0:
                raise ValueError(f"rate_hz must be positive, got {rate_hz}")
            timestamps = np.arange(len(left), dtype=np.float64) / float(rate_hz)

        gt_path = Path(poses_path) if poses_path is not None else root / "poses.txt"
        groundtruth = None
        if poses_path is not None or gt_path.is_file():
            if not gt_path.is_file():
                raise SequenceError(f"{gt_path}: ground-truth poses file is missing")
            groundtruth = read_kitti(gt_path)
            if groundtruth.shape[0] != len(left):
                raise SequenceError(
                    f"{gt_path}: ground-truth count mismatch: {groundtruth.shape[0]} poses for "
                    f"{len(left)} frames"
                )
        super().__init__(
            name=root.resolve().name,
            root=root,
            camera=camera,
            left_paths=left,
            right_paths=right,
            timestamps=timestamps,
            groundtruth=groundtruth,
            raw_size=(width, height),
            max_frames=max_frames,
            size_source=f"frame 0 ({left[0].name})",
        )
