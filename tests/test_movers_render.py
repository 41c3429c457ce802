"""Tests of the movers of the renderer (vslam.synthetic.movers): independently moving textured
boxes, their ground truth (poses, sizes, velocities, label masks) and their files."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.config import ConfigError
from vslam.io import open_sequence
from vslam.synthetic.movers import (
    CLEARANCE,
    _camera_xy,
    _sample_times,
    mover_states,
    mover_tracks,
    read_coverage,
    read_labels,
    read_movers,
)
from vslam.synthetic.render import (
    RenderConfig,
    render_depth,
    render_frame,
    render_labels,
    trajectory,
    write_sequence,
)
from vslam.synthetic.rig import kitti00_config

# a quarter circle with three random movers, small images
SMALL = RenderConfig(num_frames=24, turns=0.25, movers=3, mover_yaw_rate_deg=20.0, seed=3).resized(
    160, 120
)
# one long box crossing 1.5 m in front of the camera at frame 12
CROSSING = RenderConfig(
    num_frames=24,
    turns=0.25,
    movers=1,
    mover_layout="crossing",
    mover_size=(2.0, 0.5, 1.5),
    mover_distance=1.5,
    seed=1,
).resized(160, 120)


def _world_points(config: RenderConfig, index: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) labels and (H, W, 3) world points seen by the left camera at frame `index`."""
    T = trajectory(config)[1][index]
    depth = render_depth(config, T, index)
    labels = render_labels(config, index)
    cx, cy = config.principal_point
    v, u = np.mgrid[0 : config.height, 0 : config.width].astype(np.float64)
    rays = np.stack([(u - cx) / config.fx, (v - cy) / config.fy, np.ones_like(u)], axis=-1)
    cam = rays * depth[..., None]
    return labels, cam @ T[:3, :3].T + T[:3, 3]


def _slab_depth(config: RenderConfig, index: int) -> np.ndarray:
    """(movers, H, W) z-depth of each mover box along the left camera's pixel rays, by the
    analytic ray-box (slab) intersection; inf where a ray misses the box."""
    T = trajectory(config)[1][index]
    cx, cy = config.principal_point
    v, u = np.mgrid[0 : config.height, 0 : config.width].astype(np.float64)
    rays = np.stack([(u - cx) / config.fx, (v - cy) / config.fy, np.ones_like(u)], axis=-1)
    out = []
    for state in mover_states(config, index):
        object_from_cam = np.linalg.inv(state.world_from_object) @ T
        origin = object_from_cam[:3, 3]
        d = rays @ object_from_cam[:3, :3].T  # z-depth units along each ray
        half = state.size / 2.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (-half - origin) / d
            t1 = (half - origin) / d
        near = np.nanmax(np.minimum(t0, t1), axis=-1)
        far = np.nanmin(np.maximum(t0, t1), axis=-1)
        out.append(np.where((near <= far) & (near > 0), near, np.inf))
    return np.array(out)


def test_config_refuses_bad_movers() -> None:
    cases = [
        ({"movers": -1}, "movers must be"),
        ({"movers": 300}, "movers must be"),
        ({"movers": 1, "mover_speed": 0.0}, "mover_speed"),
        ({"mover_layout": "zigzag"}, "mover_layout"),
        ({"mover_size": (1.0, 0.5, 5.0)}, "mover_size"),
        ({"mover_size": (6.0, 0.5, 1.0)}, "does not fit"),
        ({"mover_distance": 0.2}, "mover_distance"),
    ]
    for changes, fragment in cases:
        with pytest.raises(ConfigError, match=fragment):
            RenderConfig(**changes)
    with pytest.raises(ConfigError, match="room scene only"):
        kitti00_config("KITTI_00_gt.txt").with_(movers=1)  # the file is not read
    # valid fields, but no room for the movers: refused when they are placed
    with pytest.raises(ConfigError, match="cross the view"):
        mover_tracks(CROSSING.with_(mover_distance=4.5))
    with pytest.raises(ValueError, match="side must be 0"):
        render_labels(CROSSING, 0, side=2)
    with pytest.raises(ConfigError, match="could not place"):
        mover_tracks(SMALL.with_(movers=60, mover_size=(2.0, 1.0, 1.0)))


def test_movers_keep_clear_of_cameras_walls_and_each_other() -> None:
    tracks = mover_tracks(SMALL)
    assert [t.object_id for t in tracks] == [1, 2, 3]
    times = _sample_times(SMALL)
    cams = _camera_xy(SMALL)
    half_room = np.array(SMALL.room_size[:2]) / 2
    for k, track in enumerate(tracks):
        feet = track.footprints(times)  # (T, 4, 2)
        assert np.all(np.abs(feet) <= half_room - CLEARANCE + 1e-6)
        for i in range(times.shape[0]):
            poly = feet[i].astype(np.float64)
            for cam in cams[:, i]:
                # the camera is outside the box footprint by at least CLEARANCE
                assert cv2.pointPolygonTest(poly.astype(np.float32), cam, True) < -CLEARANCE + 1e-3
            for other in tracks[k + 1 :]:
                area, _ = cv2.intersectConvexConvex(feet[i], other.footprints(times[i : i + 1])[0])
                assert area == 0.0


def test_movers_move_as_their_velocity_says() -> None:
    dt = 1.0 / SMALL.rate_hz
    checked = 0
    for i in range(SMALL.num_frames - 1):
        for a, b in zip(mover_states(SMALL, i), mover_states(SMALL, i + 1), strict=True):
            assert a.object_id == b.object_id
            np.testing.assert_allclose(a.size, b.size)
            assert math.isclose(np.linalg.norm(a.velocity), SMALL.mover_speed)
            yaw_a = math.atan2(a.world_from_object[1, 0], a.world_from_object[0, 0])
            yaw_b = math.atan2(b.world_from_object[1, 0], b.world_from_object[0, 0])
            dyaw = (yaw_b - yaw_a + math.pi) % (2 * math.pi) - math.pi
            assert math.isclose(dyaw, a.yaw_rate * dt, abs_tol=1e-9)
            if np.allclose(a.velocity, b.velocity):  # not turning round between the frames
                step = b.world_from_object[:3, 3] - a.world_from_object[:3, 3]
                np.testing.assert_allclose(step, a.velocity * dt, atol=1e-9)
                checked += 1
    assert checked >= 0.8 * 3 * (SMALL.num_frames - 1)
    assert any(abs(s.yaw_rate) > 0.05 for s in mover_states(SMALL, 0))


@pytest.mark.parametrize("config", [SMALL, CROSSING], ids=["random", "crossing"])
def test_depth_and_labels_put_the_boxes_where_the_ground_truth_says(
    config: RenderConfig,
) -> None:
    seen = 0
    frames = range(0, config.num_frames, 3)
    for index in frames:
        labels, world = _world_points(config, index)
        T = trajectory(config)[1][index]
        slab = _slab_depth(config, index)
        static = render_depth(config.with_(movers=0), T)
        for state in mover_states(config, index):
            mask = labels == state.object_id
            if mask.sum() < 50:
                continue
            seen += 1
            # every labelled pixel's 3D point lies on the surface of its box
            local = (world[mask] - state.world_from_object[:3, 3]) @ state.world_from_object[:3, :3]
            rel = np.max(np.abs(local) / (state.size / 2), axis=1)
            assert np.percentile(np.abs(rel - 1.0), 99) < 0.01
            # the box centre projects inside the labelled pixels' bounding box when in view
            c = np.linalg.inv(T) @ np.append(state.world_from_object[:3, 3], 1.0)
            if c[2] > 0:
                u = config.fx * c[0] / c[2] + config.principal_point[0]
                v = config.fy * c[1] / c[2] + config.principal_point[1]
                rows, cols = np.nonzero(mask)
                if 0 < cols.min() and cols.max() < config.width - 1:  # fully in view sideways
                    assert cols.min() - 1 <= u <= cols.max() + 1
                if rows.max() < config.height - 1 and rows.min() > 0:
                    assert rows.min() - 1 <= v <= rows.max() + 1
        # occlusion: the label is the nearest of the static scene and every box, per pixel
        nearest = np.argmin(np.concatenate([static[None], slab]), axis=0)
        assert np.mean(nearest == labels) > 0.995
    assert seen >= 2


@pytest.mark.parametrize("config", [SMALL, CROSSING], ids=["random", "crossing"])
def test_static_scene_is_unchanged_outside_mover_pixels(config: RenderConfig) -> None:
    static = config.with_(movers=0)
    index = max(range(0, config.num_frames, 4), key=lambda i: render_labels(config, i).mean())
    assert render_labels(config, index).mean() > 0.05  # movers well in view
    images = zip(render_frame(config, index), render_frame(static, index), strict=True)
    for side, (img_m, img_s) in enumerate(images):
        labels = render_labels(config, index, side)
        # the optics blur spreads a mover's edge by a pixel or two
        moving = cv2.dilate((labels > 0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        assert np.array_equal(img_m[~moving], img_s[~moving])
        assert np.abs(img_m[labels > 0].astype(int) - img_s[labels > 0]).mean() > 10
    T = trajectory(config)[1][index]
    labels = render_labels(config, index)
    d_m, d_s = render_depth(config, T, index), render_depth(static, T)
    assert np.array_equal(d_m[labels == 0], d_s[labels == 0])
    assert np.all(d_m[labels > 0] < d_s[labels > 0])  # movers stand in front of the room


def test_deterministic_for_a_seed() -> None:
    a = SMALL.with_(seed=5)
    b = RenderConfig(**{**a.__dict__})  # an equal but distinct config object
    mover_tracks.cache_clear()
    ta = mover_tracks(a)
    mover_tracks.cache_clear()
    tb = mover_tracks(b)
    for x, y in zip(ta, tb, strict=True):
        np.testing.assert_array_equal(x.start, y.start)
        np.testing.assert_array_equal(x.size, y.size)
    assert np.array_equal(render_frame(a, 5)[0], render_frame(b, 5)[0])
    other = mover_tracks(SMALL.with_(seed=6))
    assert not np.allclose(other[0].start, ta[0].start)


def test_write_sequence_writes_ground_truth_and_labels(tmp_path: Path) -> None:
    config = CROSSING.with_(num_frames=14)
    out = write_sequence(config, tmp_path / "seq")
    frames = read_movers(out)
    assert len(frames) == config.num_frames
    for i in (0, 7, 13):
        truth = mover_states(config, i)
        assert [s.object_id for s in frames[i]] == [s.object_id for s in truth]
        for got, want in zip(frames[i], truth, strict=True):
            np.testing.assert_allclose(got.world_from_object, want.world_from_object, atol=1e-12)
            np.testing.assert_allclose(got.size, want.size)
            np.testing.assert_allclose(got.velocity, want.velocity)
        np.testing.assert_array_equal(read_labels(out, i), render_labels(config, i))
        assert read_coverage(out)[i] == pytest.approx((render_labels(config, i) > 0).mean())
    seq = open_sequence(out)
    assert len(seq) == config.num_frames
    assert np.array_equal(seq.frame(12).left, render_frame(config, 12)[0])
    assert "movers.json" in (out / "README.md").read_text()
    # a sequence without movers has no movers file and reads back as no movers
    plain = write_sequence(config.with_(movers=0, num_frames=2), tmp_path / "plain")
    assert read_movers(plain) == []
    assert read_coverage(plain).shape == (0,)
    assert not (plain / "labels").exists()
    with pytest.raises(FileNotFoundError, match="no label mask"):
        read_labels(plain, 0)
    (plain / "movers.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="not a vslam-movers-1 file"):
        read_movers(plain)


def test_presets_cover_the_image_as_named() -> None:
    crossing = RenderConfig.preset("mover_crossing").resized(80, 60)
    share = np.array([(render_labels(crossing, i) > 0).mean() for i in range(45, 75)])
    assert np.sum(share >= 0.4) >= 8  # about half the image for about 10 frames
    assert share.max() < 0.7
    busy = RenderConfig.preset("movers").resized(80, 60)
    share = np.array([(render_labels(busy, i) > 0).mean() for i in range(0, 120, 3)])
    assert 0.2 < share.max() < 0.4  # up to about 30 %
    assert np.median(share) > 0.05
