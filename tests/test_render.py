"""Tests for the rendered synthetic stereo sequences (vslam.synthetic.render)."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
import yaml

from vslam.config import ConfigError
from vslam.geometry.se3 import check_se3, invert_se3, matrix_from_quat_xyzw, rotation_angle
from vslam.synthetic.render import (
    RenderConfig,
    cached_sequence,
    render_depth,
    render_frame,
    render_frames,
    render_image,
    right_camera_pose,
    stereo_camera,
    trajectory,
    write_sequence,
)
from vslam.synthetic.rig import block_distance, loop_path
from vslam.synthetic.room import build_scene

# Same scene (seed, room, pillars, texel size) as the default config: the texture cache is shared.
SMALL = RenderConfig().resized(160, 120)
MEDIUM = RenderConfig().resized(320, 240)


def _strong_pixels(
    img: np.ndarray, depth: np.ndarray, margin: int, max_corners: int = 300
) -> np.ndarray:
    """(K, 2) int (u, v) textured pixels away from the border and from depth discontinuities."""
    pts = cv2.goodFeaturesToTrack(img, max_corners, 0.01, 4)
    assert pts is not None
    uv = np.rint(pts.reshape(-1, 2)).astype(int)
    h, w = img.shape
    keep = []
    for u, v in uv:
        if not (margin <= u < w - margin and margin <= v < h - margin):
            continue
        patch = depth[v - 4 : v + 5, u - 4 : u + 5]
        if np.isfinite(patch).all() and patch.max() / patch.min() < 1.03:
            keep.append((u, v))
    return np.array(keep, dtype=int).reshape(-1, 2)


def _subpixel_peak(scores: np.ndarray, idx: int) -> float:
    if 0 < idx < len(scores) - 1:
        a, b, c = scores[idx - 1], scores[idx], scores[idx + 1]
        den = a - 2 * b + c
        if den < 0:
            return idx + 0.5 * (a - c) / den
    return float(idx)


def _ray_cast_reference(
    config: RenderConfig, world_from_cam: np.ndarray, with_block: bool = True
) -> np.ndarray:
    """(H, W) analytic z-depth: exit of the room box, nearest entry of any pillar or block box."""
    cam = stereo_camera(config).left
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    rays_cam = np.stack(
        [(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1
    )  # z = 1, so the ray parameter is the z-depth
    R, o = world_from_cam[:3, :3], world_from_cam[:3, 3]
    d = rays_cam @ R.T
    sx, sy, sz = config.room_size
    lo = np.array([-sx / 2, -sy / 2, 0.0])
    hi = np.array([sx / 2, sy / 2, sz])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_exit = np.where(d > 0, (hi - o) / d, np.where(d < 0, (lo - o) / d, np.inf)).min(axis=-1)
        best = t_exit
        boxes = build_scene(config).pillars.tolist()
        if with_block and config.block_size[0] > 0:
            boxes.append([0.0, 0.0, config.block_size[0] / 2, config.block_size[1] / 2])
        for cx, cy, hx, hy in boxes:
            blo = np.array([cx - hx, cy - hy])
            bhi = np.array([cx + hx, cy + hy])
            t1 = (blo - o[:2]) / d[..., :2]
            t2 = (bhi - o[:2]) / d[..., :2]
            t_near = np.minimum(t1, t2).max(axis=-1)
            t_far = np.maximum(t1, t2).min(axis=-1)
            hit = (t_near <= t_far) & (t_near > 0)
            best = np.where(hit & (t_near < best), t_near, best)
    return best


def test_config_validation_and_camera() -> None:
    cam = stereo_camera(RenderConfig())
    assert (cam.width, cam.height) == (640, 480)
    assert cam.left.cx == pytest.approx(319.5) and cam.left.cy == pytest.approx(239.5)
    assert cam.baseline == pytest.approx(0.12)
    assert SMALL.fx == pytest.approx(112.5) and SMALL.width == 160
    with pytest.raises(ValueError):
        RenderConfig(trajectory="spiral")
    with pytest.raises(ValueError):
        RenderConfig(radius=6.0)
    T = np.eye(4)
    assert np.allclose(right_camera_pose(T, 0.12)[:3, 3], [0.12, 0.0, 0.0])


@pytest.mark.parametrize("kind", ["circle", "line"])
def test_trajectory_is_smooth_and_stays_in_the_room(kind: str) -> None:
    cfg = RenderConfig().with_(trajectory=kind)
    t, poses = trajectory(cfg)
    assert t.shape == (cfg.num_frames,) and poses.shape == (cfg.num_frames, 4, 4)
    assert np.allclose(np.diff(t), 1.0 / cfg.rate_hz)
    for T in poses:
        check_se3(T)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.15 and steps.min() > 0.01
    rel = [invert_se3(a) @ b for a, b in zip(poses[:-1], poses[1:], strict=True)]
    assert max(rotation_angle(r[:3, :3]) for r in rel) < np.radians(5.0)
    sx, sy, sz = cfg.room_size
    xyz = poses[:, :3, 3]
    assert (np.abs(xyz[:, 0]) < sx / 2 - 1).all() and (np.abs(xyz[:, 1]) < sy / 2 - 1).all()
    assert ((xyz[:, 2] > 0.5) & (xyz[:, 2] < sz - 0.5)).all()
    pillars = build_scene(cfg).pillars
    assert pillars.shape == (cfg.num_pillars, 4)
    for cx, cy, _, _ in pillars:
        assert np.hypot(xyz[:, 0] - cx, xyz[:, 1] - cy).min() > 1.5
    if kind == "circle":
        assert np.allclose(np.hypot(xyz[:, 0], xyz[:, 1]), cfg.radius)
        angles = np.unwrap(np.arctan2(xyz[:, 1], xyz[:, 0]))
        assert np.all(np.diff(angles) > 0)
        assert angles[-1] - angles[0] == pytest.approx(2 * np.pi * (1 - 1 / cfg.num_frames))
        quarter = trajectory(cfg.with_(turns=0.25, num_frames=30))[1]
        angles = np.unwrap(np.arctan2(quarter[:, 1, 3], quarter[:, 0, 3]))
        assert np.allclose(np.diff(angles), 0.5 * np.pi / 30)


def test_deterministic_and_seeded() -> None:
    a = render_frame(SMALL, 2)
    b = render_frame(SMALL, 2)
    assert a[0].dtype == np.uint8 and a[0].shape == (120, 160)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    c = render_frame(SMALL.with_(seed=1), 2)
    assert np.mean(np.abs(a[0].astype(int) - c[0].astype(int))) > 10
    # noise is seeded per frame and per camera: noise-free renders differ only by the noise
    quiet = SMALL.with_(noise_sigma=0.0)
    _, poses = trajectory(SMALL)
    clean = render_image(quiet, poses[2])
    diff = a[0].astype(float) - clean
    assert 0.7 < diff.std() < 1.3 and abs(diff.mean()) < 0.1
    frames = list(itertools.islice(render_frames(SMALL), 3))
    assert len(frames) == 3 and np.array_equal(frames[2][0], a[0])


def test_depth_matches_analytic_ray_casting() -> None:
    _, poses = trajectory(SMALL)
    for cfg in (SMALL.with_(num_pillars=0), SMALL):
        for i in (0, 30, 60, 90):
            for T in (poses[i], right_camera_pose(poses[i], cfg.baseline)):
                depth = render_depth(cfg, T)
                ref = _ray_cast_reference(cfg, T)
                assert np.isfinite(depth).all()
                rel = np.abs(depth - ref) / ref
                # only pillar-silhouette pixels may differ (nearest-neighbour coverage)
                assert np.mean(rel > 1e-4) < 0.005
                assert np.median(rel) < 1e-6


def test_pillars_are_visible_and_occlude() -> None:
    # somewhere along the path a pillar must come into view in front of a wall
    cfg = SMALL
    _, poses = trajectory(cfg.with_(num_frames=24))  # every 15 degrees
    no_pillars = cfg.with_(num_pillars=0)
    occluded = [np.mean(render_depth(cfg, T) < render_depth(no_pillars, T) - 0.05) for T in poses]
    assert max(occluded) > 0.05


def stereo_disparity_errors(
    cfg: RenderConfig, world_from_cam0: np.ndarray, left: np.ndarray, right: np.ndarray
) -> list[float]:
    """Pixels between the right-image match of textured left pixels (template matching along
    the row) and where the rendered depth puts them, for the pixels seen by both cameras."""
    r, search = 6, 6
    depth = render_depth(cfg, world_from_cam0)
    depth_r = render_depth(cfg, right_camera_pose(world_from_cam0, cfg.baseline))
    errors = []
    for u, v in _strong_pixels(left, depth, margin=r + search + 2):
        disp = cfg.fx * cfg.baseline / depth[v, u]
        ur = u - disp
        x0 = int(np.floor(ur)) - search
        if x0 - r < 0 or x0 + 2 * search + r + 1 >= cfg.width:
            continue
        if abs(depth_r[v, int(round(ur))] - depth[v, u]) > 0.02 * depth[v, u]:
            continue  # occluded in the right view
        tmpl = left[v - r : v + r + 1, u - r : u + r + 1]
        strip = right[v - r : v + r + 1, x0 - r : x0 + 2 * search + r + 1]
        scores = cv2.matchTemplate(strip, tmpl, cv2.TM_CCOEFF_NORMED)[0]
        k = int(np.argmax(scores))
        errors.append(x0 + _subpixel_peak(scores, k) - ur)
    return errors


def test_stereo_disparity_matches_depth() -> None:
    cfg = MEDIUM
    _, poses = trajectory(cfg)
    errors = []
    for i in (0, 40, 80):
        left, right = render_frame(cfg, i)
        errors.extend(stereo_disparity_errors(cfg, poses[i], left, right))
    errors = np.abs(np.array(errors))
    assert errors.size >= 100
    assert np.mean(errors < 0.5) > 0.9, np.percentile(errors, [50, 90])


def test_texture_is_consistent_across_frames() -> None:
    """A 3D point keeps its appearance: patches of frame 0 are found where frame 2 projects them."""
    cfg = MEDIUM.with_(noise_sigma=0.0)
    cam = stereo_camera(cfg).left
    _, poses = trajectory(cfg)
    img0, img1 = render_image(cfg, poses[0]), render_image(cfg, poses[2])
    d0, d1 = render_depth(cfg, poses[0]), render_depth(cfg, poses[2])
    cam1_from_cam0 = invert_se3(poses[2]) @ poses[0]
    r, search = 6, 4
    errors = []
    for u, v in _strong_pixels(img0, d0, margin=r + 2):
        p0 = cam.unproject(np.array([[u, v]], float))[0] * d0[v, u]
        p1 = cam1_from_cam0[:3, :3] @ p0 + cam1_from_cam0[:3, 3]
        u1, v1 = cam.project(p1[None])[0]
        iu, iv = int(round(u1)), int(round(v1))
        if not (
            r + search <= iu < cfg.width - r - search and r + search <= iv < cfg.height - r - search
        ):
            continue
        if abs(d1[iv, iu] - p1[2]) > 0.02 * p1[2]:
            continue  # occluded in frame 2
        tmpl = img0[v - r : v + r + 1, u - r : u + r + 1]
        win = img1[iv - r - search : iv + r + search + 1, iu - r - search : iu + r + search + 1]
        scores = cv2.matchTemplate(win, tmpl, cv2.TM_CCOEFF_NORMED)
        ky, kx = np.unravel_index(int(np.argmax(scores)), scores.shape)
        du = iu - search + _subpixel_peak(scores[ky], kx) - u1
        dv = iv - search + _subpixel_peak(scores[:, kx], ky) - v1
        errors.append(np.hypot(du, dv))
    errors = np.array(errors)
    assert errors.size >= 100
    assert np.mean(errors < 0.5) > 0.9, np.percentile(errors, [50, 90])


@pytest.mark.parametrize("kind", ["circle", "line"])
def test_images_are_well_textured(kind: str) -> None:
    cfg = RenderConfig().with_(trajectory=kind)
    for i in (0, cfg.num_frames // 2):
        left, right = render_frame(cfg, i)
        for img in (left, right):
            pts = cv2.goodFeaturesToTrack(img, 3000, 0.01, 7)
            assert pts is not None and len(pts) > 300
            uv = pts.reshape(-1, 2)
            cells = {(int(u // 160), int(v // 120)) for u, v in uv}
            assert len(cells) >= 14  # of 4 x 4
            assert 60 < img.mean() < 200 and img.std() > 30


def test_write_sequence_round_trip(tmp_path) -> None:
    cfg = SMALL.with_(num_frames=3)
    out = write_sequence(cfg, tmp_path / "seq")
    assert out == tmp_path / "seq"
    calib = yaml.safe_load((out / "calib.yaml").read_text())
    assert set(calib) == {"fx", "fy", "cx", "cy", "baseline", "width", "height", "rate_hz"}
    assert calib["fx"] == pytest.approx(cfg.fx) and calib["baseline"] == pytest.approx(0.12)
    assert (calib["width"], calib["height"]) == (160, 120)
    assert calib["cx"] == pytest.approx(79.5) and calib["rate_hz"] == pytest.approx(10.0)
    for i in range(3):
        left, right = render_frame(cfg, i)
        for side, img in (("left", left), ("right", right)):
            read = cv2.imread(str(out / side / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert read is not None and np.array_equal(read, img)
    assert sorted(p.name for p in (out / "left").iterdir()) == [f"{i:06d}.png" for i in range(3)]
    times = np.loadtxt(out / "times.txt")
    t_ref, poses = trajectory(cfg)
    assert np.allclose(times, t_ref, atol=1e-9)
    text = (out / "groundtruth.txt").read_text().splitlines()
    assert text[0] == "# timestamp tx ty tz qx qy qz qw"
    gt = np.loadtxt(out / "groundtruth.txt", comments="#")
    assert gt.shape == (3, 8)
    assert np.allclose(gt[:, 0], t_ref, atol=1e-9)
    for row, T in zip(gt, poses, strict=True):
        assert np.allclose(row[1:4], T[:3, 3], atol=1e-6)
        assert np.allclose(matrix_from_quat_xyzw(row[4:]), T[:3, :3], atol=1e-6)
    readme = (out / "README.md").read_text()
    assert "write_sequence" in readme and "noise_sigma" in readme


# ----------------------------------------------------------------------------- the loop
LOOP = RenderConfig.preset("loop")


def test_loop_preset_closes_around_the_block() -> None:
    t, poses = trajectory(LOOP)
    assert LOOP.num_frames >= 400 and poses.shape == (LOOP.num_frames, 4, 4)
    assert np.allclose(np.diff(t), 1.0 / LOOP.rate_hz)
    for T in poses:
        check_se3(T)
    per_lap = round(LOOP.num_frames / LOOP.turns)
    assert per_lap == 400
    assert np.allclose(poses[per_lap], poses[0], atol=1e-9)  # the start is revisited exactly
    assert np.allclose(poses[per_lap + 25], poses[25], atol=1e-9)
    xyz = poses[:, :3, 3]
    steps = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    lx, ly = LOOP.loop_size
    r = LOOP.corner_radius
    lap_length = 2 * (lx + ly) - 8 * r + 2 * np.pi * r
    assert steps.sum() == pytest.approx(lap_length * LOOP.turns * (1 - 1 / LOOP.num_frames), 1e-3)
    assert steps.max() < 0.06 and steps.min() > 0.05  # even speed, about 0.56 m/s at 10 Hz
    rel = [invert_se3(a) @ b for a, b in zip(poses[:-1], poses[1:], strict=True)]
    assert max(rotation_angle(q[:3, :3]) for q in rel) < np.radians(4.0)
    # the camera looks where it goes (up to the pitch oscillation)
    forward = poses[:, :3, 2]
    motion = np.gradient(xyz, axis=0)
    cos = np.einsum("ij,ij->i", forward[:, :2], motion[:, :2]) / (
        np.linalg.norm(forward[:, :2], axis=1) * np.linalg.norm(motion[:, :2], axis=1)
    )
    assert cos.min() > np.cos(np.radians(3.0))
    # around the block, inside the room, away from the pillars
    distance = block_distance(LOOP, xyz[:, :2])
    assert distance.min() > 1.5
    angles = np.unwrap(np.arctan2(xyz[:, 1], xyz[:, 0]))
    assert np.all(np.diff(angles) > 0) and angles[per_lap] - angles[0] == pytest.approx(2 * np.pi)
    sx, sy, _ = LOOP.room_size
    assert (np.abs(xyz[:, 0]) < sx / 2 - 2).all() and (np.abs(xyz[:, 1]) < sy / 2 - 2).all()
    pillars = build_scene(LOOP).pillars
    assert pillars.shape == (LOOP.num_pillars, 4)
    for cx, cy, _, _ in pillars:
        assert np.hypot(xyz[:, 0] - cx, xyz[:, 1] - cy).min() > 1.5


def test_loop_path_pieces_join_up() -> None:
    lap = np.linspace(0.0, 2.0, 8001)
    xy, heading = loop_path(LOOP, lap)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert step.max() / step.min() < 1.0001  # continuous, constant speed
    assert np.all(np.diff(heading) >= 0) and heading[-1] == pytest.approx(4 * np.pi)
    assert np.allclose(xy[0], [0.0, -LOOP.loop_size[1] / 2])
    assert np.abs(xy).max(axis=0) == pytest.approx(np.array(LOOP.loop_size) / 2)


def test_loop_revisit_looks_the_same_and_is_textured() -> None:
    _, poses = trajectory(LOOP)
    quiet = LOOP.with_(noise_sigma=0.0)
    first, again = render_image(quiet, poses[0]), render_image(quiet, poses[400])
    assert np.abs(first.astype(int) - again.astype(int)).max() <= 1
    for i in (0, 50, 100, 150, 200, 250, 300, 350, 439):  # straights and corners
        left, right = render_frame(LOOP, i)
        for img in (left, right):
            pts = cv2.goodFeaturesToTrack(img, 3000, 0.01, 7)
            assert pts is not None and len(pts) > 300, i
            cells = {(int(u // 160), int(v // 120)) for u, v in pts.reshape(-1, 2)}
            assert len(cells) >= 14, i  # of 4 x 4
            assert 60 < img.mean() < 200 and img.std() > 30


def test_loop_block_is_seen_where_ray_casting_puts_it() -> None:
    cfg = LOOP.resized(160, 120)
    _, poses = trajectory(cfg.with_(num_frames=44))  # every 10th frame of the loop
    on_block = []
    for T in poses[::2]:
        depth, ref = render_depth(cfg, T), _ray_cast_reference(cfg, T)
        rel = np.abs(depth - ref) / ref
        assert np.mean(rel > 1e-4) < 0.005 and np.median(rel) < 1e-6
        on_block.append(np.mean(ref < _ray_cast_reference(cfg, T, with_block=False) - 0.05))
    assert max(on_block) > 0.1


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"loop_size": (11.8, 5.0)}, "inside the room"),
        ({"block_size": (6.5, 1.0)}, "from the block"),
        ({"block_size": (3.0, 0.0)}, "block_size"),
        ({"corner_radius": 2.6}, "corner_radius"),
    ],
)
def test_loop_config_validation(changes: dict, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        LOOP.with_(**changes)
    with pytest.raises(ConfigError, match="render preset"):
        RenderConfig.preset("spiral")


def test_cached_sequence_renders_once(tmp_path) -> None:
    cfg = SMALL.resized(64, 48).with_(num_frames=3)  # the default scene: already built
    first = cached_sequence(cfg, tmp_path)
    assert first.parent == tmp_path and first.name.startswith("circle-")
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # no temporary folder left
    png = first / "left" / "000002.png"
    stamp = png.stat().st_mtime_ns
    assert cached_sequence(cfg, tmp_path) == first and png.stat().st_mtime_ns == stamp
    other = cached_sequence(cfg.with_(noise_sigma=2.0), tmp_path)
    assert other != first and len(list((other / "left").iterdir())) == 3
