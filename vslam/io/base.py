"""Shared machinery of the dataset readers: image listing, lazy loading and validation."""

from __future__ import annotations

import io
import logging
import os
import re
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frames import StereoFrame
from vslam.geometry.camera import (
    CalibrationError,
    PinholeCamera,
    StereoCamera,
    check_stereo_calibration,
)
from vslam.geometry.se3 import check_poses
from vslam.io.errors import SequenceError
from vslam.io.safe_yaml import quote
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

GrayImage = NDArray[np.uint8]
#: Maps a raw (H, W) uint8 image to its rectified (H, W) uint8 image.
Rectifier = Callable[[GrayImage], GrayImage]

IMAGE_EXTENSIONS: tuple[str, ...] = (
    ".png",
    ".jpg",
    ".jpeg",
    ".bmp",
    ".pgm",
    ".ppm",
    ".tif",
    ".tiff",
)

_DIGITS = re.compile(r"(\d+)")


def natural_key(path: Path) -> list[object]:
    """Sort key comparing digit runs numerically ("img2" < "img10"); zero-padded names as text."""
    return [int(tok) if tok.isdigit() else tok for tok in _DIGITS.split(path.name)]


def find_images(root: str | Path) -> list[str]:
    """Image files under `root`, recursively (hidden entries and `__MACOSX/` skipped), as POSIX
    paths relative to it, in natural order ("img2" before "img10"). `root` must be a folder."""
    found: list[Path] = []
    base = Path(root)
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "__MACOSX")
        for name in filenames:
            if not name.startswith(".") and Path(name).suffix.lower() in IMAGE_EXTENSIONS:
                found.append(Path(dirpath, name).relative_to(base))
    found.sort(key=lambda p: [natural_key(Path(part)) for part in p.parts])
    return [p.as_posix() for p in found]


def list_images(folder: Path, what: str) -> list[Path]:
    """Image files (see IMAGE_EXTENSIONS) directly inside `folder`, sorted by name.

    Raises:
        SequenceError: the folder is missing or holds no image.
    """
    if not folder.is_dir():
        raise SequenceError(f"{folder}: {what} image folder is missing")
    files = sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
        key=natural_key,
    )
    if not files:
        raise SequenceError(
            f"{folder}: {what} image folder is empty (no {', '.join(IMAGE_EXTENSIONS)} files)"
        )
    return files


#: OpenCV's default CV_IO_MAX_IMAGE_PIXELS (the environment variable OPENCV_IO_MAX_IMAGE_PIXELS
#: overrides it; the service lowers it).
DEFAULT_MAX_IMAGE_PIXELS = 1 << 30


def _max_image_pixels() -> int:
    try:
        return int(os.environ.get("OPENCV_IO_MAX_IMAGE_PIXELS", DEFAULT_MAX_IMAGE_PIXELS))
    except ValueError:
        return DEFAULT_MAX_IMAGE_PIXELS


def _header_size(image: Path | bytes) -> tuple[int, int] | None:
    """(width, height) from the image file's header (Pillow reads no pixels), None if unknown."""
    from PIL import Image  # only on the rare path of an image that failed to decode

    source = io.BytesIO(image) if isinstance(image, bytes) else image
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(source) as img:
                return int(img.size[0]), int(img.size[1])
    except (OSError, ValueError, Image.DecompressionBombError):
        return None


def decode_failure(exc: cv2.error, image: Path | bytes) -> str:
    """Why OpenCV could not decode `image` (a file or its bytes), in words for the user.

    OpenCV's message carries its own source path and assertion; this says what is wrong with the
    image instead: over the pixel limit, its size in pixels.
    """
    if "CV_IO_MAX_IMAGE_PIXELS" in str(exc.err):
        limit = f"the decoding limit of {_max_image_pixels() / 1e6:.3g} megapixels"
        size = _header_size(image)
        if size is None:
            return f"image has more pixels than {limit}"
        w, h = size
        return f"image of {w}x{h} px ({w * h / 1e6:.3g} megapixels) is over {limit}"
    return f"unreadable image (the decoder failed: {exc.err})"


def read_gray(path: Path) -> GrayImage:
    """Read an image file as (H, W) uint8 grayscale (colour images are converted).

    Raises:
        SequenceError: the file is missing, unreadable or corrupt.
    """
    if not path.is_file():
        raise SequenceError(f"{path}: image file is missing")
    try:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    except cv2.error as exc:  # over the pixel limit; other failures return None
        raise SequenceError(f"{path}: {decode_failure(exc, path)}") from None
    if img is None or img.size == 0:
        raise SequenceError(f"{path}: unreadable or corrupt image (cv2.imread returned None)")
    if img.ndim != 2 or img.dtype != np.uint8:  # pragma: no cover - IMREAD_GRAYSCALE ensures it
        raise SequenceError(f"{path}: expected 8-bit grayscale, got {img.shape} {img.dtype}")
    return img


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels of an image file, reading it fully (validates it too)."""
    img = read_gray(path)
    return int(img.shape[1]), int(img.shape[0])


def parse_float(text: str, where: str) -> float:
    """float(text), raising SequenceError naming `where` (e.g. "calib.txt line 2")."""
    try:
        value = float(text)
    except (TypeError, ValueError) as exc:
        raise SequenceError(f"{where}: cannot parse number {text!r}") from exc
    if not np.isfinite(value):
        raise SequenceError(f"{where}: number {text!r} is not finite")
    return value


def number_entry(data: Mapping[str, Any], key: str, path: Path) -> float:
    """The finite number at `data[key]` of a YAML mapping read from `path` (a number, or a
    string that parses as one), or SequenceError naming the file and the key."""
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise SequenceError(f"{path}: {key} must be a number, got {quote(value)}")
    return parse_float(str(value), f"{path} key {key!r}")


def make_stereo_camera(
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    baseline: float,
    width: int,
    height: int,
    source: Path | str,
) -> StereoCamera:
    """A rectified StereoCamera, raising SequenceError naming `source` and the field when a value
    is out of range (see `vslam.geometry.camera.check_stereo_calibration`).

    Args:
        fx, fy, cx, cy: pixels; baseline: metres (> 0); width, height: pixels (> 0).
    """
    try:
        check_stereo_calibration(fx, fy, cx, cy, baseline, width, height)
    except CalibrationError as exc:
        raise SequenceError(f"{source}: {exc}") from None
    pin = PinholeCamera(
        fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), width=int(width), height=int(height)
    )
    return StereoCamera(left=pin, baseline=float(baseline))


def check_groundtruth(poses: np.ndarray, source: Path | str, atol: float = 1e-3) -> FloatArray:
    """Return (N, 4, 4) float64 poses after checking they are finite rigid transforms.

    `check_poses` with a loose rotation tolerance, because ground-truth files store few digits;
    raises SequenceError naming `source`.
    """
    try:
        return check_poses(poses, f"{source}: ground truth", atol=atol)
    except ValueError as exc:
        raise SequenceError(str(exc)) from None


def check_max_frames(max_frames: int | None) -> int | None:
    if max_frames is None:
        return None
    if isinstance(max_frames, bool) or not isinstance(max_frames, int | np.integer):
        raise TypeError(f"max_frames must be an int or None, got {max_frames!r}")
    if max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    return int(max_frames)


class ImageStereoSequence:
    """A stereo sequence stored as pairs of image files, read lazily one frame at a time.

    Subclasses parse their layout and call this constructor, which checks the cheap invariants
    (equal counts, increasing timestamps, ground-truth shape), applies `max_frames`, and reads
    frame 0 to check it decodes and has the expected size.

    Attributes:
        name: human-readable name (usually the folder name).
        camera: rectified stereo calibration, width/height set.
        timestamps: (N,) float64 seconds, strictly increasing.
        groundtruth: (N, 4, 4) float64 world_from_cam0 (rectified left camera), or None.
    """

    layout: str = "images"

    def __init__(
        self,
        *,
        name: str,
        root: Path,
        camera: StereoCamera,
        left_paths: Sequence[Path],
        right_paths: Sequence[Path],
        timestamps: np.ndarray,
        groundtruth: np.ndarray | None,
        raw_size: tuple[int, int],
        rectifier: tuple[Rectifier, Rectifier] | None = None,
        max_frames: int | None = None,
        size_source: str = "frame 0",
    ) -> None:
        max_frames = check_max_frames(max_frames)
        left = list(left_paths)
        right = list(right_paths)
        if not left:
            raise SequenceError(f"{root}: sequence has no frames")
        if len(left) != len(right):
            raise SequenceError(
                f"{root}: left/right image count mismatch: {len(left)} left vs {len(right)} right"
            )
        ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if ts.shape[0] != len(left):
            raise SequenceError(f"{root}: {ts.shape[0]} timestamps for {len(left)} stereo frames")
        if not np.isfinite(ts).all():
            raise SequenceError(f"{root}: timestamps contain non-finite values")
        if ts.shape[0] > 1 and not (np.diff(ts) > 0).all():
            bad = int(np.argmin(np.diff(ts) > 0)) + 1
            raise SequenceError(
                f"{root}: timestamps must be strictly increasing; frame {bad} has "
                f"{float(ts[bad])!r} after {float(ts[bad - 1])!r}"
            )
        gt = None
        if groundtruth is not None:
            gt = check_groundtruth(groundtruth, root)
            if gt.shape[0] != len(left):
                raise SequenceError(
                    f"{root}: ground-truth count mismatch: {gt.shape[0]} poses for "
                    f"{len(left)} frames"
                )
        if max_frames is not None:
            left, right, ts = left[:max_frames], right[:max_frames], ts[:max_frames]
            gt = None if gt is None else gt[:max_frames]

        self.name: str = name
        self.root: Path = root
        self.camera: StereoCamera = camera
        self.timestamps: FloatArray = np.ascontiguousarray(ts)
        self.groundtruth: FloatArray | None = None if gt is None else np.ascontiguousarray(gt)
        self._left = left
        self._right = right
        self._raw_size = (int(raw_size[0]), int(raw_size[1]))
        self._rectifier = rectifier
        self._size_source = size_source
        # Cheap open-time check: frame 0 decodes and both images have the expected size.
        self.frame(0)
        logger.debug("opened %s sequence %r: %d frames from %s", self.layout, name, len(self), root)

    @property
    def left_paths(self) -> list[Path]:
        """Paths of the left (cam0) image files, one per frame."""
        return list(self._left)

    @property
    def right_paths(self) -> list[Path]:
        """Paths of the right (cam1) image files, one per frame."""
        return list(self._right)

    def __len__(self) -> int:
        return len(self._left)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.frame(i)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, frames={len(self)}, "
            f"size={self.camera.width}x{self.camera.height}, "
            f"baseline={self.camera.baseline:.4f} m, "
            f"groundtruth={self.groundtruth is not None})"
        )

    def _load(self, path: Path) -> GrayImage:
        img = read_gray(path)
        w, h = self._raw_size
        if img.shape != (h, w):
            raise SequenceError(
                f"{path}: image size {img.shape[1]}x{img.shape[0]} differs from the expected "
                f"{w}x{h} ({self._size_source})"
            )
        return img

    def frame(self, index: int) -> StereoFrame:
        """Read frame `index` (negative indices count from the end).

        Returns:
            StereoFrame with (H, W) uint8 rectified left/right images.
        Raises:
            IndexError: index out of range.
            SequenceError: an image is unreadable or has the wrong size.
        """
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} out of range for {n} frames")
        index = int(index) % n
        left = self._load(self._left[index])
        right = self._load(self._right[index])
        if self._rectifier is not None:
            left = self._rectifier[0](left)
            right = self._rectifier[1](right)
        return StereoFrame(
            index=index, timestamp=float(self.timestamps[index]), left=left, right=right
        )
