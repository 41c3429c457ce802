"""Loop closures and relocalisations in the browser viewer: real pipeline events of a rendered
arc, then a `LoopClosed` / `Relocalized` (plain data, built here) fed to a real viser server, and
a real headless Chromium that must show the loop edge.

The pipeline's own loop closing is exercised end to end in test_service_loops.py; here the
event is built so the expected scene is known exactly.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from viewer_helpers import (  # noqa: F401 (fixture)
    chromium_fixture,
    fed_viewer,
    latest_keyframe_poses,
    screenshot_until,
    settled_screenshot,
    viewer_page,
)

from vslam.geometry.se3 import exp_se3
from vslam.io import open_sequence
from vslam.outputs import write_outputs
from vslam.pipeline import (
    Event,
    KeyframeAdded,
    LoopClosed,
    MapUpdated,
    Pipeline,
    PipelineConfig,
    PipelineResult,
    RelocalizationFailed,
    Relocalized,
)
from vslam.pipeline.records import RunRecorder
from vslam.synthetic.render import RenderConfig, write_sequence
from vslam.viewer import SlamViewer, ViewerConfig, keyframe_node_name, read_run, replay_viewer
from vslam.viewer.points import LOOP_RGB, RELOCALIZED_RGB
from vslam.viewer.viser_adapter import pose_from_viser

RENDER = RenderConfig(num_frames=30, turns=0.25).resized(320, 240)
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


@dataclass
class Run:
    seq_dir: Path
    events: list[Event]
    result: PipelineResult
    keyframes: list[int]  # frame indices, in order
    poses: dict[int, np.ndarray]  # latest keyframe poses the pipeline reported


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    seq_dir = write_sequence(RENDER, tmp_path_factory.mktemp("loops") / "seq")
    seq = open_sequence(seq_dir)
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("synthetic"))
    events: list[Event] = []
    pipeline.subscribe(events.append)
    result = pipeline.run(seq)
    poses = latest_keyframe_poses(events)
    keyframes = [ev.index for ev in events if isinstance(ev, KeyframeAdded)]
    assert len(keyframes) >= 5
    return Run(seq_dir, events, result, keyframes, poses)


def loop_event(run: Run) -> LoopClosed:
    """A loop from the last keyframe to the first that moves the second half of the keyframes
    by 0.3 m and 6 degrees (each by its own composition, so they move differently)."""
    query, match = run.keyframes[-1], run.keyframes[0]
    delta = exp_se3(np.array([0.0, 0.1, 0.0, 0.3, 0.0, 0.0]))
    moved = {k: run.poses[k] @ delta for k in run.keyframes[len(run.keyframes) // 2 :]}
    return LoopClosed(query, match, 80, 35, 0.3, 5.73, moved, 12.5, "isam2")


@pytest.fixture
def viewer(run: Run) -> Iterator[SlamViewer]:
    """A viewer (no publisher thread) fed the run's recorded events."""
    with fed_viewer(run.seq_dir, run.events) as v:
        yield v


def centre(pose: np.ndarray) -> np.ndarray:
    return np.asarray(pose)[:3, 3]


def test_loop_closure_moves_the_existing_frustums_and_draws_the_edge(
    run: Run, viewer: SlamViewer
) -> None:
    handles = dict(viewer.keyframe_handles)
    traj_before = viewer.trajectory_handle.points.copy()
    assert viewer.loop_edges_handle is None and viewer.status().loops == 0
    loop = loop_event(run)
    viewer.on_event(loop)
    viewer.sync()
    # the corrected keyframes moved their own frustums: same handles, no new node
    assert viewer.keyframe_handles == handles
    for k, pose in loop.keyframe_poses.items():
        assert viewer.server.scene.get_handle_by_name(keyframe_node_name(k)) is handles[k]
        np.testing.assert_allclose(
            pose_from_viser(handles[k].wxyz, handles[k].position), pose, atol=1e-6
        )
    untouched = run.keyframes[0]
    np.testing.assert_allclose(handles[untouched].position, centre(run.poses[untouched]), atol=1e-9)
    # the trajectory moved with them (frames hang off their keyframes), its start did not
    moved = np.linalg.norm(viewer.trajectory_handle.points - traj_before, axis=2).max(axis=1)
    assert moved[-1] > 0.25 and moved[0] == 0.0
    # one cyan segment from the query keyframe's centre to the match's
    edges = viewer.loop_edges_handle
    assert edges is not None and edges.points.shape == (1, 2, 3)
    assert viewer.server.scene.get_handle_by_name("/loops") is edges
    np.testing.assert_allclose(edges.points[0, 0], centre(loop.keyframe_poses[loop.query_index]))
    np.testing.assert_allclose(edges.points[0, 1], centre(run.poses[loop.match_index]), atol=1e-6)
    assert tuple(np.asarray(edges.colors).reshape(-1, 3)[0]) == LOOP_RGB
    assert viewer.status().loops == 1 and viewer.status().update_ms == 12.5
    # a later back-end revision of the match keyframe moves the edge's end with it
    revised = run.poses[loop.match_index] @ exp_se3(np.array([0, 0, 0, 0, 0.5, 0.0]))
    viewer.on_event(
        MapUpdated({loop.match_index: revised}, np.zeros(0, np.int64), np.zeros((0, 3)), 1.0)
    )
    viewer.sync()
    assert viewer.loop_edges_handle is edges
    np.testing.assert_allclose(edges.points[0, 1], centre(revised), atol=1e-6)
    # the same loop reported twice is one edge
    viewer.on_event(loop)
    viewer.sync()
    assert viewer.loop_edges_handle.points.shape == (1, 2, 3)


def test_relocalisation_is_marked_at_its_frame(run: Run, viewer: SlamViewer) -> None:
    frame = 20
    viewer.on_event(RelocalizationFailed(19, 1.9, 1, "no place candidate"))
    viewer.sync()
    assert viewer.status().status == "lost" and viewer.relocalization_handle is None
    pose = run.result.world_from_cam[frame]
    viewer.on_event(Relocalized(frame, 2.0, pose, run.keyframes[0], 120, 2))
    viewer.sync()
    marks = viewer.relocalization_handle
    assert marks is not None and marks.points.shape == (1, 3)
    assert tuple(np.asarray(marks.colors).reshape(-1, 3)[0]) == RELOCALIZED_RGB
    labels = viewer.relocalization_labels
    assert list(labels) == [frame] and labels[frame].text == f"relocalised {frame}"
    # drawn at the frame as the viewer holds it (the trajectory's vertex of frame 20)
    np.testing.assert_allclose(
        marks.points[0], viewer.trajectory_handle.points[frame, 0], atol=1e-5
    )
    assert viewer.status().relocalizations == 1
    # the final result moves the frame, and the mark with it
    viewer.show_result(run.result)
    viewer.sync()
    np.testing.assert_allclose(marks.points[0], centre(run.result.world_from_cam[frame]), atol=1e-5)
    np.testing.assert_allclose(labels[frame].position, marks.points[0], atol=1e-5)


def test_final_result_keeps_the_loop_edge(run: Run, viewer: SlamViewer) -> None:
    loop = loop_event(run)
    viewer.on_event(loop)
    viewer.show_result(run.result)
    viewer.sync()
    edges = viewer.loop_edges_handle
    assert edges is not None and edges.points.shape == (1, 2, 3)
    rows = {int(f): r for r, f in enumerate(run.result.frame_indices.tolist())}
    final = run.result.world_from_cam
    np.testing.assert_allclose(edges.points[0, 0], centre(final[rows[loop.query_index]]), atol=1e-5)
    np.testing.assert_allclose(edges.points[0, 1], centre(final[rows[loop.match_index]]), atol=1e-5)


def test_replay_draws_the_loops_and_relocalisations_of_summary_json(
    run: Run, tmp_path: Path
) -> None:
    recorder = RunRecorder()
    loop = loop_event(run)
    for ev in (loop, Relocalized(20, 2.0, run.result.world_from_cam[20], 0, 99, 1)):
        recorder(ev)
    out = tmp_path / "run"
    summary = write_outputs(run.result, out, extra={"sequence": str(run.seq_dir)}, records=recorder)
    assert summary["loops"][0]["query_frame"] == loop.query_index
    with replay_viewer(out, host="127.0.0.1", port=0) as viewer:
        edges = viewer.loop_edges_handle
        assert edges is not None and edges.points.shape == (1, 2, 3)
        final = run.result.world_from_cam
        np.testing.assert_allclose(edges.points[0, 0], centre(final[loop.query_index]), atol=1e-5)
        np.testing.assert_allclose(edges.points[0, 1], centre(final[loop.match_index]), atol=1e-5)
        assert list(viewer.relocalization_labels) == [20]
        np.testing.assert_allclose(
            viewer.relocalization_handle.points[0], centre(final[20]), atol=1e-5
        )
        assert viewer.status().loops == 1
    # a malformed entry is an error naming the file, not a crash
    summary["loops"][0]["query_frame"] = "sixty"
    (out / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(ValueError, match=r"summary\.json: malformed loops"):
        read_run(out)


def cyan_pixels(image: np.ndarray) -> int:
    """Pixels of a BGR screenshot in the loop edges' hue (the renderer shades LOOP_RGB, so the
    hue is tested, not the exact colour): green and blue well above red, close to each other."""
    r, g, b = (image[:, :, c].astype(np.int32) for c in (2, 1, 0))
    return int(((g - r > 60) & (b - r > 60) & (np.abs(g - b) < 50)).sum())


def test_browser_shows_the_loop_edge(run: Run, chromium: str, tmp_path: Path) -> None:
    """A real Chromium draws the cyan loop edge once the LoopClosed arrives (not before)."""
    assert LOOP_RGB[1] - LOOP_RGB[0] > 60 and LOOP_RGB[2] - LOOP_RGB[0] > 60
    # No points: the height colour map has cyan too.
    config = ViewerConfig(port=0, show_points=False)
    with fed_viewer(run.seq_dir, run.events, config) as viewer:
        with viewer_page(chromium, viewer, tmp_path / "chromium-profile") as devtools:
            _, before = settled_screenshot(devtools)
            viewer.on_event(loop_event(run))
            viewer.sync()
            png, after = screenshot_until(devtools, lambda image: cyan_pixels(image) > 200)
            text = devtools.evaluate("document.body.innerText")
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "viewer_loop.png").write_bytes(png)
    assert cyan_pixels(before) < 20, "cyan on screen before the loop closed"
    assert cyan_pixels(after) > 200, f"no loop edge drawn ({cyan_pixels(after)} cyan pixels)"
    assert "Loops" in text
