"""Starting a run from a saved map: a version-2 `map.npz` loaded as a `SlamMap`, checked to be
reusable (keyframes with descriptors) and made with the camera of the new run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vslam.geometry.camera import StereoCamera
from vslam.map.codec import MapFormatError
from vslam.map.slam_map import SlamMap
from vslam.mapio import SavedMap, load_map, map_path

__all__ = ["LoadedMap", "MapCameraMismatch", "check_camera", "load_slam_map"]

#: Focal lengths and baseline may differ by this fraction (calibration files round them).
FOCAL_RTOL = 1e-3
#: Principal points may differ by this many pixels.
CENTRE_TOL_PX = 0.5


class MapCameraMismatch(MapFormatError):
    """The map was made with another camera than the one of the run that wants to reuse it."""


@dataclass(frozen=True)
class LoadedMap:
    """A saved map ready to start a run from.

    Attributes:
        slam_map: the persistent map (keyframes, landmarks, covisibility rebuilt on load).
        path: the map file read (a run folder resolves to its `map.npz`).
        saved: everything else the file holds (the run's result, config, metadata).
    """

    slam_map: SlamMap
    path: Path
    saved: SavedMap

    @property
    def camera(self) -> StereoCamera:
        """The calibration the map was made with."""
        return self.saved.result.camera

    def record(self) -> dict[str, Any]:
        """JSON-ready description for summary.json: path, format version, counts, provenance."""
        extra = self.saved.info.get("extra") or {}
        return {
            "path": str(self.path),
            "format_version": self.saved.info.get("format_version"),
            "keyframes": len(self.slam_map),
            "landmarks": len(self.slam_map.landmarks),
            "created_utc": self.saved.info.get("created_utc"),
            "sequence": extra.get("sequence"),
        }


def _describe(camera: StereoCamera) -> str:
    c = camera.left
    return (
        f"fx={c.fx:g} fy={c.fy:g} cx={c.cx:g} cy={c.cy:g} baseline={camera.baseline:g} m "
        f"{c.width}x{c.height}"
    )


def check_camera(map_camera: StereoCamera, camera: StereoCamera, where: str) -> None:
    """Refuse a map made with another calibration than `camera`.

    Focal lengths and the baseline must agree within `FOCAL_RTOL` (relative), the principal
    point within `CENTRE_TOL_PX` pixels, the image size exactly.

    Raises:
        MapCameraMismatch: naming what differs and giving both calibrations.
    """
    a, b = map_camera.left, camera.left
    differ = [
        name
        for name, x, y in (("fx", a.fx, b.fx), ("fy", a.fy, b.fy))
        if abs(x - y) > FOCAL_RTOL * abs(y)
    ]
    differ += [
        name
        for name, x, y in (("cx", a.cx, b.cx), ("cy", a.cy, b.cy))
        if abs(x - y) > CENTRE_TOL_PX
    ]
    if abs(map_camera.baseline - camera.baseline) > FOCAL_RTOL * abs(camera.baseline):
        differ.append("baseline")
    if (a.width, a.height) != (b.width, b.height):
        differ.append("image size")
    if differ:
        raise MapCameraMismatch(
            f"{where}: the map was made with another camera (it differs in {', '.join(differ)}): "
            f"map camera {_describe(map_camera)}; this camera {_describe(camera)}"
        )


def load_slam_map(path: str | Path, camera: StereoCamera | None = None) -> LoadedMap:
    """Load the SLAM map of a run folder or `map.npz` to start another run from it.

    Args:
        path: a run output folder (holding `map.npz`) or the map file.
        camera: the calibration of the run that will use the map; None skips the check.
    Raises:
        MapFormatError: the file is missing, not a vslam map, corrupt, of a newer format or
            inconsistent (`vslam.mapio.load_map`); it holds no SLAM map (a version-1 file, or a
            run that kept none) or one with no keyframes or no observation descriptors.
        MapCameraMismatch: the map was made with another calibration than `camera`.
    """
    where = map_path(path)
    saved = load_map(where)
    slam_map = saved.result.slam_map
    version = saved.info.get("format_version")
    if slam_map is None:
        if version == 1:
            raise MapFormatError(
                f"{where}: a version-1 map has no keyframe descriptors, so it cannot be reused "
                "for relocalisation (it can still be exported with `vslam export`); run the "
                "sequence again to write a version-2 map"
            )
        raise MapFormatError(
            f"{where}: the map holds no SLAM map (keyframes with descriptors): the run that "
            "wrote it kept none, so it can only be exported"
        )
    if len(slam_map) == 0:
        raise MapFormatError(f"{where}: the SLAM map has no keyframes to localise against")
    if not any(kf.num_observations for kf in slam_map.keyframes.values()):
        raise MapFormatError(
            f"{where}: the SLAM map's keyframes have no observations with descriptors to "
            "localise against"
        )
    if camera is not None:
        check_camera(saved.result.camera, camera, str(where))
    return LoadedMap(slam_map=slam_map, path=where.resolve(), saved=saved)
