"""Camera models, SE(3) helpers and GTSAM adapters: round trips as properties."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from vslam.geometry import (
    PinholeCamera,
    StereoCamera,
    check_poses,
    check_se3,
    exp_se3,
    invert_se3,
    look_at,
    matrix_from_quat_xyzw,
    quat_xyzw_from_matrix,
    transform_points,
)
from vslam.geometry.gtsam_adapter import (
    cal3_s2_stereo,
    matrix_from_pose3,
    pose3_from_matrix,
    stereo_point2,
)

CAM = PinholeCamera(fx=450.0, fy=440.0, cx=319.5, cy=239.5, width=640, height=480)
STEREO = StereoCamera(CAM, baseline=0.3)
finite = st.floats(-1.0, 1.0, allow_nan=False)
twists = arrays(np.float64, 6, elements=st.floats(-3.0, 3.0, allow_nan=False))
points_in_front = arrays(np.float64, (20, 3), elements=st.floats(-5.0, 5.0, allow_nan=False)).map(
    lambda p: p + np.array([0.0, 0.0, 10.0])
)

settings.register_profile("vslam", derandomize=True, max_examples=50, deadline=None)
settings.load_profile("vslam")


@given(points_in_front)
def test_pinhole_project_unproject_round_trip(points: np.ndarray) -> None:
    uv = CAM.project(points)
    rays = CAM.unproject(uv)
    np.testing.assert_allclose(rays * points[:, 2:3], points, atol=1e-9)


@given(points_in_front)
def test_stereo_project_triangulate_round_trip(points: np.ndarray) -> None:
    meas = STEREO.project(points)
    np.testing.assert_allclose(STEREO.triangulate(meas), points, rtol=1e-9, atol=1e-9)


@given(points_in_front)
def test_stereo_projection_matches_gtsam(points: np.ndarray) -> None:
    cam = gtsam.StereoCamera(gtsam.Pose3(), cal3_s2_stereo(STEREO))
    ours = STEREO.project(points)
    for p, m in zip(points, ours, strict=True):
        sp = cam.project(gtsam.Point3(*p))
        np.testing.assert_allclose([sp.uL(), sp.uR(), sp.v()], m, atol=1e-9)


def test_invalid_depth_and_disparity_give_nan() -> None:
    assert np.isnan(CAM.project(np.array([[0.0, 0.0, -1.0]]))).all()
    tri = STEREO.triangulate(np.array([[100.0, 100.0, 50.0], [100.0, 101.0, 50.0]]))
    assert np.isnan(tri).all()


def test_bad_calibration_is_rejected() -> None:
    with pytest.raises(ValueError, match="focal"):
        PinholeCamera(fx=-1.0, fy=1.0, cx=0.0, cy=0.0)
    with pytest.raises(ValueError, match="baseline"):
        StereoCamera(CAM, baseline=0.0)
    with pytest.raises(ValueError, match="finite"):
        PinholeCamera(fx=float("nan"), fy=1.0, cx=0.0, cy=0.0)


def test_distortion_round_trip() -> None:
    cam = PinholeCamera(450.0, 450.0, 320.0, 240.0, 640, 480, dist=(-0.2, 0.05, 0.001, -0.001))
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-2, 2, (50, 2)), rng.uniform(4, 8, 50)])
    rays = cam.unproject(cam.project(pts))
    np.testing.assert_allclose(rays[:, :2], pts[:, :2] / pts[:, 2:3], atol=1e-6)


@given(twists)
def test_se3_inverse_and_gtsam_round_trip(xi: np.ndarray) -> None:
    world_from_cam = exp_se3(xi)
    np.testing.assert_allclose(world_from_cam @ invert_se3(world_from_cam), np.eye(4), atol=1e-12)
    back = matrix_from_pose3(pose3_from_matrix(world_from_cam))
    np.testing.assert_allclose(back, world_from_cam, atol=1e-12)
    p = np.array([[1.0, 2.0, 3.0]])
    gp = pose3_from_matrix(world_from_cam).transformFrom(gtsam.Point3(*p[0]))
    np.testing.assert_allclose(transform_points(world_from_cam, p)[0], gp, atol=1e-12)


@given(twists)
def test_quaternion_round_trip(xi: np.ndarray) -> None:
    R = exp_se3(xi)[:3, :3]
    q = quat_xyzw_from_matrix(R)
    assert q[3] >= 0
    np.testing.assert_allclose(matrix_from_quat_xyzw(q), R, atol=1e-12)


def test_stereo_point2_adapter() -> None:
    sp = stereo_point2(np.array([10.0, 4.0, 7.0]))
    assert (sp.uL(), sp.uR(), sp.v()) == (10.0, 4.0, 7.0)


def test_look_at_points_the_optical_axis() -> None:
    world_from_cam = look_at([5.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(world_from_cam[:3, 2], [-1.0, 0.0, 0.0], atol=1e-12)
    # world up (+z) appears up in the image (-y camera axis)
    np.testing.assert_allclose(world_from_cam[:3, 1], [0.0, 0.0, -1.0], atol=1e-12)
    uv = CAM.project(transform_points(invert_se3(world_from_cam), np.zeros((1, 3))))
    np.testing.assert_allclose(uv[0], [CAM.cx, CAM.cy], atol=1e-9)


def test_check_poses_names_what_is_wrong_and_where() -> None:
    rng = np.random.default_rng(3)
    poses = np.stack([exp_se3(rng.normal(size=6)) for _ in range(5)])
    assert check_poses(poses).shape == (5, 4, 4)
    with pytest.raises(ValueError, match=r"must be an \(N, 4, 4\) array"):
        check_poses(poses[0])
    bad = poses.copy()
    bad[3, 0, 1] = np.nan
    with pytest.raises(ValueError, match=r"track has non-finite entries at pose indices \[3\]"):
        check_poses(bad, "track")
    bad = poses.copy()
    bad[[1, 4], :3, :3] *= -1.0  # reflections: orthogonal, det -1
    with pytest.raises(ValueError, match=r"not orthonormal at pose indices \[1, 4\]"):
        check_poses(bad)
    bad = poses.copy()
    bad[2, 3] = [0.0, 0.0, 0.1, 1.0]
    with pytest.raises(ValueError, match=r"last row must be \[0, 0, 0, 1\] at pose indices \[2\]"):
        check_poses(bad)
    slightly = poses.copy()
    slightly[0, :3, :3] *= 1.0 + 5e-5  # within a loose file tolerance, not the default one
    assert check_poses(slightly, atol=1e-3) is not None
    with pytest.raises(ValueError, match="not orthonormal"):
        check_poses(slightly)


def test_check_se3_is_the_single_pose_form() -> None:
    T = exp_se3([0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(check_se3(T), T)
    with pytest.raises(ValueError, match=r"must be a \(4, 4\) matrix"):
        check_se3(T[None])
    T[1, 1] = np.inf
    with pytest.raises(ValueError, match="^guess has non-finite entries$"):
        check_se3(T, "guess")
