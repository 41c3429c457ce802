"""Frames that cannot start a map (black, over-exposed, textureless) at the start of a sequence.

Real KITTI frames (kitti_seqA) with the first few replaced by unusable images, written to a
temporary KITTI-layout folder: the frames before the first usable one are reported as not
initialised with no pose, the map starts at the first usable frame, and a sequence with no usable
frame at all ends with a clear error, in the library and through `vslam run` (a subprocess).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sequence_helpers import vslam_run, write_kitti_with_bad_start

from vslam.eval import ate
from vslam.frames import StereoFrame
from vslam.geometry.se3 import invert_se3
from vslam.io import SequenceError, open_sequence, read_tum
from vslam.pipeline import FrameTracked, NoMapError, Pipeline, PipelineConfig, TrackingLost
from vslam.viewer.model import MapModel

FRAMES = 14
#: Unusable images: black, over-exposed (saturated white), textureless mid-grey.
BAD_LEVELS = (0, 255, 128)
ATE_TOL_M = 0.15  # 11 real frames, about 12 m driven; the untouched run is near 0.05 m


@pytest.fixture(scope="module")
def bad_start(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_kitti_with_bad_start(
        tmp_path_factory.mktemp("bad_start") / "seq", BAD_LEVELS, FRAMES
    )


@pytest.fixture(scope="module")
def all_bad(tmp_path_factory: pytest.TempPathFactory) -> Path:
    levels = (0, 255, 128, 0, 255)
    return write_kitti_with_bad_start(tmp_path_factory.mktemp("all_bad") / "seq", levels, 5)


# ----------------------------------------------------------------------------- library
@pytest.mark.data
def test_map_starts_at_the_first_usable_frame(bad_start: Path) -> None:
    seq = open_sequence(bad_start)
    nbad = len(BAD_LEVELS)
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("kitti"))
    events: list[object] = []
    pipeline.subscribe(events.append)
    result = pipeline.run(seq)

    assert result.uninitialized_frames == list(range(nbad))
    assert result.frame_indices.tolist() == list(range(nbad, FRAMES))
    assert result.world_from_cam.shape == (FRAMES - nbad, 4, 4)
    assert result.timestamps.tolist() == seq.timestamps[nbad:].tolist()
    assert result.statuses[0] == "initialized"
    assert set(result.statuses[1:]) == {"tracking"}
    assert result.lost_frames == []
    assert result.keyframe_indices[0] == 0  # row 0 = frame nbad starts the map
    np.testing.assert_allclose(result.world_from_cam[0], np.eye(4), atol=1e-9)

    # the browser viewer's model folds the same events: no frame drawn before the map
    model = MapModel(seq.camera.left)
    for event in events:
        model.apply(event)
        if isinstance(event, FrameTracked) and event.index == nbad - 1:
            assert model.num_frames == 0 and model.status().status == "not_initialized"
        if isinstance(event, FrameTracked) and event.index == nbad:
            break
    assert model.num_frames == 1 and model.status().status == "initialized"

    tracked = [e for e in events if isinstance(e, FrameTracked)]
    assert [e.index for e in tracked] == list(range(FRAMES))
    assert [e.status for e in tracked[:nbad]] == ["not_initialized"] * nbad
    assert all(e.world_from_cam is None for e in tracked[:nbad])
    assert all(e.world_from_cam is not None for e in tracked[nbad:])
    assert not any(isinstance(e, TrackingLost) for e in events)

    gt = seq.groundtruth
    assert gt is not None
    gt_rel = np.einsum("ij,njk->nik", invert_se3(gt[nbad]), gt[nbad:])
    err = ate(result.world_from_cam, gt_rel).rmse
    assert err < ATE_TOL_M, f"ATE {err:.3f} m"


@pytest.mark.data
def test_finish_before_and_after_the_map_starts(bad_start: Path) -> None:
    """finish() is callable at any time (live sessions): empty before the map, then normal."""
    seq = open_sequence(bad_start)
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("kitti"))
    for i in range(2):
        result = pipeline.process(seq.frame(i))
        assert result.status == "not_initialized"
        assert result.world_from_cam is None
        assert not result.is_keyframe
    early = pipeline.finish(complete=False)
    assert early.world_from_cam.shape == (0, 4, 4)
    assert early.keyframe_indices.size == 0 and early.landmark_ids.size == 0
    assert early.uninitialized_frames == [0, 1]
    for i in range(2, 6):
        pipeline.process(seq.frame(i))
    later = pipeline.finish()
    assert later.frame_indices.tolist() == [3, 4, 5]
    assert later.uninitialized_frames == [0, 1, 2]
    assert later.statuses == ["initialized", "tracking", "tracking"]


@pytest.mark.data
def test_no_usable_frame_raises_a_clear_error(all_bad: Path) -> None:
    seq = open_sequence(all_bad)
    pipeline = Pipeline(seq.camera, PipelineConfig.preset("kitti"))
    with pytest.raises(NoMapError, match=r"none of the 5 frames could start a map") as info:
        pipeline.run(seq)
    assert isinstance(info.value, SequenceError)  # what the CLI and the job worker report
    # the pipeline is still usable afterwards, and the frames had no pose
    assert pipeline.finish().uninitialized_frames == [0, 1, 2, 3, 4]


@pytest.mark.data
def test_vo_only_starts_at_the_first_usable_frame(bad_start: Path) -> None:
    seq = open_sequence(bad_start, max_frames=6)
    result = Pipeline(seq.camera, PipelineConfig.preset("kitti").with_(use_backend=False)).run(seq)
    assert result.uninitialized_frames == [0, 1, 2]
    assert result.statuses == ["initialized", "tracking", "tracking"]
    assert np.isfinite(result.landmarks).all() and len(result.landmarks) > 500


def test_uninitialised_frame_of_a_blank_image_is_not_lost() -> None:
    """Without any data: a blank first frame on a made-up camera is not_initialized, no pose."""
    from vslam.geometry.camera import PinholeCamera, StereoCamera

    camera = StereoCamera(PinholeCamera(300.0, 300.0, 159.5, 119.5, 320, 240), 0.2)
    blank = np.zeros((240, 320), np.uint8)
    pipeline = Pipeline(camera, PipelineConfig.preset("default"))
    result = pipeline.process(StereoFrame(0, 0.0, blank, blank.copy()))
    assert result.status == "not_initialized"
    assert pipeline.finish(complete=False).world_from_cam.shape == (0, 4, 4)


# ----------------------------------------------------------------------------- CLI
@pytest.mark.data
def test_cli_runs_a_sequence_with_a_bad_start(bad_start: Path, tmp_path: Path) -> None:
    proc = vslam_run(bad_start, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    nbad = len(BAD_LEVELS)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["frames"] == FRAMES - nbad
    assert summary["uninitialized_frames"] == list(range(nbad))
    # evaluated against the ground truth of the frames that have a pose (not the first ones)
    assert summary["evaluation"]["ate"]["rmse_m"] < ATE_TOL_M
    poses, stamps = read_tum(tmp_path / "out" / "trajectory_tum.txt")
    assert poses.shape == (FRAMES - nbad, 4, 4)
    np.testing.assert_allclose(stamps, np.arange(nbad, FRAMES) / 10.0, atol=1e-6)


@pytest.mark.data
def test_cli_no_usable_frame_fails_cleanly(all_bad: Path, tmp_path: Path) -> None:
    proc = vslam_run(all_bad, tmp_path / "out")
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "error: none of the 5 frames could start a map" in proc.stderr
    assert "no results written" in proc.stderr
    assert not (tmp_path / "out" / "summary.json").exists()
