"""Tests for the rendered street along real KITTI 00 poses (vslam.synthetic.street)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_render import stereo_disparity_errors

from vslam.config import ConfigError
from vslam.synthetic.render import (
    RenderConfig,
    cached_sequence,
    render_depth,
    render_frame,
    stereo_camera,
    trajectory,
)
from vslam.synthetic.rig import KITTI00_POSES_ENV, kitti00_config
from vslam.synthetic.scenes import load_kitti_poses
from vslam.synthetic.street import MIN_CLEARANCE, street_plan

# Validation and camera fields only: nothing reads this poses file.
UNREAD = kitti00_config("KITTI_00_gt.txt")


@pytest.fixture
def poses_file(kitti00_poses: Path) -> str:
    return str(kitti00_poses)


@pytest.fixture
def preset(poses_file: str) -> RenderConfig:
    return kitti00_config(poses_file)


@pytest.fixture
def half(preset: RenderConfig) -> RenderConfig:
    """Half the KITTI image size: the same street and textures, a quarter of the pixels."""
    return preset.resized(620, 188)


def test_kitti00_preset_follows_the_poses(poses_file: str, preset: RenderConfig) -> None:
    cam = stereo_camera(preset)
    assert (cam.width, cam.height) == (1241, 376)
    assert cam.left.fx == pytest.approx(718.856) and cam.left.fy == pytest.approx(718.856)
    assert (cam.left.cx, cam.left.cy) == pytest.approx((607.1928, 185.2157))
    assert cam.baseline == pytest.approx(0.5372) and preset.rate_hz == 10.0
    t, poses = trajectory(preset)
    gt = load_kitti_poses(poses_file)
    assert poses.shape == (601, 4, 4) and np.array_equal(poses, gt[:601])
    assert np.allclose(np.diff(t), 0.1)
    later = preset.with_(first_frame=100, num_frames=5)
    assert np.array_equal(trajectory(later)[1], gt[100:105])
    with pytest.raises(ConfigError, match="4541 poses"):
        trajectory(preset.with_(first_frame=4540, num_frames=2))


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"scene": "street", "trajectory": "circle"}, "poses"),
        ({"scene": "room", "trajectory": "poses"}, "street"),
        ({"poses_file": None}, "poses_file"),
        ({"scene": "forest"}, "scene must be"),
        ({"first_frame": -1}, "first_frame"),
    ],
)
def test_street_config_validation(changes: dict, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        UNREAD.with_(**changes)


def test_nothing_but_the_ground_comes_near_the_path(poses_file: str) -> None:
    plan = street_plan(poses_file, UNREAD.camera_height, UNREAD.seed)
    for kind, least in (("ground", 2000), ("building", 400), ("far", 100), ("car", 100)):
        assert plan.count(kind) >= least, kind
    path = load_kitti_poses(poses_file)[:, :3, 3]
    tree = cKDTree(path[:, [0, 2]])
    solid = plan.kind != 0
    # points every 0.25 m along every edge of every non-ground quad
    s = np.linspace(0.0, 1.0, 200)
    corners = plan.corners[solid]
    edges = corners[:, [1, 2, 3, 0]] - corners
    pts = corners[:, :, None, :] + edges[:, :, None, :] * s[None, None, :, None]
    d, _ = tree.query(pts.reshape(-1, 3)[:, [0, 2]])
    assert d.min() >= MIN_CLEARANCE
    # the rendered frames run camera_height (give or take the tiles' fit) above the ground
    ground = plan.kind == 0
    o, a, b = plan.origin[ground], plan.axis_s[ground], plan.axis_t[ground]
    heights = []
    for x, y, z in path[:601:10]:
        # (s, t) of the point's vertical line on every triangle's plane; keep the one it meets
        det = a[:, 0] * b[:, 2] - a[:, 2] * b[:, 0]
        s_ = ((x - o[:, 0]) * b[:, 2] - (z - o[:, 2]) * b[:, 0]) / det
        t_ = (a[:, 0] * (z - o[:, 2]) - a[:, 2] * (x - o[:, 0])) / det
        inside = (s_ >= 0) & (t_ >= 0) & (s_ / plan.size_s[ground] + t_ / plan.size_t[ground] <= 1)
        assert inside.any()
        k = np.flatnonzero(inside)[0]
        heights.append(o[k, 1] + s_[k] * a[k, 1] + t_[k] * b[k, 1] - y)
    heights = np.array(heights)
    assert np.all((heights > 1.1) & (heights < 2.2)), heights
    assert np.median(np.abs(heights - UNREAD.camera_height)) < 0.2


def test_street_depth_agrees_with_stereo_and_has_far_points(half: RenderConfig) -> None:
    cfg = half.with_(num_frames=300)
    _, poses = trajectory(cfg)
    errors, depths = [], []
    for i in (0, 1, 250):  # a straight, the next frame, a turn
        left, right = render_frame(cfg, i)
        assert 40 < left.mean() < 220 and left.std() > 30
        depth = render_depth(cfg, poses[i])
        horizon_45m = int(cfg.principal_point[1] + cfg.fy * cfg.camera_height / 45.0)
        assert np.isfinite(depth[horizon_45m:]).all()  # ground, no cracks, up to 45 m ahead
        corners = cv2.goodFeaturesToTrack(left, 1000, 0.01, 5).reshape(-1, 2).astype(int)
        depths.extend(depth[corners[:, 1], corners[:, 0]])
        errors.extend(stereo_disparity_errors(cfg, poses[i], left, right))
    errors = np.abs(np.array(errors))
    assert errors.size >= 200
    assert np.mean(errors < 0.5) > 0.9, np.percentile(errors, [50, 90])
    depths = np.array(depths)
    assert np.mean((depths > 20) & (depths < 60)) > 0.2  # far points, as on real roads
    assert np.mean(depths < 12) > 0.2
    assert np.mean(~np.isfinite(depths)) < 0.05


def test_street_renders_are_deterministic_and_cached(
    poses_file: str, half: RenderConfig, tmp_path: Path
) -> None:
    cfg = half.resized(310, 94).with_(num_frames=2, first_frame=40)
    first = cached_sequence(cfg, tmp_path)
    assert first.name.startswith("poses-")
    gt = np.loadtxt(first / "groundtruth.txt", comments="#")
    assert np.allclose(gt[:, 1:4], load_kitti_poses(poses_file)[40:42, :3, 3], atol=1e-6)
    png = cv2.imread(str(first / "left" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(png, render_frame(cfg, 1)[0])


def test_the_kitti00_preset_reads_no_path_into_the_checkout(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # It built ../shared/data/... from the library's own location; now the file is passed.
    monkeypatch.delenv(KITTI00_POSES_ENV, raising=False)
    with pytest.raises(ConfigError, match=f"--poses FILE.*{KITTI00_POSES_ENV}=FILE"):
        RenderConfig.preset("kitti00")


def test_the_kitti00_poses_reached_through_a_symlink(
    kitti00_poses: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A checkout whose sibling `shared` is a symlink (4 tests errored there): the preset takes
    # the file it is given through the link, and paths are compared resolved.
    shared = kitti00_poses.parents[2]  # .../shared (data/kitti00_gt/KITTI_00_gt.txt below it)
    (tmp_path / "shared").symlink_to(shared, target_is_directory=True)
    linked = tmp_path / "shared" / kitti00_poses.relative_to(shared)
    monkeypatch.setenv(KITTI00_POSES_ENV, str(linked))
    config = RenderConfig.preset("kitti00").with_(first_frame=100, num_frames=5)
    assert Path(config.poses_file).resolve() == kitti00_poses.resolve()
    assert config == kitti00_config(linked).with_(first_frame=100, num_frames=5)
    _, poses = trajectory(config)
    assert np.array_equal(poses, load_kitti_poses(str(kitti00_poses))[100:105])
