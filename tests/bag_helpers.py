"""Writing small ROS 1 / ROS 2 bags of stereo frames (with rosbags' own writers) for the tests."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from vslam.frames import StereoFrame
from vslam.geometry.camera import StereoCamera

LEFT, RIGHT = "/stereo/left/image_rect", "/stereo/right/image_rect"
LEFT_INFO, RIGHT_INFO = "/stereo/left/camera_info", "/stereo/right/camera_info"


def _message(store, msgtype: str, **fields):  # noqa: ANN001, ANN003, ANN202
    """A message of `msgtype`, fields named either way (ROS 1's `K` is ROS 2's `k`)."""
    cls = store.types[msgtype]
    names = {n.lower(): n for n in cls.__dataclass_fields__}
    return cls(**{names[k.lower()]: v for k, v in fields.items() if k.lower() in names})


def _header(store, stamp_ns: int, frame_id: str):  # noqa: ANN001, ANN202
    time = store.types["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )
    return _message(store, "std_msgs/msg/Header", seq=0, stamp=time, frame_id=frame_id)


def _image(store, img: np.ndarray, stamp_ns: int, encoding: str):  # noqa: ANN001, ANN202
    data = img if encoding == "mono8" else np.repeat(img[:, :, None], 3, axis=2)
    return _message(
        store,
        "sensor_msgs/msg/Image",
        header=_header(store, stamp_ns, "cam"),
        height=img.shape[0],
        width=img.shape[1],
        encoding=encoding,
        is_bigendian=0,
        step=img.shape[1] * (1 if encoding == "mono8" else 3),
        data=np.ascontiguousarray(data).reshape(-1),
    )


def _info(store, camera: StereoCamera, right: bool, stamp_ns: int):  # noqa: ANN001, ANN202
    fx, fy, cx, cy = camera.left.fx, camera.left.fy, camera.left.cx, camera.left.cy
    tx = -fx * camera.baseline if right else 0.0
    roi = _message(
        store, "sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0,
        do_rectify=False,
    )  # fmt: skip
    return _message(
        store,
        "sensor_msgs/msg/CameraInfo",
        header=_header(store, stamp_ns, "cam"),
        height=camera.height,
        width=camera.width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], float),
        r=np.eye(3).reshape(-1),
        p=np.array([fx, 0, cx, tx, 0, fy, cy, 0, 0, 0, 1, 0], float),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def write_bag(
    dest: Path,
    frames: Sequence[StereoFrame],
    camera: StereoCamera | None,
    *,
    ros2: bool,
    encoding: str = "mono8",
    t0_ns: int = 1_600_000_000_000_000_000,
) -> Path:
    """A bag of `frames` on LEFT and RIGHT (and camera_info beside them when `camera` is
    given): a ROS 1 `dest.bag` file or a ROS 2 folder `dest` (sqlite3). Header stamps are
    t0 + the frames' timestamps; the right image is written 1 ms after the left (recorders do
    not keep them in step). Returns what to pass to `vslam run`."""
    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    path = dest if ros2 else dest.with_suffix(".bag")
    writer = Writer2(path, version=9) if ros2 else Writer1(path)
    serialize = store.serialize_cdr if ros2 else store.serialize_ros1
    with writer:
        image_type, info_type = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"
        conns = {t: writer.add_connection(t, image_type, typestore=store) for t in (LEFT, RIGHT)}
        if camera is not None:
            for t in (LEFT_INFO, RIGHT_INFO):
                conns[t] = writer.add_connection(t, info_type, typestore=store)
        for frame in frames:
            stamp = t0_ns + round(frame.timestamp * 1e9)
            for topic, img, delay in ((LEFT, frame.left, 0), (RIGHT, frame.right, 1_000_000)):
                msg = _image(store, img, stamp, encoding)
                writer.write(conns[topic], stamp + delay, serialize(msg, image_type))
            if camera is not None:
                for topic, right in ((LEFT_INFO, False), (RIGHT_INFO, True)):
                    msg = _info(store, camera, right, stamp)
                    writer.write(conns[topic], stamp, serialize(msg, info_type))
    return path
