"""The persistent SLAM map: keyframes, landmarks with descriptors, covisibility, places.

Plain data with ids and numpy arrays; no GTSAM types, so the map can cross a process boundary
and be saved as plain arrays.
"""

from vslam.map.covisibility import CovisibilityGraph
from vslam.map.keyframes import MapKeyframe
from vslam.map.landmarks import MapLandmarks, MapPoints
from vslam.map.slam_map import SlamMap

__all__ = ["CovisibilityGraph", "MapKeyframe", "MapLandmarks", "MapPoints", "SlamMap"]
