"""SfM cameras against ground-truth cameras: the Strecha multi-view benchmark and COLMAP models.

A monocular reconstruction is defined up to a similarity, so its camera centres are mapped onto
the ground truth by a least-squares Sim(3) (Umeyama) before they are compared; rotations are
compared after the same map. This is the evaluation of openMVG's SfM quality benchmark.

Ground truth comes either as Strecha `.camera` files (one per image, see `read_strecha_cameras`)
or as a COLMAP model (`read_colmap_cameras`, e.g. lund_door's reference reconstruction).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vslam.eval.align import umeyama
from vslam.types import FloatArray

STRECHA_SUFFIX = ".camera"


class GroundTruthError(ValueError):
    """A ground-truth camera file or model that cannot be read, or nothing to compare."""


@dataclass(frozen=True)
class GroundTruthCameras:
    """Ground-truth cameras by image name.

    Attributes:
        names: image file names (relative to the image folder), in file order.
        world_from_cam: (N, 4, 4) camera-to-world poses (OpenCV camera axes; metres for
            Strecha, the reference model's units for a COLMAP model).
        K: (N, 3, 3) intrinsics in pixels, or None when the source has none per image.
        sizes: (N, 2) image width and height in pixels, or None.
        metric: the poses are in metres (Strecha); else in a reference model's own units.
    """

    names: list[str]
    world_from_cam: FloatArray
    K: FloatArray | None = None
    sizes: np.ndarray | None = None
    metric: bool = True

    @property
    def centres(self) -> FloatArray:
        """(N, 3) camera centres in the world frame."""
        return self.world_from_cam[:, :3, 3]

    @property
    def camera_extent(self) -> float:
        """The bounding-box diagonal of all the centres (ground-truth units)."""
        return centre_extent(self.centres)


def centre_extent(centres: FloatArray) -> float:
    """The bounding-box diagonal of (N, 3) camera centres, in their units."""
    return float(np.linalg.norm(np.ptp(np.asarray(centres, dtype=np.float64), axis=0)))


def read_strecha_cameras(folder: str | Path) -> GroundTruthCameras:
    """Read a Strecha `gt_cameras` folder: one `NAME.camera` file per image NAME.

    Each file has 9 lines: K (3 rows), the distortion (one row), R (3 rows, the camera-to-world
    rotation), the camera centre in the world (metres) and the image width and height. R is
    replaced by the nearest rotation (it is printed to 6 digits).

    Raises:
        GroundTruthError: the folder is missing or empty, or a file is malformed.
    """
    root = Path(folder)
    files = sorted(root.glob(f"*{STRECHA_SUFFIX}")) if root.is_dir() else []
    if not files:
        raise GroundTruthError(f"{root}: no *{STRECHA_SUFFIX} ground-truth files")
    names, poses, Ks, sizes = [], [], [], []
    for path in files:
        try:
            rows = [[float(v) for v in line.split()] for line in path.read_text().splitlines()]
            rows = [r for r in rows if r]
            K = np.array(rows[0:3], dtype=np.float64)
            R = np.array(rows[4:7], dtype=np.float64)
            C = np.array(rows[7], dtype=np.float64)
            size = np.array(rows[8][:2], dtype=np.float64)
        except (ValueError, IndexError) as exc:
            raise GroundTruthError(f"{path}: not a Strecha camera file ({exc})") from None
        if K.shape != (3, 3) or R.shape != (3, 3) or C.shape != (3,):
            raise GroundTruthError(f"{path}: expected K 3x3, R 3x3 and a centre of 3 numbers")
        if abs(np.linalg.det(R) - 1.0) > 1e-3:
            raise GroundTruthError(f"{path}: R is not a rotation (det {np.linalg.det(R):.4f})")
        u, _, vt = np.linalg.svd(R)  # the files round R to 6 digits: the nearest rotation
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = u @ vt, C
        names.append(path.name[: -len(STRECHA_SUFFIX)])
        poses.append(pose)
        Ks.append(K)
        sizes.append(size)
    return GroundTruthCameras(names, np.stack(poses), np.stack(Ks), np.stack(sizes))


def read_colmap_cameras(folder: str | Path) -> GroundTruthCameras:
    """The registered images of a COLMAP model (text or binary) as ground truth."""
    from vslam.export.colmap_adapter import read_model

    model = read_model(folder)
    return GroundTruthCameras(
        list(model.image_names), np.asarray(model.world_from_cam), metric=False
    )


def scene_extent(points: FloatArray) -> float:
    """The diagonal of the 1st-99th percentile bounding box of (N, 3) points (robust to the few
    far-off points every sparse model has), in their units."""
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 2:
        return float("nan")
    lo, hi = np.percentile(pts, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))


@dataclass(frozen=True)
class CameraAccuracy:
    """Estimated cameras against ground truth after a Sim(3) of the centres.

    Attributes:
        names: the images compared (registered and with ground truth), ground-truth order.
        centre_errors: (N,) camera-centre errors in ground-truth units (metres for Strecha).
        rotation_errors_deg: (N,) angle of R_gt^T R_est after the alignment's rotation, degrees.
        scale: the alignment's scale (ground-truth units per reconstruction unit).
        camera_extent: the bounding-box diagonal of the ground-truth centres compared: the
            scene extent errors are given in % of (it depends on the ground truth only).
        points_extent: the 1-99 percentile bounding-box diagonal of the reconstruction's points
            mapped into the ground-truth frame (ground-truth units); NaN without points.
    """

    names: list[str]
    centre_errors: FloatArray
    rotation_errors_deg: FloatArray
    scale: float
    camera_extent: float
    points_extent: float

    @property
    def mean_error(self) -> float:
        return float(np.mean(self.centre_errors))

    @property
    def max_error(self) -> float:
        return float(np.max(self.centre_errors))

    @property
    def mean_error_pct(self) -> float:
        """Mean centre error in % of the camera extent."""
        return 100.0 * self.mean_error / self.camera_extent

    @property
    def max_error_pct(self) -> float:
        """Largest centre error in % of the camera extent."""
        return 100.0 * self.max_error / self.camera_extent

    def as_dict(self) -> dict[str, float | int]:
        """Plain figures for JSON and printing (ground-truth units, degrees, %)."""
        return {
            "compared": len(self.names),
            "mean_centre_error": self.mean_error,
            "max_centre_error": self.max_error,
            "mean_centre_error_pct": self.mean_error_pct,
            "max_centre_error_pct": self.max_error_pct,
            "mean_rotation_error_deg": float(np.mean(self.rotation_errors_deg)),
            "max_rotation_error_deg": float(np.max(self.rotation_errors_deg)),
            "camera_extent": self.camera_extent,
            "points_extent": self.points_extent,
        }


def camera_accuracy(
    est_names: Sequence[str],
    est_world_from_cam: FloatArray,
    gt: GroundTruthCameras,
    est_points: FloatArray | None = None,
) -> CameraAccuracy:
    """Compare estimated cameras with ground truth by image name.

    Args:
        est_names: image names of the estimate (as in `gt.names`; folders are ignored).
        est_world_from_cam: (M, 4, 4) estimated camera-to-world poses, any gauge.
        gt: the ground-truth cameras.
        est_points: (P, 3) the reconstruction's points (its gauge), for the scene extent.
    Raises:
        GroundTruthError: fewer than 3 registered images have ground truth (no Sim(3)).
    """
    est = np.asarray(est_world_from_cam, dtype=np.float64)
    index = {Path(n).name: i for i, n in enumerate(est_names)}
    pairs = [(j, index[n]) for j, n in enumerate(gt.names) if n in index]
    if len(pairs) < 3:
        raise GroundTruthError(
            f"only {len(pairs)} registered images have ground truth; need 3 for a Sim(3)"
        )
    gi = np.array([p[0] for p in pairs])
    ei = np.array([p[1] for p in pairs])
    gt_c, est_c = gt.centres[gi], est[ei, :3, 3]
    R, t, s = umeyama(est_c, gt_c, with_scale=True)
    errors = np.linalg.norm(s * est_c @ R.T + t - gt_c, axis=1)
    # world_gt_from_cam = R world_est_from_cam; the rotation error is that of R_gt^T R R_est
    rel = np.einsum("nji,jk,nkl->nil", gt.world_from_cam[gi, :3, :3], R, est[ei, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    extent = float("nan")
    if est_points is not None and len(est_points):
        extent = scene_extent(s * np.asarray(est_points, dtype=np.float64) @ R.T + t)
    return CameraAccuracy(
        names=[gt.names[j] for j in gi],
        centre_errors=errors,
        rotation_errors_deg=np.degrees(np.arccos(cos)),
        scale=float(s),
        camera_extent=centre_extent(gt_c),
        points_extent=extent,
    )


def model_accuracy(model_dir: str | Path, gt: GroundTruthCameras) -> CameraAccuracy:
    """`camera_accuracy` of a COLMAP model folder (e.g. `vslam sfm`'s OUT/sparse/0)."""
    from vslam.export.colmap_adapter import read_model

    model = read_model(model_dir)
    return camera_accuracy(model.image_names, model.world_from_cam, gt, model.points)
