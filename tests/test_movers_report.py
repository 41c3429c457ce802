"""Reports of independently moving objects: the `MovingObjects` event of a frame, its JSON (the
service's `moving_objects` message, moving_objects.json), the compact record of summary.json,
and a real run writing them.

`MovingObject` records are plain data, so the serialisation tests build them here; the run
tests use the real pipeline on a rendered sequence and check that every surface agrees with
the events the pipeline emitted.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from server.workers.common import event_payload
from vslam.cli import app
from vslam.frontend import FrameResult
from vslam.frontend.mover_tracks import MovingObject
from vslam.io import open_sequence
from vslam.outputs import OUTPUT_FILES, write_outputs
from vslam.pipeline import MovingObjects, Pipeline, PipelineConfig
from vslam.pipeline.movers import (
    MOVING_OBJECTS_FILE,
    POINTS_PER_OBJECT,
    MoverReports,
    moving_objects_record,
    object_from_record,
    tracks_last_seen,
)
from vslam.pipeline.records import RunRecorder
from vslam.synthetic.render import RenderConfig, write_sequence

runner = CliRunner()


def mover(object_id: int, frame: int, n: int = 150, age: int = 0, seed: int = 0) -> MovingObject:
    """A box of `n` points 1 m wide moving at 2 m/s along x (velocity zero on its first frame)."""
    rng = np.random.default_rng(seed + 100 * object_id + frame)
    centre = np.array([0.2 * frame + 3.0 * object_id, 0.5, 12.0])
    pts = centre + rng.uniform(-0.5, 0.5, size=(n, 3)) * [1.0, 0.6, 0.8]
    velocity = np.array([2.0, 0.0, 0.0]) if age else np.zeros(3)
    return MovingObject(
        object_id=object_id,
        centroid=pts.mean(axis=0),
        extent=pts.max(axis=0) - pts.min(axis=0),
        velocity=velocity,
        num_points=n,
        points=pts,
        pixels=rng.uniform(0, 300, size=(n, 2)),
        age=age,
    )


def frame_result(index: int, objects: tuple[MovingObject, ...]) -> FrameResult:
    return FrameResult(
        index, 0.1 * index, np.eye(4), "tracking", False, 200, 180, {}, moving_objects=objects
    )


def test_object_record_is_json_with_a_bounded_even_subsample_of_points() -> None:
    obj = mover(3, 10, n=1000, age=4)
    rec = json.loads(
        json.dumps(moving_objects_record(MovingObjects(10, 1.0, (obj,))), allow_nan=False)
    )
    assert rec["index"] == 10 and rec["timestamp"] == 1.0 and rec["ended"] == []
    (o,) = rec["objects"]
    assert {k: o[k] for k in ("id", "num_points", "age")} == {"id": 3, "num_points": 1000, "age": 4}
    np.testing.assert_allclose(o["centroid"], obj.centroid)
    np.testing.assert_allclose(o["extent"], obj.extent)
    assert o["velocity"] == [2.0, 0.0, 0.0] and o["speed_mps"] == 2.0
    pts = np.array(o["points"])
    assert pts.shape == (POINTS_PER_OBJECT, 3)
    # the subsample spans the object (first and last point kept), to 0.1 mm
    np.testing.assert_allclose(pts[[0, -1]], obj.points[[0, -1]], atol=1e-4)
    assert np.all(pts.min(axis=0) >= obj.points.min(axis=0) - 1e-4)
    # a small object keeps every point; non-finite points are left out
    small = mover(1, 10, n=5)
    small.points[2] = np.nan
    assert len(moving_objects_record(MovingObjects(10, 1.0, (small,)))["objects"][0]["points"]) == 4
    # read back, it is the same object (with the subsample as its points)
    back = object_from_record(o)
    assert back.object_id == 3 and back.num_points == 1000 and back.age == 4
    np.testing.assert_allclose(back.centroid, obj.centroid)
    np.testing.assert_allclose(back.points, pts)


def test_reports_a_frame_with_objects_and_once_more_when_a_track_ends() -> None:
    reports = MoverReports()
    a, b = mover(1, 5), mover(2, 6)
    assert reports.event(frame_result(4, ()), 4) is None
    ev = reports.event(frame_result(5, (a,)), 5)
    assert ev is not None and ev.index == 5 and ev.objects == (a,) and ev.ended == ()
    ev = reports.event(frame_result(6, (mover(1, 6, age=1), b)), 6)
    assert ev is not None and [o.object_id for o in ev.objects] == [1, 2] and ev.ended == ()
    ev = reports.event(frame_result(7, (mover(2, 7, age=1),)), 7)
    assert ev is not None and ev.ended == (1,)
    ev = reports.event(frame_result(8, ()), 8)  # the last track ended: reported, no objects
    assert ev is not None and ev.objects == () and ev.ended == (2,)
    assert reports.event(frame_result(9, ()), 9) is None
    # the index is the caller's (the pipeline's frame index without a reused map's offset)
    assert reports.event(frame_result(110, (a,)), 10).index == 10


def track_events() -> list[MovingObjects]:
    """Object 1 in frames 5..9 (2 m/s once its velocity is known), object 2 only in frame 8."""
    events = []
    for frame in range(5, 11):
        objects = [mover(1, frame, age=frame - 5)] if frame < 10 else []
        if frame == 8:
            objects.append(mover(2, frame))
        ended = (1,) if frame == 10 else (2,) if frame == 9 else ()
        events.append(MovingObjects(frame, 0.1 * frame, tuple(objects), ended))
    return events


def test_recorder_summarises_the_tracks() -> None:
    recorder = RunRecorder()
    assert recorder.summary()["moving_objects"] == {
        "frames_with_objects": 0,
        "tracks": 0,
        "per_track": [],
        "per_frame": [],
    }
    for ev in track_events():
        recorder(ev)
    summary = recorder.summary()["moving_objects"]
    assert summary["frames_with_objects"] == 5 and summary["tracks"] == 2
    assert summary["per_track"] == [
        {
            "id": 1,
            "first_frame": 5,
            "last_frame": 9,
            "frames": 5,
            "mean_speed_mps": 2.0,
            "max_points": 150,
        },
        {
            "id": 2,
            "first_frame": 8,
            "last_frame": 8,
            "frames": 1,
            "mean_speed_mps": None,
            "max_points": 150,
        },
    ]
    assert summary["per_frame"] == [
        {"frame": 5, "ids": [1]},
        {"frame": 6, "ids": [1]},
        {"frame": 7, "ids": [1]},
        {"frame": 8, "ids": [1, 2]},
        {"frame": 9, "ids": [1]},
    ]
    json.dumps(summary, allow_nan=False)


def test_service_message_of_moving_objects() -> None:
    ev = track_events()[3]
    msg = event_payload(ev)
    assert msg is not None and msg["type"] == "moving_objects"
    assert msg == {"type": "moving_objects", **moving_objects_record(ev)}
    assert [o["id"] for o in msg["objects"]] == [1, 2]
    assert json.loads(json.dumps(msg, allow_nan=False)) == msg


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sequence(
        RenderConfig(num_frames=12, turns=0.1).resized(320, 240), tmp_path_factory.mktemp("m") / "s"
    )


def test_outputs_hold_every_frames_objects(seq_dir: Path, tmp_path: Path) -> None:
    """The real pipeline's result written with recorded mover events: moving_objects.json has
    every event's record and reads back as the tracks last seen; summary.json has the record."""
    seq = open_sequence(seq_dir)
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("synthetic"))
    result = pipeline.run(seq)
    recorder = RunRecorder()
    events = track_events()
    for ev in events:
        recorder(ev)
    out = tmp_path / "run"
    summary = write_outputs(result, out, records=recorder)
    assert MOVING_OBJECTS_FILE in OUTPUT_FILES
    document = json.loads((out / MOVING_OBJECTS_FILE).read_text())
    assert document["points_per_object"] == POINTS_PER_OBJECT
    assert document["frames"] == [moving_objects_record(ev) for ev in events]
    assert (
        json.loads((out / "summary.json").read_text())["moving_objects"]
        == summary["moving_objects"]
    )
    assert summary["moving_objects"]["tracks"] == 2
    last = tracks_last_seen(document["frames"])
    assert [o.object_id for o in last] == [1, 2]
    np.testing.assert_allclose(last[0].centroid, events[4].objects[0].centroid)
    assert not list(out.glob(".*"))  # written atomically: no temporary file left


def test_vslam_run_reports_the_movers_its_pipeline_found(seq_dir: Path, tmp_path: Path) -> None:
    """`vslam run`: moving_objects.json holds exactly the MovingObjects events the same
    pipeline emits (a static rendered scene: none expected), and summary.json's record agrees."""
    out = tmp_path / "out"
    result = runner.invoke(
        app, ["run", str(seq_dir), "--out", str(out), "--no-progress", "--preset", "synthetic"]
    )
    assert result.exit_code == 0, result.output
    seq = open_sequence(seq_dir)
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("synthetic"))
    events: list[MovingObjects] = []
    pipeline.subscribe(lambda ev: events.append(ev) if isinstance(ev, MovingObjects) else None)
    pipeline.run(seq)
    document = json.loads((out / MOVING_OBJECTS_FILE).read_text())
    assert document["frames"] == [moving_objects_record(ev) for ev in events]
    record = json.loads((out / "summary.json").read_text())["moving_objects"]
    assert record["frames_with_objects"] == sum(1 for ev in events if ev.objects)
    assert record["tracks"] == len({o.object_id for ev in events for o in ev.objects})
    # a static scene: at most a stray object now and then, never most frames
    assert record["frames_with_objects"] <= 0.2 * len(seq)


def test_vslam_run_reports_a_rendered_mover(tmp_path: Path) -> None:
    """`vslam synth --movers 2 --mover-speed 1` then `vslam run`: moving_objects.json and
    summary.json report the boxes the renderer moved through the view."""
    seq = tmp_path / "movers"
    args = ["synth", str(seq), "--frames", "30", "--turns", "0.25", "--seed", "3"]
    result = runner.invoke(app, [*args, "--movers", "2", "--mover-speed", "1.0"])
    assert result.exit_code == 0, result.output
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(seq), "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    frames = json.loads((out / MOVING_OBJECTS_FILE).read_text())["frames"]
    with_objects = [f for f in frames if f["objects"]]
    assert len(with_objects) >= 10, f"movers reported in {len(with_objects)} of 30 frames"
    record = json.loads((out / "summary.json").read_text())["moving_objects"]
    assert record["frames_with_objects"] == len(with_objects) and record["tracks"] >= 1
    assert [p["frame"] for p in record["per_frame"]] == [f["index"] for f in with_objects]
