"""Agreement of a metric trajectory with a structure-from-motion reconstruction of its images.

For clips without ground truth: `vslam sfm` (pycolmap) of the left images gives the camera
centres up to a similarity, so the trajectory is compared by shape only. The SfM centres are
mapped onto the estimate by a least-squares Sim(3) (Umeyama), which puts the differences in the
estimate's metres; the scale of that map says how many metres one SfM unit is.

`sfm_agreement` reads what `vslam.sfm.run_sfm` writes (summary.json lists the images in order,
trajectory_tum.txt has one row per registered image with the image's index as its timestamp),
so it needs no pycolmap.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vslam.eval.align import MIN_POSES, TRAJECTORY_ATOL, umeyama
from vslam.geometry.se3 import check_poses
from vslam.io.trajectory import read_tum
from vslam.types import FloatArray

SUMMARY_FILE, TRAJECTORY_FILE = "summary.json", "trajectory_tum.txt"


@dataclass(frozen=True)
class SfmAgreement:
    """How well a trajectory's shape matches an SfM reconstruction of the same frames.

    Attributes:
        frames: rows of the trajectory compared against.
        registered: of those, the frames the SfM registered (the ones compared).
        rows: (registered,) the trajectory rows compared, increasing.
        errors_m: (registered,) position difference of each, metres, after the Sim(3).
        rms_m, max_m: RMS and largest of `errors_m`, metres.
        path_length_m: the trajectory's path length over the compared rows, metres.
        rms_pct, max_pct: `rms_m`, `max_m` in % of `path_length_m`.
        scale: metres per SfM unit (the Sim(3) scale from SfM to the trajectory).
    """

    frames: int
    registered: int
    rows: NDArray[np.int64]
    errors_m: FloatArray
    rms_m: float
    max_m: float
    path_length_m: float
    rms_pct: float
    max_pct: float
    scale: float


def read_sfm_centres(sfm_dir: str | Path) -> dict[str, FloatArray]:
    """Camera centres (SfM units, the reconstruction's gauge) by image name, of a `run_sfm` output.

    Args:
        sfm_dir: the `out_dir` of `vslam sfm` / `run_sfm`.
    Returns:
        {image name relative to the image folder: (3,) centre} for every registered image.
    Raises:
        ValueError: summary.json or trajectory_tum.txt is missing or malformed, or a row's
            index is not one of the summary's images.
    """
    root = Path(sfm_dir)
    summary_path = root / SUMMARY_FILE
    if not summary_path.is_file():
        raise ValueError(f"{summary_path}: SfM summary is missing")
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
        names = [str(n) for n in summary["images"]]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{summary_path}: not an SfM summary with an image list ({exc})") from exc
    if not summary.get("registered_images"):
        return {}
    trajectory = read_tum(root / TRAJECTORY_FILE)
    centres: dict[str, FloatArray] = {}
    for stamp, pose in zip(trajectory.timestamps.tolist(), trajectory.poses, strict=True):
        index = int(round(stamp))
        if stamp != index or not 0 <= index < len(names):
            raise ValueError(
                f"{root / TRAJECTORY_FILE}: timestamp {stamp!r} is not the index of one of the "
                f"{len(names)} images of {SUMMARY_FILE}"
            )
        centres[names[index]] = pose[:3, 3].copy()
    return centres


def trajectory_agreement(positions: np.ndarray, sfm_positions: np.ndarray) -> SfmAgreement:
    """Agreement of (N, 3) metric positions with the (N, 3) SfM centres of the same frames.

    Raises:
        ValueError: shapes differ, N < 3, non-finite or degenerate (coincident) positions.
    """
    est = np.asarray(positions, dtype=np.float64)
    sfm = np.asarray(sfm_positions, dtype=np.float64)
    R, t, s = umeyama(sfm, est, with_scale=True)
    errors = np.linalg.norm(s * sfm @ R.T + t - est, axis=1)
    length = float(np.linalg.norm(np.diff(est, axis=0), axis=1).sum())
    rms = float(np.sqrt(np.mean(errors**2)))
    worst = float(errors.max())
    pct = (lambda e: 100.0 * e / length) if length > 0 else (lambda e: math.nan)
    return SfmAgreement(
        frames=len(est),
        registered=len(est),
        rows=np.arange(len(est), dtype=np.int64),
        errors_m=errors,
        rms_m=rms,
        max_m=worst,
        path_length_m=length,
        rms_pct=pct(rms),
        max_pct=pct(worst),
        scale=float(s),
    )


def sfm_agreement(
    world_from_cam: np.ndarray, image_names: Sequence[str], sfm_dir: str | Path
) -> SfmAgreement:
    """Agreement of a trajectory with the `run_sfm` reconstruction in `sfm_dir`.

    Args:
        world_from_cam: (N, 4, 4) poses, metres.
        image_names: (N,) the SfM image name of each row (its left image's file name relative to
            the folder SfM ran on). Rows whose image SfM did not register, or that it was not
            given (e.g. every 2nd frame), are left out.
        sfm_dir: the `run_sfm` output folder.
    Raises:
        ValueError: mismatched lengths, bad poses, a bad SfM output, or fewer than 3 rows
            registered by the SfM.
    """
    poses = check_poses(world_from_cam, "trajectory", atol=TRAJECTORY_ATOL)
    if len(image_names) != len(poses):
        raise ValueError(f"{len(image_names)} image names for {len(poses)} poses")
    centres = read_sfm_centres(sfm_dir)
    rows = np.array([i for i, n in enumerate(image_names) if n in centres], dtype=np.int64)
    if len(rows) < MIN_POSES:
        raise ValueError(
            f"{sfm_dir}: the SfM registered {len(rows)} of the trajectory's {len(poses)} frames; "
            f"at least {MIN_POSES} are needed to compare"
        )
    sfm = np.array([centres[image_names[i]] for i in rows])
    result = trajectory_agreement(poses[rows, :3, 3], sfm)
    return dataclasses.replace(result, frames=len(poses), registered=len(rows), rows=rows)
