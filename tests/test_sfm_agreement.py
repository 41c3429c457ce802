"""Tests of vslam.eval.sfm_agreement: a trajectory's shape against an SfM reconstruction.

Unit tests build the SfM side as a known similarity of the trajectory and write it in the
format `run_sfm` writes (summary.json + trajectory_tum.txt); the data test runs the real
pipeline and the real pycolmap SfM on the first frames of ../shared/data/kitti_raw_0001.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import require_data
from scipy.spatial.transform import Rotation

from vslam.eval import read_sfm_centres, sfm_agreement, trajectory_agreement
from vslam.geometry.se3 import make_se3
from vslam.io import open_sequence, write_tum

logger = logging.getLogger(__name__)


def curve(n: int = 30) -> np.ndarray:
    """(n, 4, 4) a car-like path: 1 m steps along z, turning left by 2 degrees a step."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    heading = np.radians(2.0) * np.arange(n)
    steps = np.stack([-np.sin(heading), np.zeros(n), np.cos(heading)], axis=1)
    poses[1:, :3, 3] = np.cumsum(steps[:-1], axis=0)
    poses[:, :3, :3] = Rotation.from_rotvec(heading[:, None] * [0.0, -1.0, 0.0]).as_matrix()
    return poses


def sfm_gauge(poses: np.ndarray, scale: float = 0.05) -> np.ndarray:
    """The same path in an arbitrary SfM gauge: rotated, shifted, scaled by `scale`."""
    sfm_from_world = make_se3(
        Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix(), [3.0, -7.0, 2.5]
    )
    out = sfm_from_world @ poses
    out[:, :3, 3] = scale * out[:, :3, 3]
    return out


def write_sfm(out: Path, names: list[str], poses: np.ndarray, registered: list[int]) -> Path:
    """summary.json and trajectory_tum.txt as run_sfm writes them (stamp = image index)."""
    out.mkdir(parents=True)
    summary = {"images": names, "registered_images": len(registered), "total_images": len(names)}
    (out / "summary.json").write_text(json.dumps(summary))
    write_tum(out / "trajectory_tum.txt", poses[registered], np.asarray(registered, float))
    return out


def test_a_similar_path_agrees_exactly() -> None:
    est = curve()
    a = trajectory_agreement(est[:, :3, 3], sfm_gauge(est)[:, :3, 3])
    assert a.scale == pytest.approx(20.0, rel=1e-9)
    assert a.rms_m < 1e-9 and a.max_m < 1e-9
    assert a.path_length_m == pytest.approx(29.0, rel=1e-9)
    assert a.frames == a.registered == 30


def test_a_bent_path_is_measured() -> None:
    """One frame 0.6 m off: the max difference sees most of it, in % of the 29 m path."""
    est = curve()
    sfm = sfm_gauge(est)[:, :3, 3]
    bent = est[:, :3, 3].copy()
    bent[15] += [0.6, 0.0, 0.0]
    a = trajectory_agreement(bent, sfm)
    assert 0.5 < a.max_m < 0.6 and int(np.argmax(a.errors_m)) == 15
    assert a.max_pct == pytest.approx(100 * a.max_m / a.path_length_m)
    assert a.rms_m == pytest.approx(math.sqrt(np.mean(a.errors_m**2)))
    assert a.rms_m < a.max_m


def test_sfm_output_is_matched_by_name(tmp_path: Path) -> None:
    """Unregistered images and frames the SfM never saw (every 2nd) are left out."""
    est = curve(20)
    names = [f"{i:010d}.png" for i in range(20)]
    sfm_names = names[::2]  # SfM ran on every 2nd image
    sfm_poses = sfm_gauge(est[::2])
    out = write_sfm(tmp_path / "sfm", sfm_names, sfm_poses, [0, 1, 2, 4, 5, 6, 7, 8, 9])
    centres = read_sfm_centres(out)
    assert sorted(centres) == sorted(sfm_names[:3] + sfm_names[4:])
    np.testing.assert_allclose(centres[names[8]], sfm_poses[4, :3, 3], atol=1e-6)
    a = sfm_agreement(est, names, out)
    assert a.frames == 20 and a.registered == 9
    np.testing.assert_array_equal(a.rows, [0, 2, 4, 8, 10, 12, 14, 16, 18])
    assert a.scale == pytest.approx(20.0, rel=1e-5) and a.max_m < 1e-4
    assert a.path_length_m == pytest.approx(18.0, rel=1e-3)  # rows 0 to 18 along the arc


def test_bad_sfm_output(tmp_path: Path) -> None:
    est = curve(6)
    names = [f"{i}.png" for i in range(6)]
    with pytest.raises(ValueError, match="summary.json: SfM summary is missing"):
        sfm_agreement(est, names, tmp_path / "none")
    out = write_sfm(tmp_path / "two", names, sfm_gauge(est), [0, 3])
    with pytest.raises(ValueError, match="registered 2 of the trajectory's 6 frames"):
        sfm_agreement(est, names, out)
    (out / "summary.json").write_text("{not json")
    with pytest.raises(ValueError, match="not an SfM summary"):
        read_sfm_centres(out)
    out = write_sfm(tmp_path / "index", names[:3], sfm_gauge(est), [0, 1, 4])
    with pytest.raises(ValueError, match="timestamp 4.0 is not the index"):
        read_sfm_centres(out)
    with pytest.raises(ValueError, match="5 image names for 6 poses"):
        sfm_agreement(est, names[:5], out)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "summary.json").write_text(json.dumps({"images": names, "registered_images": 0}))
    assert read_sfm_centres(empty) == {}


# --------------------------------------------------------------------------- real data
#: The first 20 frames (about 25 m). With COLMAP's default initial-pair tests (forward motion at
#: most 0.95 of the baseline, a 16 degree triangulation angle) pycolmap finds no first pair on
#: this straight drive, so they are relaxed as for any car.
RAW_FRAMES, SFM_STEP = 20, 1


@pytest.mark.data
def test_pipeline_and_sfm_agree_on_kitti_raw_0001(tmp_path: Path) -> None:
    """vslam (`kitti` preset) and pycolmap of the left images have the same shape to within
    0.5 % of the path (RMS; 1 % at worst) after a Sim(3)."""
    from vslam.pipeline.pipeline import Pipeline, PipelineConfig
    from vslam.sfm import run_sfm

    root = require_data("kitti_raw_0001")
    seq = open_sequence(root, max_frames=RAW_FRAMES)
    t0 = time.perf_counter()
    result = Pipeline(seq.camera, PipelineConfig.preset("kitti")).run(seq)
    t_pipeline = time.perf_counter() - t0
    images = tmp_path / "images"
    images.mkdir()
    for p in seq.left_paths[::SFM_STEP]:
        os.symlink(p.resolve(), images / p.name)
    t0 = time.perf_counter()
    summary = run_sfm(
        images,
        tmp_path / "sfm",
        camera_mode="single",
        max_image_size=800,
        max_num_features=4096,
        init_max_forward_motion=1.0,
        init_min_tri_angle_deg=4.0,
    )
    t_sfm = time.perf_counter() - t0
    sfm_images = len(seq.left_paths[::SFM_STEP])
    assert summary["registered_images"] >= sfm_images - 2, summary.get("message")

    names = [seq.left_paths[i].name for i in result.frame_indices]
    a = sfm_agreement(result.world_from_cam, names, tmp_path / "sfm")
    figures = (
        f"kitti_raw_0001[:{RAW_FRAMES}:{SFM_STEP}]: {a.registered}/{a.frames} compared, path "
        f"{a.path_length_m:.2f} m, RMS {a.rms_m:.3f} m ({a.rms_pct:.2f} %), max {a.max_m:.3f} m "
        f"({a.max_pct:.2f} %), {a.scale:.3f} m per SfM unit; pipeline {t_pipeline:.1f} s, "
        f"SfM {t_sfm:.1f} s"
    )
    logger.info(figures)
    assert a.registered >= sfm_images - 2, figures
    assert a.path_length_m > 15.0, figures  # the car moves about 1.2 m a frame
    assert a.rms_pct < 0.5 and a.max_pct < 1.0, figures
