"""SLAM on real frames: loops closed on a revisit and never on forward-only runs, relocalisation
after a blackout without a new map segment, and a second run in the first run's map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import require_data

from vslam.eval import ate, endpoint_drift
from vslam.geometry.se3 import rotation_angle
from vslam.io import open_sequence
from vslam.map.reuse import load_slam_map
from vslam.mapio import save_map
from vslam.pipeline import Pipeline, PipelineConfig, PipelineResult
from vslam.pipeline.events import Event, LoopClosed, Relocalized
from vslam.synthetic.variants import SequenceVariant, blackout, there_and_back

SAMPLE = Path(__file__).resolve().parents[1] / "sample_sequences" / "synthetic_circle"


def _config(preset: str = "kitti", loops: bool = True, parallel: bool = False) -> PipelineConfig:
    cfg = PipelineConfig.preset(preset).with_(parallel=parallel)
    return cfg.with_(loops=cfg.loops.with_(enabled=loops, relocalize=loops))


def _run(seq, cfg: PipelineConfig, start_map=None) -> tuple[PipelineResult, list[Event]]:
    pipeline = Pipeline(seq.camera, cfg, start_map=start_map)
    events: list[Event] = []
    pipeline.subscribe(events.append)
    return pipeline.run(seq), events


@pytest.fixture(scope="module")
def kitti() -> SequenceVariant:
    return open_sequence(require_data("kitti_seqA"))


@pytest.fixture(scope="module")
def kitti_run(kitti) -> tuple[PipelineResult, list[Event]]:
    return _run(kitti, _config())


@pytest.fixture(scope="module")
def there_and_back_open(kitti) -> PipelineResult:
    return _run(there_and_back(kitti), _config(loops=False))[0]


@pytest.mark.parametrize("parallel", [False, True], ids=["sync", "parallel"])
def test_there_and_back_closes_loops_on_the_way_back_only(
    kitti, there_and_back_open, parallel: bool
) -> None:
    """In both back-end modes: in parallel mode the loop is closed in the back-end process
    and its corrections reach tracking later."""
    seq = there_and_back(kitti)
    gt = seq.groundtruth
    closed, events = _run(seq, _config(loops=True, parallel=parallel))
    open_ = there_and_back_open
    loops = [e for e in events if isinstance(e, LoopClosed)]
    assert loops, "no loop closed on the way back"
    assert all(seq.is_return[e.query_index] for e in loops), "a loop on the forward pass"
    assert all(not seq.is_return[e.match_index] for e in loops)
    assert all(e.num_inliers >= 30 and e.method in ("isam2", "pose_graph") for e in loops)
    end_closed = endpoint_drift(closed.world_from_cam, gt[closed.frame_indices]).error_m
    end_open = endpoint_drift(open_.world_from_cam, gt[open_.frame_indices]).error_m
    # Back at the start: with the loops the end is where the run began, without it has drifted.
    assert end_closed < 0.05 and end_closed < end_open
    a_closed = ate(closed.world_from_cam, gt[closed.frame_indices]).rmse
    a_open = ate(open_.world_from_cam, gt[open_.frame_indices]).rmse
    # Sync mode is deterministic. In parallel mode the corrections reach tracking when the back
    # end has made them, so on a loaded machine fewer frames after the loop follow it: beside a
    # CPU-bound process the ATE came out 0.0298 m against the open run's 0.0235 m.
    assert a_closed <= (1.3 * a_open if parallel else a_open) + 0.005, (a_closed, a_open)
    # Fused duplicates are gone from the map, and every map landmark is a back-end landmark.
    assert closed.slam_map is not None
    assert set(closed.landmark_ids.tolist()) <= set(closed.slam_map.landmarks.position)


def test_forward_only_sequences_close_no_loop(kitti_run) -> None:
    _, events = kitti_run
    assert not [e for e in events if isinstance(e, LoopClosed)]
    sample = open_sequence(SAMPLE)
    _, events = _run(sample, _config("synthetic"))
    assert not [e for e in events if isinstance(e, LoopClosed)]


@pytest.mark.parametrize("parallel", [False, True], ids=["sync", "parallel"])
def test_blackout_relocalizes_on_the_first_good_frame_in_the_same_map(
    kitti, parallel: bool
) -> None:
    start, count = 25, 5
    seq = blackout(kitti, start, count)
    result, events = _run(seq, _config(parallel=parallel))
    first_good = start + count
    relocs = [e for e in events if isinstance(e, Relocalized)]
    assert [e.index for e in relocs] == [first_good]
    assert "reinitialized" not in result.statuses  # no new map segment
    rows = {int(f): i for i, f in enumerate(result.frame_indices.tolist())}
    est, gt = result.world_from_cam, seq.groundtruth
    before = start - 1
    rel_est = np.linalg.inv(est[rows[before]]) @ est[rows[first_good]]
    rel_gt = np.linalg.inv(gt[before]) @ gt[first_good]
    assert np.linalg.norm(rel_est[:3, 3] - rel_gt[:3, 3]) < 0.1
    assert np.degrees(rotation_angle(rel_est[:3, :3].T @ rel_gt[:3, :3])) < 0.5
    summary_statuses = set(result.statuses[rows[start] : rows[first_good]])
    assert summary_statuses == {"lost"}


def test_second_run_from_frame_10_reports_poses_in_the_first_runs_frame(
    kitti, kitti_run, tmp_path: Path
) -> None:
    first, _ = kitti_run
    path = tmp_path / "map.npz"
    save_map(path, first, config=_config())
    later = SequenceVariant(kitti, "from10", np.arange(10, len(kitti)), kitti.timestamps[10:])
    by_frame = {int(f): i for i, f in enumerate(first.frame_indices.tolist())}
    # Growing the map runs in both back-end modes (localise-only has no back-end updates).
    for localize_only, tolerance, parallel in (
        (False, 0.1, False),
        (False, 0.1, True),
        (True, 0.3, False),
    ):
        slam_map = load_slam_map(path, kitti.camera).slam_map
        saved_keyframes = len(slam_map)
        cfg = _config(parallel=parallel).with_(localize_only=localize_only)
        second, events = _run(later, cfg, start_map=slam_map)
        assert len(second.frame_indices) == len(later)  # the first frame is localised at once
        src = later.source_index[second.frame_indices]
        first_pos = first.world_from_cam[[by_frame[int(f)] for f in src]][:, :3, 3]
        diff = np.linalg.norm(second.world_from_cam[:, :3, 3] - first_pos, axis=1)
        assert diff.max() < tolerance, (localize_only, diff.max())
        grown = len(second.slam_map)
        assert (grown == saved_keyframes) if localize_only else (grown > saved_keyframes)
