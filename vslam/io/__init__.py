"""Dataset readers, trajectory files and point-cloud files.

Readers implement `vslam.frames.StereoSequence`; `open_sequence` picks one from the folder layout.
Every bad or missing input raises `SequenceError` (a ValueError) naming the file.
"""

from vslam.io.base import ImageStereoSequence, read_gray
from vslam.io.errors import SequenceError, TrajectoryFormatError
from vslam.io.euroc import EurocSequence, interpolate_poses
from vslam.io.folder import FolderSequence, write_folder_sequence
from vslam.io.kitti import KittiSequence, parse_kitti_calib
from vslam.io.kitti_raw import KittiRawSequence
from vslam.io.ply import read_ply, write_ply
from vslam.io.readers import LAYOUTS, detect_layout, open_sequence, validate
from vslam.io.trajectory import (
    Trajectory,
    nearest_timestamps,
    read_euroc,
    read_kitti,
    read_tum,
    trajectory_bytes,
    write_euroc,
    write_kitti,
    write_tum,
)

__all__ = [
    "LAYOUTS",
    "EurocSequence",
    "FolderSequence",
    "ImageStereoSequence",
    "KittiRawSequence",
    "KittiSequence",
    "SequenceError",
    "Trajectory",
    "TrajectoryFormatError",
    "detect_layout",
    "interpolate_poses",
    "nearest_timestamps",
    "open_sequence",
    "parse_kitti_calib",
    "read_euroc",
    "read_gray",
    "read_kitti",
    "read_ply",
    "read_tum",
    "validate",
    "trajectory_bytes",
    "write_euroc",
    "write_folder_sequence",
    "write_kitti",
    "write_ply",
    "write_tum",
]
