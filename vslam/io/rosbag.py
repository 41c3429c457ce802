"""ROS 1 and ROS 2 bags as stereo sequences, through `rosbags` (the one module that imports it).

`BagSequence(path, left_topic, right_topic)` reads a ROS 1 `.bag` file or a ROS 2 bag folder
(`metadata.yaml` with sqlite3 or mcap storage; a `.db3` / `.mcap` file inside one stands for its
folder). Both topics carry rectified images, `sensor_msgs/Image` (mono8; 8-bit rgb/bgr/rgba/bgra
are converted to grey) or `sensor_msgs/CompressedImage`. Left and right messages are paired by
header stamp (nearest within `sync_tolerance_s`); unpaired ones are skipped. The frame time is
the left header stamp, in seconds.

The camera is, in this order: `camera` when given (`vslam run --calib`, `--config`); else the
`sensor_msgs/CameraInfo` topics beside the image topics (`<namespace>/camera_info`, as
image_proc and stereo_image_proc publish them): their rectified projections P (left and
right; baseline = -P_right[0,3] / P_right[0,0], ROS's Tx = -fx * B). Without either the bag is
refused, naming the topics it looked for.

Frames are read lazily: opening indexes the bag once (timestamps only); `frame(i)` reads the
two messages of frame i, and iterating streams the bag in one pass.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frames import StereoFrame
from vslam.geometry.camera import StereoCamera
from vslam.io.errors import SequenceError
from vslam.types import FloatArray

__all__ = ["BagSequence", "bag_path", "is_bag"]

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
_COLOUR = {
    "rgb8": cv2.COLOR_RGB2GRAY,
    "bgr8": cv2.COLOR_BGR2GRAY,
    "rgba8": cv2.COLOR_RGBA2GRAY,
    "bgra8": cv2.COLOR_BGRA2GRAY,
}


def bag_path(path: str | Path) -> Path | None:
    """What rosbags opens for `path` (a `.bag` file, or a ROS 2 bag folder), or None when
    `path` is not a bag."""
    p = Path(path)
    if p.is_file() and p.suffix == ".bag":
        return p
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
        return p.parent
    if p.is_dir() and (p / "metadata.yaml").is_file():
        return p
    return None


def is_bag(path: str | Path) -> bool:
    """True when `path` is a ROS 1 bag file or a ROS 2 bag folder (or a file in one)."""
    return bag_path(path) is not None


def _stamp_ns(msg: Any) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def image_of(msg: Any, msgtype: str, where: str) -> NDArray[np.uint8]:
    """(H, W) uint8 grey image of a deserialised Image or CompressedImage message."""
    if msgtype.endswith("CompressedImage"):
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SequenceError(f"{where}: compressed image ({msg.format!r}) does not decode")
        return img
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels = 1 if enc in ("mono8", "8uc1") else 3 if enc in ("rgb8", "bgr8") else 4
    if enc not in ("mono8", "8uc1", *_COLOUR):
        raise SequenceError(
            f"{where}: image encoding {msg.encoding!r} is not read; vslam reads mono8 (and "
            "8-bit rgb8, bgr8, rgba8, bgra8 converted to grey)"
        )
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * channels or data.size < h * step:
        raise SequenceError(
            f"{where}: image of {w}x{h}, step {step}, has {data.size} bytes; expected {h * step}"
        )
    rows = data[: h * step].reshape(h, step)[:, : w * channels]
    if channels == 1:
        return np.ascontiguousarray(rows)
    return cv2.cvtColor(rows.reshape(h, w, channels), _COLOUR[enc])


def _pair(left: NDArray[np.int64], right: NDArray[np.int64], tol_ns: int) -> NDArray[np.int64]:
    """(M, 2) indices into `left` and `right` (sorted stamps, ns) of the pairs within tol_ns."""
    if not len(left) or not len(right):
        return np.zeros((0, 2), np.int64)
    j = (
        np.searchsorted(right, left).clip(1, len(right) - 1)
        if len(right) > 1
        else np.zeros(len(left), np.int64)
    )
    if len(right) > 1:
        closer = np.abs(right[j - 1] - left) <= np.abs(right[j] - left)
        j = np.where(closer, j - 1, j)
    ok = np.abs(right[j] - left) <= tol_ns
    pairs = np.stack([np.flatnonzero(ok), j[ok]], axis=1)
    _, first = np.unique(pairs[:, 1], return_index=True)  # one left image per right image
    return pairs[np.sort(first)]


class BagSequence:
    """A stereo sequence read from a ROS bag (see the module docstring).

    Args:
        camera: the camera, or a function of the image size (width, height) giving it (a
            camera file read once the images' size is known); None: from camera_info.

    Attributes:
        name: the bag's file or folder name. camera: the rectified stereo camera.
        timestamps: (N,) float64 seconds (left header stamps). groundtruth: None.
        layout: "rosbag".
    Raises (at construction): SequenceError naming the bag and topic for a missing or
        unreadable bag, an unknown topic or a topic of another type, no stereo pairs, no
        calibration, or images whose size differs from the camera's.
    """

    layout = "rosbag"

    def __init__(
        self,
        path: str | Path,
        left_topic: str | None,
        right_topic: str | None,
        camera: StereoCamera | Callable[[tuple[int, int]], StereoCamera] | None = None,
        max_frames: int | None = None,
        sync_tolerance_s: float = 0.005,
    ) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        root = bag_path(path)
        if root is None:
            raise SequenceError(
                f"{path}: not a ROS bag (a .bag file, or a folder with metadata.yaml)"
            )
        self.path = root
        self.name = root.stem if root.is_file() else root.name
        self.root = root
        self.groundtruth: FloatArray | None = None
        self._errors = (AnyReaderError, KeyError, ValueError, OSError, AssertionError)
        self._reader = AnyReader([root], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        try:
            self._reader.open()
        except self._errors as exc:
            raise SequenceError(f"{root}: cannot read the bag ({exc})") from None
        try:
            self._setup(left_topic, right_topic, camera, max_frames, sync_tolerance_s)
        except BaseException:
            self.close()
            raise

    def _setup(
        self,
        left_topic: str | None,
        right_topic: str | None,
        camera: StereoCamera | Callable[[tuple[int, int]], StereoCamera] | None,
        max_frames: int | None,
        tol_s: float,
    ) -> None:
        by_topic = {c.topic: c for c in self._reader.connections}
        images = sorted(t for t, c in by_topic.items() if c.msgtype in IMAGE_TYPES)
        self._conns = []
        for side, topic in (("--left", left_topic), ("--right", right_topic)):
            if not topic:
                raise SequenceError(
                    f"{self.root}: a bag needs {side} TOPIC; its image topics: "
                    f"{', '.join(images) or 'none'}"
                )
            conn = by_topic.get(topic)
            if conn is None or conn.msgtype not in IMAGE_TYPES:
                what = "no such topic" if conn is None else f"a {conn.msgtype} topic"
                raise SequenceError(
                    f"{self.root}: {side} {topic}: {what}; the bag's image topics: "
                    f"{', '.join(images) or 'none'}"
                )
            self._conns.append(conn)
        stamps: list[list[tuple[int, int]]] = [[], []]  # (header stamp, bag time) per side
        try:
            for conn, t, raw in self._reader.messages(connections=self._conns):
                side = 0 if conn is self._conns[0] else 1
                msg = self._reader.deserialize(raw, conn.msgtype)
                stamps[side].append((_stamp_ns(msg), int(t)))
        except self._errors as exc:
            raise SequenceError(f"{self.root}: cannot read the image messages ({exc})") from None
        index = [np.array(sorted(s), dtype=np.int64).reshape(-1, 2) for s in stamps]
        pairs = _pair(index[0][:, 0], index[1][:, 0], int(tol_s * 1e9))
        if not len(pairs):
            raise SequenceError(
                f"{self.root}: no stereo pairs: {len(index[0])} {left_topic} and "
                f"{len(index[1])} {right_topic} messages, none within {tol_s * 1e3:g} ms"
            )
        skipped = len(index[0]) + len(index[1]) - 2 * len(pairs)
        if skipped:
            log.info("%s: %d unpaired image message(s) skipped", self.root, skipped)
        if max_frames is not None:
            pairs = pairs[:max_frames]
        self._left = index[0][pairs[:, 0]]  # (N, 2) header stamp, bag time
        self._right = index[1][pairs[:, 1]]
        self.timestamps: FloatArray = self._left[:, 0].astype(np.float64) * 1e-9
        first = self._read(0)
        size = (first.left.shape[1], first.left.shape[0])
        if camera is None:
            camera = self._camera_info(by_topic, left_topic, right_topic, size)
        elif callable(camera):
            camera = camera(size)
        if (camera.width, camera.height) != size:
            raise SequenceError(
                f"{self.root}: the camera is {camera.width}x{camera.height} but {left_topic} "
                f"images are {size[0]}x{size[1]}"
            )
        self.camera: StereoCamera = camera
        log.debug("opened bag %s: %d stereo frames", self.root, len(self))

    def _camera_info(
        self, by_topic: dict[str, Any], left: str, right: str, size: tuple[int, int]
    ) -> StereoCamera:
        from vslam.io.kitti import stereo_camera_from_projections

        names = [t.rsplit("/", 1)[0] + "/camera_info" for t in (left, right)]
        conns = [by_topic.get(n) for n in names]
        if any(c is None or c.msgtype != INFO_TYPE for c in conns):
            raise SequenceError(
                f"{self.root}: no calibration: the bag has no {INFO_TYPE} topics "
                f"{names[0]} and {names[1]}; pass --calib (a KITTI calib.txt, a vslam "
                "calib.yaml, or an ORB-SLAM3 / stella_vslam settings file)"
            )
        infos: dict[str, Any] = {}
        for conn, _, raw in self._reader.messages(connections=conns):
            infos.setdefault(conn.topic, self._reader.deserialize(raw, conn.msgtype))
            if len(infos) == 2:
                break
        P = []
        for name in names:
            info = infos.get(name)
            if info is None:
                raise SequenceError(f"{self.root}: {name} has no messages")
            P.append(np.asarray(getattr(info, "p", getattr(info, "P", None)), float).reshape(3, 4))
        source = f"{self.root} {names[0]}, {names[1]}"
        return stereo_camera_from_projections(P[0], P[1], size[0], size[1], source)

    def _image(self, side: int, bag_ns: int, stamp_ns: int) -> NDArray[np.uint8]:
        conn = self._conns[side]
        where = f"{self.root} {conn.topic} at {stamp_ns * 1e-9:.9f} s"
        try:
            for _, _, raw in self._reader.messages([conn], start=bag_ns, stop=bag_ns + 1):
                msg = self._reader.deserialize(raw, conn.msgtype)
                if _stamp_ns(msg) == stamp_ns:
                    return image_of(msg, conn.msgtype, where)
        except self._errors as exc:
            raise SequenceError(f"{where}: cannot read the message ({exc})") from None
        raise SequenceError(f"{where}: the message is gone")

    def _read(self, index: int) -> StereoFrame:
        left = self._image(0, int(self._left[index, 1]), int(self._left[index, 0]))
        right = self._image(1, int(self._right[index, 1]), int(self._right[index, 0]))
        try:
            return StereoFrame(index, float(self.timestamps[index]), left, right)
        except ValueError as exc:
            raise SequenceError(f"{self.root}: {exc}") from None

    def __len__(self) -> int:
        return len(self.timestamps)

    def frame(self, index: int) -> StereoFrame:
        """Frame `index` (negative counts from the end); IndexError out of range."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} out of range for {n} frames")
        frame = self._read(int(index) % n)
        if frame.left.shape != (self.camera.height, self.camera.width):
            raise SequenceError(
                f"{self.root}: frame {frame.index} is {frame.left.shape[1]}x"
                f"{frame.left.shape[0]}, the camera {self.camera.width}x{self.camera.height}"
            )
        return frame

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.frame(i)

    def close(self) -> None:
        """Close the bag (idempotent)."""
        reader, self._reader = getattr(self, "_reader", None), None
        if reader is not None and reader.stack is not None:
            reader.close()

    def __repr__(self) -> str:
        return f"BagSequence(name={self.name!r}, frames={len(self)})"
