"""The inputs of `vslam run` beyond a sequence folder: a ROS bag (`--left`, `--right`), and a
camera from `--calib` or a `--config` file that replaces the sequence's own calibration."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from vslam.io.errors import SequenceError

if TYPE_CHECKING:
    from vslam.frames import StereoSequence
    from vslam.geometry.camera import StereoCamera
    from vslam.overrides import RunConfigFile
    from vslam.runs import RunOptions

#: Layouts whose reader rectifies with its own calibration: another camera cannot replace it.
SELF_RECTIFIED = ("euroc",)


def camera_source(options: RunOptions, conf: RunConfigFile | None):  # noqa: ANN201
    """A function of the image size (width, height) giving the camera of `--calib` (first) or
    of the config file, or None when neither names one."""
    from vslam.io.settings import read_camera_file

    if options.calib is not None:
        calib = options.calib
        return lambda size: read_camera_file(calib, size)
    if conf is not None and conf.camera is not None:
        return conf.read_camera
    return None


def open_input(
    sequence: Path, options: RunOptions, conf: RunConfigFile | None
) -> tuple[str, StereoSequence] | None:
    """(layout, sequence) when `sequence` is a bag or its camera is replaced; None when it is
    a plain sequence folder for `vslam.io.open_sequence`. Raises SequenceError (naming the
    file, topic or option) for a bag without topics, topics for a folder, or a camera that
    cannot replace the folder's."""
    from vslam.io import detect_layout, open_sequence
    from vslam.io.rosbag import BagSequence, is_bag

    camera = camera_source(options, conf)
    if is_bag(sequence):
        bag = BagSequence(
            sequence,
            options.left_topic,
            options.right_topic,
            camera=camera,
            max_frames=options.max_frames,
        )
        return "rosbag", bag  # type: ignore[return-value]
    if options.left_topic or options.right_topic:
        raise SequenceError(
            f"{sequence}: --left / --right name the image topics of a ROS bag (a .bag file or "
            "a ROS 2 bag folder with metadata.yaml); this is not one"
        )
    if camera is None:
        return None
    layout = detect_layout(sequence)
    if layout in SELF_RECTIFIED:
        raise SequenceError(
            f"{sequence}: the {layout} reader rectifies the images with its own calibration; "
            "--calib or a config camera cannot replace it"
        )
    seq = open_sequence(sequence, max_frames=options.max_frames)
    new: StereoCamera = camera((seq.camera.width, seq.camera.height))
    seq.camera = new  # type: ignore[misc]
    return layout, seq
