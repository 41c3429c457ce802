"""Tests of the browser viewer (vslam.viewer): real pipeline, real viser server, real chromium.

The pipeline runs on a freshly rendered 30-frame arc with a SlamViewer attached (port 0); the
scene is checked through the viewer's handle registry and viser's own node registry. A headless
Debian chromium (installed by `make system-deps`; the browser tests skip without it, and fail
under VSLAM_REQUIRE_DATA=1; see viewer_helpers.py) loads the viewer over the DevTools protocol
and takes a screenshot, kept in test-artifacts/.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner
from viewer_helpers import (  # noqa: F401 (fixture)
    chromium_fixture,
    color_pixels,
    latest_keyframe_poses,
    settled_screenshot,
    viewer_page,
)

from vslam.cli import app
from vslam.geometry.se3 import exp_se3
from vslam.io import open_sequence, read_ply
from vslam.outputs import write_outputs
from vslam.pipeline import (
    Event,
    FrameTracked,
    KeyframeAdded,
    MapUpdated,
    Pipeline,
    PipelineConfig,
    PipelineResult,
)
from vslam.synthetic.render import RenderConfig, write_sequence
from vslam.viewer import (
    SlamViewer,
    ViewerConfig,
    keyframe_node_name,
    live_viewer,
    read_run,
    replay_viewer,
    tap_images,
)
from vslam.viewer.model import UNKNOWN_GREY
from vslam.viewer.points import CURRENT_RGB, voxel_downsample
from vslam.viewer.viser_adapter import pose_from_viser, viser_pose

RENDER = RenderConfig(num_frames=30, turns=0.25).resized(320, 240)
REPO_ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO_ROOT / "test-artifacts"

runner = CliRunner()


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A freshly rendered 30-frame quarter-circle arc, 320x240 (about 1.5 s)."""
    return write_sequence(RENDER, tmp_path_factory.mktemp("viewer") / "seq")


@dataclass
class LiveRun:
    viewer: SlamViewer
    result: PipelineResult
    events: list[Event]
    seq_dir: Path


@pytest.fixture(scope="module")
def live(seq_dir: Path) -> Iterator[LiveRun]:
    """The full pipeline run with a viewer attached (background publisher running)."""
    seq = open_sequence(seq_dir)
    viewer = SlamViewer(ViewerConfig(port=0), camera=seq.camera)
    viewer.set_ground_truth(seq.groundtruth)
    # Frames decoded ahead of tracking: images reach the viewer before their frames' events.
    config = PipelineConfig.preset("synthetic").with_(prefetch_frames=3)
    pipeline = Pipeline(seq.camera, config)
    events: list[Event] = []
    pipeline.subscribe(events.append)
    viewer.attach(pipeline)
    result = pipeline.run(tap_images(seq, viewer))
    viewer.sync()
    try:
        yield LiveRun(viewer, result, events, seq_dir)
    finally:
        viewer.close()


def replayed_viewer(live: LiveRun, **config: Any) -> SlamViewer:
    """A fresh viewer (no publisher thread) fed the recorded events of the live run."""
    seq = open_sequence(live.seq_dir)
    viewer = SlamViewer(ViewerConfig(port=0, **config), camera=seq.camera, start=False)
    for event in live.events:
        viewer.on_event(event)
    viewer.sync()
    return viewer


def accepted_landmarks(events: list[Event]) -> set[int]:
    """Landmark ids created by KeyframeAdded and kept by the back end (in the next MapUpdated)."""
    ids: set[int] = set()
    pending: set[int] = set()
    for ev in events:
        if isinstance(ev, KeyframeAdded):
            pending = set(ev.new_landmark_ids.tolist())
            ids |= pending
        elif isinstance(ev, MapUpdated):
            kept = set(ev.landmark_ids.tolist())
            ids -= pending - kept
            ids |= kept
            pending = set()
    return ids


def assert_handle_at(handle: Any, pose: np.ndarray, atol: float = 1e-6) -> None:
    np.testing.assert_allclose(pose_from_viser(handle.wxyz, handle.position), pose, atol=atol)


# ----------------------------------------------------------------------------- adapter
def test_viser_pose_round_trip_keeps_opencv_axes() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = exp_se3(rng.normal(size=6))
        wxyz, position = viser_pose(T)
        assert wxyz.shape == (4,) and abs(np.linalg.norm(wxyz) - 1) < 1e-12
        np.testing.assert_allclose(pose_from_viser(wxyz, position), T, atol=1e-9)
    # identity camera: no axis flip (viser frustums use OpenCV axes too)
    wxyz, position = viser_pose(np.eye(4))
    np.testing.assert_allclose(np.abs(wxyz), [1, 0, 0, 0], atol=1e-12)


def test_voxel_downsample_caps_points() -> None:
    rng = np.random.default_rng(1)
    # points on two planes (landmarks lie on surfaces), with grey values
    xy = rng.uniform(-10, 10, size=(60_000, 2))
    pts = np.column_stack([xy, np.where(rng.random(60_000) < 0.5, 0.0, 3.0)])
    grey = rng.integers(0, 256, 60_000).astype(np.float64)
    out, out_grey, voxel = voxel_downsample(pts, grey, 5_000)
    assert 2_500 <= len(out) <= 5_000 and voxel > 0
    assert out_grey.shape == (len(out),) and 0 <= out_grey.min() and out_grey.max() <= 255
    assert np.all(out.min(axis=0) >= pts.min(axis=0) - 1e-9)
    same, same_grey, v0 = voxel_downsample(pts[:100], grey[:100], 5_000)
    assert v0 == 0.0 and len(same) == 100 and np.array_equal(same_grey, grey[:100])


def test_config_defaults_and_validation() -> None:
    cfg = ViewerConfig()
    assert cfg.host == "127.0.0.1" and cfg.max_points == 200_000 and cfg.rate_hz == 10.0
    with pytest.raises(ValueError, match="color_by"):
        ViewerConfig(color_by="rainbow")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="port"):
        ViewerConfig(port=70000)


def test_binds_loopback_only() -> None:
    """Default host 127.0.0.1: reachable there, refused on another loopback address."""
    with SlamViewer(ViewerConfig(port=0), start=False) as viewer:
        assert viewer.host == "127.0.0.1" and viewer.url == f"http://127.0.0.1:{viewer.port}/"
        with socket.create_connection(("127.0.0.1", viewer.port), timeout=2):
            pass
        with pytest.raises(OSError), socket.create_connection(("127.0.0.2", viewer.port), 2):
            pass


# ----------------------------------------------------------------------------- live scene
def test_live_scene_holds_keyframes_points_trajectory(live: LiveRun) -> None:
    viewer, events = live.viewer, live.events
    n_keyframes = sum(isinstance(e, KeyframeAdded) for e in events)
    assert n_keyframes == len(live.result.keyframe_indices) >= 5
    handles = viewer.keyframe_handles
    assert sorted(handles) == sorted(latest_keyframe_poses(events))
    scene = viewer.server.scene
    for index, handle in handles.items():
        assert scene.get_handle_by_name(keyframe_node_name(index)) is handle  # viser's registry
    # every frustum sits at the keyframe's latest (iSAM2-revised) pose
    for index, pose in latest_keyframe_poses(events).items():
        assert_handle_at(handles[index], pose)
    # the point cloud holds every landmark the back end kept (well under the 200k cap)
    expected = len(accepted_landmarks(events))
    stats = viewer.stats()
    assert stats.landmarks == expected > 500
    assert stats.points_shown == expected and stats.voxel_size == 0.0
    assert viewer.points_handle is not None and viewer.points_handle.points.shape == (expected, 3)
    assert scene.get_handle_by_name("/landmarks") is viewer.points_handle
    # trajectory through all 30 frames; ground truth drawn up to the last frame, anchored at 0
    assert viewer.trajectory_handle is not None
    assert viewer.trajectory_handle.points.shape == (len(live.result.timestamps) - 1, 2, 3)
    gt = viewer.ground_truth_handle
    assert gt is not None and gt.points.shape == (29, 2, 3)
    np.testing.assert_allclose(gt.points[0, 0], viewer.trajectory_handle.points[0, 0], atol=1e-5)
    # current camera highlighted with the latest left image as its thumbnail
    current = viewer.current_camera_handle
    assert current is not None and tuple(current.color) == CURRENT_RGB
    assert current.image is not None and current.image.shape == (240, 320, 3)
    last = next(e for e in reversed(events) if isinstance(e, FrameTracked))
    np.testing.assert_allclose(current.position, last.world_from_cam[:3, 3], atol=0.02)
    status = viewer.status()
    assert (status.frames, status.frame, status.keyframes) == (30, 29, n_keyframes)
    assert stats.events == len(events) and stats.images == 30
    assert stats.max_on_event_us < 5_000


def test_revised_keyframe_moves_its_existing_frustum(live: LiveRun) -> None:
    with replayed_viewer(live) as viewer:
        handles = viewer.keyframe_handles
        order = sorted(handles)
        k = order[len(order) // 2]
        handle = handles[k]
        old = pose_from_viser(handle.wxyz, handle.position)
        before = viewer.trajectory_handle.points.copy()
        revised = old @ exp_se3(np.array([0.0, 0.0, 0.2, 0.3, 0.0, 0.0]))  # 11 deg, 0.3 m
        viewer.on_event(MapUpdated({k: revised}, np.zeros(0, np.int64), np.zeros((0, 3)), 1.0))
        viewer.sync()
        assert viewer.keyframe_handles[k] is handle  # moved, not re-created
        assert viewer.server.scene.get_handle_by_name(keyframe_node_name(k)) is handle
        assert len(viewer.keyframe_handles) == len(handles)
        assert_handle_at(handle, revised)
        assert np.linalg.norm(handle.position - old[:3, 3]) == pytest.approx(0.3, abs=1e-6)
        # the other keyframes stayed; the frames attached to k moved with it
        other = order[0]
        assert_handle_at(viewer.keyframe_handles[other], latest_keyframe_poses(live.events)[other])
        moved = np.linalg.norm(viewer.trajectory_handle.points - before, axis=2).max(axis=1)
        assert moved[k] > 0.1 and moved[0] == 0.0


def test_final_result_moves_existing_nodes(live: LiveRun) -> None:
    result = live.result
    with replayed_viewer(live) as viewer:
        handles = dict(viewer.keyframe_handles)
        viewer.show_result(result)
        viewer.sync()
        assert viewer.keyframe_handles == handles  # same handle objects
        for row in result.keyframe_indices.tolist():
            assert_handle_at(handles[row], result.world_from_cam[row])
        assert viewer.stats().points_shown == len(result.landmarks)
        traj = viewer.trajectory_handle.points
        np.testing.assert_allclose(traj[:, 0], result.world_from_cam[:-1, :3, 3], atol=1e-5)


def test_point_cap_voxel_downsamples(live: LiveRun) -> None:
    with replayed_viewer(live, max_points=300) as viewer:
        stats = viewer.stats()
        assert stats.landmarks > 1000
        assert 100 <= stats.points_shown <= 300 and stats.voxel_size > 0
        assert viewer.points_handle.points.shape == (stats.points_shown, 3)


def test_intensity_colours_match_the_pipeline(live: LiveRun) -> None:
    """Grey levels the viewer samples from the keyframe images equal the pipeline's own."""
    result = live.result
    ids, _, grey = live.viewer.landmarks()
    assert set(ids.tolist()) == set(result.landmark_ids.tolist())
    expected = dict(zip(result.landmark_ids.tolist(), result.landmark_colors.tolist(), strict=True))
    differ = np.array([g != expected[i] for i, g in zip(ids.tolist(), grey.tolist(), strict=True)])
    assert differ.mean() < 0.02  # projection rounding may pick a neighbouring pixel
    with replayed_viewer(live, color_by="intensity") as viewer:
        colors = viewer.points_handle.colors  # the recorded events carry no images
        assert np.array_equal(colors[:, 0], colors[:, 1]) and np.all(colors[:, 0] == 128)
        viewer.show_result(result)
        viewer.sync()
        _, _, shown = viewer.landmarks()
        np.testing.assert_array_equal(viewer.points_handle.colors[:, 0], shown)
        assert np.array_equal(np.sort(shown), np.sort(result.landmark_colors))


def test_visual_odometry_only_run(live: LiveRun) -> None:
    """Without the back end there is no KeyframeAdded: keyframes come from FrameTracked."""
    seq = open_sequence(live.seq_dir)
    with SlamViewer(ViewerConfig(port=0), camera=seq.camera, start=False) as viewer:
        pipeline = Pipeline(seq.camera, PipelineConfig.preset("synthetic").with_(use_backend=False))
        viewer.attach(pipeline)
        result = pipeline.run(tap_images(seq, viewer))
        viewer.sync()
        assert sorted(viewer.keyframe_handles) == result.keyframe_indices.tolist()
        viewer.show_result(result)  # the map arrives with the result
        viewer.sync()
        assert viewer.stats().points_shown == len(result.landmarks) > 500


def test_live_viewer_helper_wires_pipeline_and_images(live: LiveRun) -> None:
    seq = open_sequence(live.seq_dir)
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("synthetic"))
    viewer, frames = live_viewer(pipeline, seq, ViewerConfig(port=0))
    with viewer:
        result = pipeline.run(frames)
        viewer.sync()
        assert len(viewer.keyframe_handles) == len(result.keyframe_indices)
        assert viewer.stats().images == len(seq) == viewer.status().frames
        assert viewer.ground_truth_handle is not None
        assert viewer.current_camera_handle.image is not None


def test_images_ahead_of_the_events_stay_with_their_frames(live: LiveRun) -> None:
    """Images handed over frames before their events: the current image is the latest tracked
    frame's, a keyframe's grey levels come from its own image, only the newest few are kept."""
    seq = open_sequence(live.seq_dir)
    cfg = ViewerConfig(port=0, image_buffer=4)
    with SlamViewer(cfg, camera=seq.camera, start=False) as viewer:
        for i in range(4):  # frame i is uniformly 10 * (i + 1)
            viewer.on_frame_image(i, np.full((240, 320), 10 * (i + 1), np.uint8))
        pose = np.eye(4)
        ahead = np.array([[0.0, 0.0, 5.0]])  # on the optical axis, 5 m ahead
        viewer.on_event(FrameTracked(1, 0.1, pose, "tracking", True, 100, 30.0))
        viewer.on_event(KeyframeAdded(1, pose, 1, np.array([7]), ahead))
        viewer.sync()
        assert np.all(viewer.current_camera_handle.image == 20)
        assert viewer.landmarks()[2].tolist() == [20]
        for i in range(4, 8):  # frames 0-3 fall out of the buffer
            viewer.on_frame_image(i, np.full((240, 320), 10 * (i + 1), np.uint8))
        viewer.on_event(FrameTracked(2, 0.2, pose, "tracking", True, 100, 30.0))
        viewer.on_event(KeyframeAdded(2, pose, 1, np.array([8]), ahead))
        viewer.sync()
        assert np.all(viewer.current_camera_handle.image == 80)  # frame 2's is gone: the newest
        ids, _, grey = viewer.landmarks()
        assert dict(zip(ids.tolist(), grey.tolist(), strict=True)) == {7: 20, 8: UNKNOWN_GREY}
        assert viewer.stats().images == 8


def test_on_event_never_waits_for_the_browser(live: LiveRun) -> None:
    """While the publisher is stalled, events are still taken in microseconds; when it runs,
    it pushes only the latest state (intermediate states dropped, not queued)."""
    seq = open_sequence(live.seq_dir)
    with SlamViewer(ViewerConfig(port=0, rate_hz=10.0), camera=seq.camera) as viewer:
        poses = [exp_se3(np.array([0, 0, 0.001 * i, 0.01 * i, 0, 0])) for i in range(2000)]
        events = [
            FrameTracked(i, 0.1 * i, p, "tracking", i == 0, 100, 30.0) for i, p in enumerate(poses)
        ]
        stalled = threading.Event()

        def stall() -> None:  # a publisher stuck on a slow browser
            with viewer._publish_lock:
                stalled.set()
                time.sleep(0.5)

        blocker = threading.Thread(target=stall)
        blocker.start()
        stalled.wait(2)
        t0 = time.perf_counter()
        for ev in events:
            viewer.on_event(ev)
        elapsed = time.perf_counter() - t0
        blocker.join()
        assert elapsed < 0.2, f"2000 on_event calls took {elapsed:.3f} s"
        # The stalled publisher, once free, publishes the latest state (polled, no fixed wait).
        deadline = time.monotonic() + 30
        while viewer.status().frames != 2000 and time.monotonic() < deadline:
            time.sleep(0.02)
        stats = viewer.stats()
        assert stats.events == 2000 and 1 <= stats.publishes <= 10
        assert_handle_at(viewer.current_camera_handle, poses[-1], atol=1e-6)
        assert viewer.status().frames == 2000


# ----------------------------------------------------------------------------- replay
@pytest.fixture(scope="module")
def run_out(live: LiveRun, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("viewer") / "run"
    seq = open_sequence(live.seq_dir)
    write_outputs(
        live.result, out, groundtruth=seq.groundtruth, extra={"sequence": str(live.seq_dir)}
    )
    return out


def test_replay_viewer_shows_the_run_folder(run_out: Path, live: LiveRun) -> None:
    result = live.result
    points, _ = read_ply(run_out / "map.ply")
    with replay_viewer(run_out, host="127.0.0.1", port=0) as viewer:
        assert sorted(viewer.keyframe_handles) == result.keyframe_indices.tolist()
        for row, handle in viewer.keyframe_handles.items():
            assert_handle_at(handle, result.world_from_cam[row], atol=1e-6)
        assert viewer.stats().points_shown == len(points) == len(result.landmarks)
        assert viewer.ground_truth_handle is not None  # from summary.json's sequence
        current = viewer.current_camera_handle
        assert current is not None and current.image is not None
        assert viewer.status().status == "finished"


def test_ellipsoid_axes_rotate_the_cameras_covariance_into_the_world() -> None:
    from vslam.viewer.uncertainty import ellipsoid_axes, ellipsoid_mesh

    pose = exp_se3(np.array([0.0, 0.0, np.pi / 2, 1.0, 2.0, 3.0]))
    cov = np.diag([1e-6, 1e-6, 1e-6, 1e-4, 4e-4, 9e-4])  # 1, 2, 3 cm along camera x, y, z
    axes = ellipsoid_axes(pose, cov, sigma=3.0)
    lengths = np.linalg.norm(axes, axis=0)
    np.testing.assert_allclose(np.sort(lengths), [0.03, 0.06, 0.09], rtol=1e-9)
    longest = axes[:, np.argmax(lengths)] / lengths.max()
    assert abs(longest @ pose[:3, :3] @ [0, 0, 1]) > 1 - 1e-9  # along the camera's z
    vertices, faces = ellipsoid_mesh(pose[None], cov[None], 3.0, magnify=10.0)
    radii = np.linalg.norm(vertices - pose[:3, 3], axis=1)
    assert radii.max() <= 0.9 + 1e-6 and radii.min() >= 0.3 - 1e-6
    assert faces.max() < len(vertices)


def test_keyframe_covariances_are_kept_in_the_result_and_map_npz(
    run_out: Path, live: LiveRun
) -> None:
    from vslam.mapio import load_map

    result = live.result
    covs = result.keyframe_covariances
    frames = {int(result.frame_indices[r]) for r in result.keyframe_indices}
    assert covs and set(covs) <= frames and len(covs) >= len(frames) - 1
    for cov in covs.values():  # symmetric, positive definite, sub-metre
        assert np.allclose(cov, cov.T, atol=1e-12) and np.linalg.eigvalsh(cov).min() > 0
        assert np.sqrt(np.diag(cov)[3:]).max() < 0.5
    saved = load_map(run_out / "map.npz").result.keyframe_covariances
    assert set(saved) == set(covs)
    assert all(np.array_equal(saved[k], covs[k]) for k in covs)


def test_replay_time_slider_and_uncertainty_ellipsoids_in_the_browser(
    run_out: Path, live: LiveRun, chromium: str, tmp_path: Path
) -> None:
    """One page for both replay controls: the time slider shows the run as it stood at a
    frame; the keyframes' ellipsoids are drawn, and hiding them takes their blue away."""
    from vslam.viewer.uncertainty import ELLIPSOID_RGB

    result = live.result
    covs = result.keyframe_covariances
    last = len(result.frame_indices) - 1
    with replay_viewer(run_out, host="127.0.0.1", port=0) as viewer:
        timeline, view = viewer.timeline, viewer.uncertainty
        assert timeline is not None and timeline.row == last
        assert view is not None and view.frames == sorted(covs)
        assert len(view.handle.vertices) == len(covs) * 62  # one 62-vertex sphere each
        assert 0 < view.median_major_m < 0.5 and view.magnify.value >= 1
        with viewer_page(chromium, viewer, tmp_path / "chromium-profile") as devtools:
            text = devtools.evaluate("document.body.innerText")
            assert "Time (frame)" in text and "Pose ellipsoids" in text
            png, with_ellipsoids = settled_screenshot(devtools)
            view.shown.value = False
            _, without = settled_screenshot(devtools)
            assert not view.handle.visible
            row = 8
            timeline.slider.value = row  # what moving the browser's slider does
            assert_handle_at(viewer.current_camera_handle, result.world_from_cam[row])
            assert viewer.trajectory_handle is not None
            assert len(viewer.trajectory_handle.points) == row  # segments up to the row
            shown = {i for i, h in viewer.keyframe_handles.items() if h.visible}
            assert shown == {int(i) for i in result.keyframe_indices if i <= row}
            assert len(shown) < len(result.keyframe_indices)
            _, earlier = settled_screenshot(devtools)
            assert not np.array_equal(without, earlier), "the slider's change was not drawn"
            timeline.slider.value = last
            assert_handle_at(viewer.current_camera_handle, result.world_from_cam[last])
            assert all(h.visible for h in viewer.keyframe_handles.values())
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "viewer_uncertainty.png").write_bytes(png)
    # What hiding the ellipsoids took away is their blue (blended over the scene).
    changed = (np.abs(with_ellipsoids.astype(int) - without.astype(int)) > 20).any(axis=2)
    assert changed.sum() > 200, f"{changed.sum()} pixels changed"
    b, g, r = (with_ellipsoids[changed][:, i].astype(float).mean() for i in range(3))
    assert b > r + 30 and b > g and ELLIPSOID_RGB[2] > ELLIPSOID_RGB[0], (r, g, b)


def test_read_run_errors_name_the_file(tmp_path: Path, run_out: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_run(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="trajectory_tum.txt"):
        read_run(tmp_path)
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(run_out / "trajectory_tum.txt", partial)
    record = read_run(partial)  # keyframes, map and summary are optional
    assert len(record.world_from_cam) == 30 and len(record.keyframe_indices) == 0


def test_view_command_missing_folder(tmp_path: Path) -> None:
    result = runner.invoke(app, ["view", str(tmp_path / "nope"), "--port", "0"])
    assert result.exit_code == 2
    assert "error:" in result.stderr and "does not exist" in result.stderr


# ----------------------------------------------------------------------------- command line
def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class _Vslam:
    """`vslam ARGS...` as a child process whose stdout and stderr are read all the time (by
    two threads, into `out` and `err`): a child whose output is not read blocks once a pipe
    buffer fills, and then never exits."""

    def __init__(self, *args: str | Path) -> None:
        exe = Path(sys.executable).parent / "vslam"
        self.proc = subprocess.Popen(
            [str(exe), *map(str, args)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            # Ctrl+C must reach it even when the suite itself ignores SIGINT, as every command
            # started with `&` from a non-interactive shell does (and its children inherit):
            # Python then keeps SIGINT ignored and the viewer never stops.
            preexec_fn=_default_sigint,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self._readers = [
            threading.Thread(target=self._drain, args=(stream, lines), daemon=True)
            for stream, lines in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))
        ]
        for reader in self._readers:
            reader.start()

    @staticmethod
    def _drain(stream: Any, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)

    def wait_for_line(self, needle: str, timeout: float) -> list[str]:
        """The stderr lines up to and including the first that contains `needle`."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i, line in enumerate(list(self.err)):
                if needle in line:
                    return self.err[: i + 1]
            if self.proc.poll() is not None and not self._readers[1].is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"{needle!r} not seen within {timeout} s; stderr: {self.err}")

    def stop(self, timeout: float = 60.0) -> tuple[int, str]:
        """Ctrl+C the process; (exit code, all of its stdout)."""
        self.proc.send_signal(signal.SIGINT)
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            status = Path(f"/proc/{self.proc.pid}/status").read_text().splitlines()
            signals = [line for line in status if line.startswith(("SigBlk", "SigIgn", "SigCgt"))]
            self.proc.kill()
            self.proc.wait(timeout=10)
            raise AssertionError(
                f"no exit within {timeout} s of SIGINT ({signals}); "
                f"stderr: {''.join(self.err)[-3000:]}"
            ) from None
        for reader in self._readers:
            reader.join(timeout=10)
        return code, "".join(self.out)


def _url(lines: list[str]) -> str:
    for line in lines:
        if "viewer: http" in line:
            return line.split("viewer: ", 1)[1].split()[0]
    raise AssertionError(f"no viewer URL in {lines}")


def test_cli_run_with_view(seq_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    vslam = _Vslam("run", seq_dir, "--out", out, "--no-progress", "--view", "--view-port", "0")
    try:
        lines = vslam.wait_for_line("run finished", timeout=90)
        url = _url(lines)
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=10) as response:
            assert response.status == 200 and b"<html" in response.read(2000).lower()
        assert json.loads((out / "summary.json").read_text())["frames"] == 30
    finally:
        code, stdout = vslam.stop()
    assert code == 0
    assert "ATE RMSE" in stdout and "viser" not in stdout  # viser's banner kept off stdout


def test_cli_view_serves_a_run_folder(run_out: Path) -> None:
    vslam = _Vslam("view", run_out, "--port", "0")
    try:
        lines = vslam.wait_for_line("Ctrl+C", timeout=60)
        assert any("30 frames" in line for line in lines)
        with urllib.request.urlopen(_url(lines), timeout=10) as response:
            assert response.status == 200
    finally:
        code, _ = vslam.stop()
    assert code == 0


# ----------------------------------------------------------------------------- real browser
def test_browser_renders_the_live_viewer(live: LiveRun, chromium: str, tmp_path: Path) -> None:
    viewer = live.viewer
    # the page connected (viser registered the browser as a client) and built its DOM
    with viewer_page(chromium, viewer, tmp_path / "chromium-profile") as devtools:
        text = devtools.evaluate("document.body.innerText")
        assert "Follow camera" in text and "frame 29" in text
        png, image = settled_screenshot(devtools)
        # follow camera: the browser's camera moves behind the current camera
        client = next(iter(viewer.server.get_clients().values()))
        target = viewer.current_camera_handle.position
        far = np.linalg.norm(client.camera.position - target)
        viewer.follow_camera = True
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            near = np.linalg.norm(client.camera.position - target)
            if near < 0.75 * far:
                break
            time.sleep(0.1)
        viewer.follow_camera = False
        assert near < 0.75 * far, f"browser camera at {near:.2f} m, was {far:.2f} m"
        assert np.linalg.norm(client.camera.look_at - target) < 1.0
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "viewer_live.png").write_bytes(png)
    assert image.shape[:2] == (800, 1280)
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    assert grey.std() > 10, "screenshot is blank"
    assert (grey < 200).mean() > 0.02, "almost nothing drawn"
    # the current camera's magenta frustum is on screen
    near_current = color_pixels(image, CURRENT_RGB)
    assert near_current > 50, f"current camera not visible ({near_current} pixels)"
