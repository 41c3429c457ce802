"""Loop and relocalisation records: the collector behind summary.json, the JSON the service
sends for the new events, and `vslam run` writing them.

Events are plain data, so the collector and the serialisation are fed events built here; the
command-line test runs the real pipeline on a rendered sequence.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from conftest import require_data
from typer.testing import CliRunner

from server.workers.common import event_payload
from vslam.cli import app
from vslam.geometry.se3 import exp_se3
from vslam.pipeline import (
    FrameTracked,
    LoopClosed,
    RelocalizationFailed,
    Relocalized,
    TrackingLost,
)
from vslam.pipeline.records import RunRecorder
from vslam.synthetic.render import RenderConfig, write_sequence

runner = CliRunner()


def pose(seed: int) -> np.ndarray:
    return exp_se3(np.random.default_rng(seed).normal(size=6))


def loop(query: int = 60, match: int = 4) -> LoopClosed:
    return LoopClosed(
        query, match, 143, 57, 0.4123456789, 2.5, {match: pose(1), query: pose(2)}, 8.25, "isam2"
    )


def lost_and_found() -> list:
    """Lost at 30, two failed attempts, relocalised at 33; lost again at 50 until the end."""
    return [
        FrameTracked(29, 2.9, pose(3), "tracking", False, 200, 30.0),
        TrackingLost(30, 3.0, "too few inliers"),
        FrameTracked(30, 3.0, pose(4), "lost", False, 3, 30.0),
        RelocalizationFailed(31, 3.1, 1, "no place candidate"),
        RelocalizationFailed(32, 3.2, 2, "too few PnP inliers"),
        Relocalized(33, 3.3, pose(5), 12, 88, 3),
        FrameTracked(33, 3.3, pose(5), "tracking", False, 88, 30.0),
        TrackingLost(50, 5.0, "too few inliers"),
        RelocalizationFailed(51, 5.1, 1, "no place candidate"),
        FrameTracked(51, 5.1, pose(6), "lost", False, 0, 30.0),
    ]


def test_recorder_summarises_loops_and_relocalisation() -> None:
    recorder = RunRecorder()
    assert recorder.summary() == {
        "loops": [],
        "relocalization": {
            "attempts": 0,
            "successes": [],
            "failures": 0,
            "failure_reasons": {},
            "stayed_lost": [],
            "lost_at_end": False,
        },
        "moving_objects": {
            "frames_with_objects": 0,
            "tracks": 0,
            "per_track": [],
            "per_frame": [],
        },
    }
    for event in [loop(), *lost_and_found(), loop(70, 20)]:
        recorder(event)
    summary = recorder.summary()
    assert summary["loops"] == [
        {
            "query_frame": 60,
            "match_frame": 4,
            "inliers": 143,
            "fused": 57,
            "correction_m": 0.412346,
            "correction_deg": 2.5,
            "keyframes_moved": 2,
            "update_ms": 8.25,
            "method": "isam2",
        },
        {**summary["loops"][0], "query_frame": 70, "match_frame": 20},
    ]
    reloc = summary["relocalization"]
    assert reloc["attempts"] == 4 and reloc["failures"] == 3
    assert reloc["successes"] == [{"frame": 33, "match_frame": 12, "inliers": 88, "attempts": 3}]
    assert reloc["failure_reasons"] == {"no place candidate": 2, "too few PnP inliers": 1}
    assert reloc["stayed_lost"] == [30, 31, 32, 50, 51]
    assert reloc["lost_at_end"] is True
    json.dumps(summary, allow_nan=False)


def test_service_messages_of_the_new_events_are_json() -> None:
    msg = event_payload(loop())
    assert msg is not None and msg["type"] == "loop_closed"
    assert (msg["query_frame"], msg["match_frame"], msg["inliers"], msg["fused"]) == (
        60,
        4,
        143,
        57,
    )
    assert msg["method"] == "isam2" and msg["update_ms"] == 8.25 and msg["keyframes_moved"] == 2
    assert list(msg["keyframes"]) == ["4", "60"]  # frame indices as JSON keys, in order
    np.testing.assert_allclose(np.array(msg["keyframes"]["60"]), pose(2))
    reloc = event_payload(Relocalized(33, 3.3, pose(5), 12, 88, 3))
    assert reloc is not None
    assert {k: reloc[k] for k in ("type", "index", "timestamp", "match_frame", "inliers")} == {
        "type": "relocalized",
        "index": 33,
        "timestamp": 3.3,
        "match_frame": 12,
        "inliers": 88,
    }
    assert reloc["attempts"] == 3 and len(reloc["tum"]) == 8 and reloc["tum"][0] == 3.3
    np.testing.assert_allclose(np.array(reloc["world_from_cam"]), pose(5))
    failed = event_payload(RelocalizationFailed(31, 3.1, 1, "no place candidate"))
    assert failed == {
        "type": "relocalization_failed",
        "index": 31,
        "timestamp": 3.1,
        "attempts": 1,
        "reason": "no place candidate",
    }
    for message in (msg, reloc, failed):
        assert json.loads(json.dumps(message, allow_nan=False)) == message


def test_vslam_run_writes_the_records(tmp_path: Path) -> None:
    """A forward-only rendered arc: summary.json says there were no loops and no
    relocalisation (the keys are there, so a consumer can tell "none" from "not recorded")."""
    seq = write_sequence(RenderConfig(num_frames=12, turns=0.1).resized(320, 240), tmp_path / "s")
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(seq), "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["loops"] == []
    assert summary["relocalization"]["attempts"] == 0
    assert summary["relocalization"]["lost_at_end"] is False


def test_vslam_run_lists_the_loop_of_there_and_back(tmp_path: Path) -> None:
    """kitti_seqA there and back: summary.json lists a loop found on the way back."""
    from vslam.io import open_sequence
    from vslam.synthetic.variants import there_and_back, write_variant

    variant = there_and_back(open_sequence(require_data("kitti_seqA")), seed=16)
    seq = write_variant(variant, tmp_path / "there_and_back")
    out = tmp_path / "out"
    args = ["run", str(seq), "--out", str(out), "--preset", "kitti", "--no-progress"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    loops = json.loads((out / "summary.json").read_text())["loops"]
    assert loops, "no loop in summary.json"
    first_return = int(np.argmax(variant.is_return))
    assert all(lp["query_frame"] >= first_return > lp["match_frame"] for lp in loops)
    assert f"loops {len(loops)}" in result.output
