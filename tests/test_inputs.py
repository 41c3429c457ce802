"""Inputs users bring (issue 29): ROS 1 / ROS 2 bags (`vslam run BAG --left --right`), camera
files (`--calib`: KITTI calib.txt, ORB-SLAM3 and stella_vslam settings) and `--config` files.

Every bag and settings file is written into tmp_path here, from the bundled synthetic sample or
from a few frames of ../shared/data/kitti_seqA (those tests skip without it, and fail when
VSLAM_REQUIRE_DATA=1). Runs use the synchronous back end and few frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bag_helpers import LEFT, RIGHT, write_bag
from conftest import SAMPLE
from typer.testing import CliRunner

from vslam.cli import app
from vslam.config import ConfigError
from vslam.eval import evaluate
from vslam.io import SequenceError, open_sequence, read_kitti
from vslam.io.rosbag import BagSequence
from vslam.io.settings import read_camera_file
from vslam.overrides import apply_overrides, read_config_file
from vslam.pipeline import PipelineConfig

runner = CliRunner()
SAMPLE_FRAMES = 12


def invoke(*args: str | Path):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def assert_failed(result, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in result.stderr, f"{fragment!r} not in {result.stderr!r}"


def assert_tracks(out: Path, groundtruth: np.ndarray, tol_m: float) -> None:
    """The run in `out` followed `groundtruth` ((N, 4, 4), frame by frame) within tol_m."""
    poses = read_kitti(out / "trajectory_kitti.txt")
    assert len(poses) == len(groundtruth)
    assert evaluate(poses, groundtruth)["ate"]["rmse_m"] < tol_m
    assert (out / "report.html").is_file()


@pytest.fixture(scope="module")
def sample():  # noqa: ANN201
    return open_sequence(SAMPLE, max_frames=SAMPLE_FRAMES)


@pytest.fixture(scope="module")
def ros2_bag(sample, tmp_path_factory: pytest.TempPathFactory) -> Path:  # noqa: ANN001
    """A ROS 2 bag (sqlite3) of the sample's first frames, with camera_info topics."""
    return write_bag(
        tmp_path_factory.mktemp("bags") / "sample", list(sample), sample.camera, ros2=True
    )


def test_ros2_bag_with_camera_info(ros2_bag: Path, sample, tmp_path: Path) -> None:  # noqa: ANN001
    bag = BagSequence(ros2_bag, LEFT, RIGHT)
    assert len(bag) == SAMPLE_FRAMES and bag.camera == sample.camera
    np.testing.assert_array_equal(bag.frame(5).right, sample.frame(5).right)
    out = tmp_path / "out"
    args = ("run", ros2_bag, "--left", LEFT, "--right", RIGHT, "--out", out, "--sync-backend")
    result = invoke(*args, "--no-progress", "--preset", "synthetic")
    assert result.exit_code == 0, result.output
    assert "rosbag layout" in result.stderr
    assert_tracks(out, sample.groundtruth, tol_m=0.02)


def test_bag_errors_name_the_topic_and_the_fix(sample, tmp_path: Path) -> None:  # noqa: ANN001
    bag = write_bag(tmp_path / "plain", list(sample)[:3], None, ros2=False)  # no camera_info
    out = tmp_path / "out"
    result = invoke("run", bag, "--left", LEFT, "--right", "/nope", "--out", out)
    assert_failed(result, "--right /nope: no such topic", LEFT, RIGHT)
    assert_failed(invoke("run", bag, "--right", RIGHT, "--out", out), "needs --left TOPIC")
    assert_failed(
        invoke("run", bag, "--left", LEFT, "--right", RIGHT, "--out", out),
        "no calibration",
        "camera_info",
        "--calib",
    )
    assert_failed(invoke("run", SAMPLE, "--left", LEFT, "--out", out), "not one")
    assert not out.exists()


def orbslam3_settings(calib: Path, size: tuple[int, int], dest: Path, new: bool) -> Path:
    """An ORB-SLAM3 stereo settings file of the KITTI camera in `calib` (old or 1.0 format)."""
    cam = read_camera_file(calib, size)
    p = cam.left
    if new:
        text = (
            '%YAML:1.0\nFile.version: "1.0"\nCamera.type: "PinHole"\n'
            f"Camera1.fx: {p.fx}\nCamera1.fy: {p.fy}\nCamera1.cx: {p.cx}\nCamera1.cy: {p.cy}\n"
            "Camera1.k1: 0.0\nCamera1.k2: 0.0\nCamera1.p1: 0.0\nCamera1.p2: 0.0\n"
            f"Stereo.b: {cam.baseline}\nStereo.ThDepth: 40.0\n"
        )
    else:
        text = (
            '%YAML:1.0\nCamera.type: "PinHole"\n'
            f"Camera.fx: {p.fx}\nCamera.fy: {p.fy}\nCamera.cx: {p.cx}\nCamera.cy: {p.cy}\n"
            "Camera.k1: 0.0\nCamera.k2: 0.0\nCamera.p1: 0.0\nCamera.p2: 0.0\n"
            f"Camera.bf: {p.fx * cam.baseline}\nThDepth: 35\nORBextractor.nFeatures: 2000\n"
        )
    text += f"Camera.width: {size[0]}\nCamera.height: {size[1]}\nCamera.fps: 10.0\n"
    dest.write_text(text)
    return dest


def stella_settings(camera, dest: Path) -> Path:  # noqa: ANN001
    p = camera.left
    dest.write_text(
        'Camera:\n  name: "sample"\n  setup: "stereo"\n  model: "perspective"\n'
        f"  fx: {p.fx}\n  fy: {p.fy}\n  cx: {p.cx}\n  cy: {p.cy}\n"
        "  k1: 0.0\n  k2: 0.0\n  p1: 0.0\n  p2: 0.0\n  k3: 0.0\n  fps: 10.0\n"
        f"  cols: {camera.width}\n  rows: {camera.height}\n"
        f"  focal_x_baseline: {p.fx * camera.baseline}\n  color_order: Gray\n"
        "Feature:\n  scale_factor: 1.2\n  num_levels: 8\n"
    )
    return dest


@pytest.mark.data
def test_ros1_bag_of_kitti_with_orbslam3_settings(kitti_seq_a: Path, tmp_path: Path) -> None:
    """A ROS 1 bag of kitti_seqA's first frames, bgr8 images, no camera_info: the camera
    comes from --calib, a KITTI calib.txt or an ORB-SLAM3 settings file of either format."""
    seq = open_sequence(kitti_seq_a, max_frames=6)
    size = (seq.camera.width, seq.camera.height)
    bag = write_bag(tmp_path / "kitti", list(seq), None, ros2=False, encoding="bgr8")
    for new in (False, True):
        settings = orbslam3_settings(
            kitti_seq_a / "calib.txt", size, tmp_path / f"o{new}.yaml", new
        )
        cam = read_camera_file(settings, size)
        assert (cam.width, cam.height) == size and cam.left.fx == pytest.approx(seq.camera.left.fx)
        assert cam.baseline == pytest.approx(seq.camera.baseline, rel=1e-9)
    out = tmp_path / "out"
    args = ("run", bag, "--left", LEFT, "--right", RIGHT, "--out", out, "--no-progress")
    result = invoke(*args, "--calib", settings, "--preset", "kitti", "--sync-backend")
    assert result.exit_code == 0, result.output
    assert_tracks(out, seq.groundtruth, tol_m=0.1)
    read_camera_file(kitti_seq_a / "calib.txt", size)  # the calib.txt reads too


def test_settings_files_that_cannot_be_used(tmp_path: Path, sample) -> None:  # noqa: ANN001
    size = (sample.camera.width, sample.camera.height)
    distorted = tmp_path / "d.yaml"
    distorted.write_text("Camera.fx: 200\nCamera.fy: 200\nCamera.cx: 160\nCamera.cy: 120\n"
                         "Camera.k1: -0.28\nCamera.bf: 24\n")  # fmt: skip
    with pytest.raises(SequenceError, match="Camera.k1 = -0.28: the camera has distortion"):
        read_camera_file(distorted, size)
    euroc = tmp_path / "e.yaml"
    euroc.write_text("Camera1.fx: 458\nCamera2.fx: 457\nStereo.T_c1_c2: {rows: 4}\n")
    with pytest.raises(SequenceError, match="unrectified pair"):
        read_camera_file(euroc, size)
    wrong = stella_settings(sample.camera, tmp_path / "s.yaml")
    with pytest.raises(SequenceError, match="but the images are 640x480"):
        read_camera_file(wrong, (640, 480))


def test_config_file_with_a_stella_camera_and_overrides(sample, tmp_path: Path) -> None:  # noqa: ANN001
    """--config: a preset, the camera from a stella_vslam file beside it, and pipeline
    overrides that reach the run's stored config."""
    from vslam.mapio import load_map

    stella_settings(sample.camera, tmp_path / "stella.yaml")
    config = tmp_path / "run.yaml"
    config.write_text(
        "preset: synthetic\ncamera: stella.yaml\n"
        "pipeline:\n  frontend: {max_features: 900, fast_threshold: 18}\n  final_iterations: 2\n"
    )
    conf = read_config_file(config)
    assert conf.read_camera((sample.camera.width, sample.camera.height)) == sample.camera
    out = tmp_path / "out"
    args = ("run", SAMPLE, "--config", config, "--max-frames", SAMPLE_FRAMES)
    result = invoke(*args, "--out", out, "--no-progress", "--sync-backend")
    assert result.exit_code == 0, result.output
    stored = load_map(out).config
    assert stored.frontend.max_features == 900 and stored.frontend.fast_threshold == 18
    assert stored.final_iterations == 2
    assert_tracks(out, sample.groundtruth, tol_m=0.02)


def test_config_overrides_are_checked(tmp_path: Path) -> None:
    base = PipelineConfig.preset("synthetic")
    assert apply_overrides(base, {"backend": {}}).backend == base.backend
    with pytest.raises(ConfigError, match=r"unknown setting pipeline\.frontend\.max_feature;"):
        apply_overrides(base, {"frontend": {"max_feature": 10}})
    with pytest.raises(ConfigError, match=r"pipeline\.frontend\.fast_threshold must be int"):
        apply_overrides(base, {"frontend": {"fast_threshold": "high"}})
    bad = tmp_path / "bad.yaml"
    bad.write_text("presett: kitti\n")
    result = invoke("run", SAMPLE, "--config", bad, "--out", tmp_path / "o")
    assert_failed(result, "unknown key(s) presett")
