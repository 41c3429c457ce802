"""Moving objects in the browser viewer: real pipeline events of a rendered arc, then
`MovingObjects` events (plain data, built here so the expected scene is known exactly) fed to a
real viser server, a replayed run folder with moving_objects.json, and a real headless
Chromium that must draw the object's box.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from viewer_helpers import (  # noqa: F401 (fixture)
    chromium_fixture,
    fed_viewer,
    screenshot_until,
    settled_screenshot,
    viewer_page,
)

from vslam.frontend.mover_tracks import MovingObject
from vslam.io import open_sequence
from vslam.outputs import write_outputs
from vslam.pipeline import Event, FrameTracked, MovingObjects, Pipeline, PipelineConfig
from vslam.pipeline.movers import POINTS_PER_OBJECT
from vslam.pipeline.records import RunRecorder
from vslam.synthetic.render import RenderConfig, write_sequence
from vslam.viewer import SlamViewer, ViewerConfig, replay_viewer
from vslam.viewer.movers import MIN_BOX_M, mover_node_name
from vslam.viewer.points import mover_color

RENDER = RenderConfig(num_frames=30, turns=0.25).resized(320, 240)
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
#: The object drawn in the browser test: its colour is red, a hue nothing else in that scene has.
RED_ID = 3
#: A software-rendered screenshot can take long on a loaded machine.


@dataclass
class Run:
    seq_dir: Path
    events: list[Event]
    frames: list[FrameTracked]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    seq_dir = write_sequence(RENDER, tmp_path_factory.mktemp("movers") / "seq")
    seq = open_sequence(seq_dir)
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("synthetic"))
    events: list[Event] = []
    pipeline.subscribe(events.append)
    pipeline.run(seq)
    frames = [ev for ev in events if isinstance(ev, FrameTracked)]
    assert len(frames) == RENDER.num_frames
    return Run(seq_dir, events, frames)


def object_ahead(
    frame: FrameTracked, object_id: int, size: float = 1.5, n: int = 200
) -> MovingObject:
    """A cube of `n` points `size` metres wide, 4 m in front of the frame's camera, moving
    sideways at 1.5 m/s."""
    assert frame.world_from_cam is not None
    rng = np.random.default_rng(object_id)
    pose = frame.world_from_cam
    centre = pose[:3, :3] @ np.array([0.0, 0.0, 4.0]) + pose[:3, 3]
    pts = centre + rng.uniform(-size / 2, size / 2, size=(n, 3))
    return MovingObject(
        object_id=object_id,
        centroid=pts.mean(axis=0),
        extent=pts.max(axis=0) - pts.min(axis=0),
        velocity=np.array([1.5, 0.0, 0.0]),
        num_points=n,
        points=pts,
        age=2,
    )


@pytest.fixture
def viewer(run: Run) -> Iterator[SlamViewer]:
    """A viewer (no publisher thread) fed the run's events up to its last frame."""
    with fed_viewer(run.seq_dir, run.events) as v:
        yield v


def test_objects_are_drawn_as_coloured_points_and_labelled_boxes(
    run: Run, viewer: SlamViewer
) -> None:
    last = run.frames[-1]
    a, b = object_ahead(last, 1), object_ahead(last, 2, size=0.02, n=3)
    assert viewer.moving_points_handle is None and viewer.status().moving_objects == 0
    viewer.on_event(MovingObjects(last.index, last.timestamp, (a, b)))
    viewer.sync()
    boxes, labels = viewer.moving_object_boxes, viewer.moving_object_labels
    assert sorted(boxes) == [1, 2] and sorted(labels) == [1, 2]
    assert viewer.server.scene.get_handle_by_name(mover_node_name(1)) is boxes[1]
    np.testing.assert_allclose(boxes[1].position, a.centroid, atol=1e-6)
    np.testing.assert_allclose(boxes[1].dimensions, a.extent, atol=1e-6)
    assert tuple(boxes[1].color) == mover_color(1) != mover_color(2) == tuple(boxes[2].color)
    # a tiny object still gets a visible box
    assert min(boxes[2].dimensions) == pytest.approx(MIN_BOX_M)
    assert labels[1].text == "object 1: 1.5 m/s"
    # every point of both objects, each in its object's colour
    cloud = viewer.moving_points_handle
    assert cloud is not None and cloud.points.shape == (203, 3)
    colors = np.asarray(cloud.colors).reshape(-1, 3)
    assert (colors[:200] == mover_color(1)).all() and (colors[200:] == mover_color(2)).all()
    np.testing.assert_allclose(cloud.points[:200], a.points, atol=1e-5)
    status = viewer.status()
    assert status.moving_objects == 2 and status.mover_tracks == 2


def next_frame(frame: FrameTracked, step: int) -> FrameTracked:
    """A frame `step` frames after `frame`, at its pose (the viewer only needs a new index)."""
    return FrameTracked(
        frame.index + step,
        frame.timestamp + 0.1 * step,
        frame.world_from_cam,
        "tracking",
        False,
        150,
        30.0,
    )


def test_objects_follow_their_track_and_vanish_when_it_ends(run: Run, viewer: SlamViewer) -> None:
    last = run.frames[-1]
    a = object_ahead(last, 1)
    viewer.on_event(MovingObjects(last.index, last.timestamp, (a,)))
    viewer.sync()
    box = viewer.moving_object_boxes[1]
    # the next frame has the object 0.15 m further: the same box moves
    frame = next_frame(last, 1)
    moved = MovingObject(
        1, a.centroid + [0.15, 0, 0], a.extent, a.velocity, 200, a.points + [0.15, 0, 0], age=3
    )
    viewer.on_event(frame)
    viewer.on_event(MovingObjects(frame.index, frame.timestamp, (moved,)))
    viewer.sync()
    assert viewer.moving_object_boxes[1] is box
    np.testing.assert_allclose(box.position, moved.centroid, atol=1e-6)
    np.testing.assert_allclose(viewer.moving_points_handle.points, moved.points, atol=1e-5)
    # a frame without objects (its event names the ended track): box, label and points go
    frame = next_frame(last, 2)
    viewer.on_event(frame)
    viewer.on_event(MovingObjects(frame.index, frame.timestamp, (), ended=(1,)))
    viewer.sync()
    assert not viewer.moving_object_boxes and not viewer.moving_object_labels
    assert viewer.moving_points_handle.visible is False
    assert viewer.status().moving_objects == 0 and viewer.status().mover_tracks == 1
    # a frame without any MovingObjects event clears them just the same
    viewer.on_event(MovingObjects(frame.index, frame.timestamp, (moved,)))
    viewer.on_event(next_frame(last, 3))
    viewer.sync()
    assert not viewer.moving_object_boxes


def test_replay_draws_every_track_as_last_seen(run: Run, tmp_path: Path) -> None:
    """A run folder with moving_objects.json: `vslam view` draws each track where it was last
    seen (its points: the file's bounded subsample)."""
    seq = open_sequence(run.seq_dir)
    result = Pipeline(seq.camera, PipelineConfig.preset("synthetic")).run(seq)
    recorder = RunRecorder()
    early, late = run.frames[10], run.frames[20]
    recorder(
        MovingObjects(
            early.index, early.timestamp, (object_ahead(early, 1), object_ahead(early, 2))
        )
    )
    last_seen = object_ahead(late, 1)
    recorder(MovingObjects(late.index, late.timestamp, (last_seen,), ended=(2,)))
    out = tmp_path / "run"
    write_outputs(result, out, extra={"sequence": str(run.seq_dir)}, records=recorder)
    with replay_viewer(out, host="127.0.0.1", port=0) as viewer:
        boxes = viewer.moving_object_boxes
        assert sorted(boxes) == [1, 2]
        np.testing.assert_allclose(boxes[1].position, last_seen.centroid, atol=1e-4)
        np.testing.assert_allclose(boxes[2].position, object_ahead(early, 2).centroid, atol=1e-4)
        assert viewer.moving_points_handle.points.shape == (2 * POINTS_PER_OBJECT, 3)
        assert viewer.status().moving_objects == 2
    # a malformed file is an error naming it, not a crash
    (out / "moving_objects.json").write_text('{"frames": [{"objects": [{"id": "x"}]}]}')
    with pytest.raises(ValueError, match=r"moving_objects\.json: malformed"):
        replay_viewer(out, host="127.0.0.1", port=0)


def red_mask(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of a BGR screenshot in the red object's hue (the renderer shades and
    blends the translucent box, so the hue is tested, not the exact colour)."""
    r, g, b = (image[:, :, c].astype(np.int32) for c in (2, 1, 0))
    return (r - g > 60) & (r - b > 60) & (np.abs(g - b) < 25)


def new_red_pixels(image: np.ndarray, reference: np.ndarray) -> int:
    """Pixels red in `image` and not in `reference` (the scene's own red: the axes gizmo, the
    magenta camera drawn over the orange trajectory)."""
    return int((red_mask(image) & ~red_mask(reference)).sum())


def still_red(image: np.ndarray, during: np.ndarray, reference: np.ndarray) -> int:
    """Pixels of the object's box (red in `during`, not in `reference`) still red in `image`."""
    box = red_mask(during) & ~red_mask(reference)
    return int((red_mask(image) & box).sum())


def test_a_rendered_mover_is_drawn_live(tmp_path: Path) -> None:
    """The real pipeline on a rendered box crossing the view, its events fed to the viewer as
    they come: while the box is tracked the viewer shows it, in its colour, at the reported
    centroid."""
    config = RenderConfig(
        num_frames=16, turns=0.25, movers=1, mover_layout="crossing", mover_speed=1.0
    ).resized(320, 240)
    seq = open_sequence(write_sequence(config, tmp_path / "crossing"))
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("synthetic"))
    reported: list[MovingObjects] = []
    pipeline.subscribe(lambda ev: reported.append(ev) if isinstance(ev, MovingObjects) else None)
    with SlamViewer(ViewerConfig(port=0), camera=seq.camera, start=False) as viewer:
        viewer.attach(pipeline)
        drawn = 0
        for frame in seq:
            pipeline.process(frame)
            viewer.sync()
            last = reported[-1] if reported and reported[-1].index == frame.index else None
            objects = {o.object_id: o for o in last.objects} if last is not None else {}
            boxes = viewer.moving_object_boxes
            assert sorted(boxes) == sorted(objects), frame.index
            for oid, obj in objects.items():
                np.testing.assert_allclose(boxes[oid].position, obj.centroid, atol=1e-6)
                assert tuple(boxes[oid].color) == mover_color(oid)
            drawn += bool(objects)
    assert drawn >= 5, f"the mover was drawn in {drawn} frames"


def test_browser_shows_the_moving_object(run: Run, chromium: str, tmp_path: Path) -> None:
    """A real Chromium draws the red box of object RED_ID once its MovingObjects arrives, and
    stops drawing it when a later frame has none."""
    rgb = mover_color(RED_ID)
    assert rgb[0] - rgb[1] > 150 and rgb[0] - rgb[2] > 150 and abs(rgb[1] - rgb[2]) < 25
    config = ViewerConfig(port=0, show_points=False)  # the height colour map has red too
    last = run.frames[-1]
    middle = run.frames[len(run.frames) // 2]
    with fed_viewer(run.seq_dir, run.events, config) as viewer:
        with viewer_page(chromium, viewer, tmp_path / "chromium-profile") as devtools:
            _, before = settled_screenshot(devtools)
            # the object beside the middle of the arc, where the overview camera looks
            viewer.on_event(
                MovingObjects(last.index, last.timestamp, (object_ahead(middle, RED_ID, 2.0),))
            )
            viewer.sync()
            png, during = screenshot_until(
                devtools, lambda image: new_red_pixels(image, before) > 2000
            )
            text = devtools.evaluate("document.body.innerText")
            viewer.on_event(next_frame(last, 1))
            viewer.sync()
            _, after = screenshot_until(
                devtools, lambda image: still_red(image, during, before) < 20
            )
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "viewer_moving_object.png").write_bytes(png)
    shown, left = new_red_pixels(during, before), still_red(after, during, before)
    assert shown > 2000, f"no object box drawn ({shown} red pixels more than before)"
    assert left < 20, f"the object stayed after a frame without it ({left} red pixels)"
    assert "Moving objects" in text
