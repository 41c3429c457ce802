"""End-to-end tests of vslam.pipeline: front end + iSAM2 back end on rendered and real sequences.

Everything runs the real components (renderer, readers, tracker, GTSAM); sequences are rendered
fresh into a temporary folder with a fixed seed, so every run is reproducible.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from vslam.config import ConfigError
from vslam.eval import ate, endpoint_drift
from vslam.frames import StereoFrame, StereoSequence
from vslam.io import open_sequence
from vslam.pipeline import Pipeline, PipelineConfig, PipelineResult, run_sequence
from vslam.pipeline.events import FrameTracked, KeyframeAdded, MapUpdated, TrackingLost
from vslam.synthetic.render import RenderConfig, write_sequence

log = logging.getLogger(__name__)

RENDER = RenderConfig(num_frames=60, turns=0.5, seed=0).resized(320, 240)
NUM_FRAMES = RENDER.num_frames
# ATE bound: 1 % of the circle radius (2 m -> 2 cm).
ATE_TOL_M = 0.01 * RENDER.radius
KITTI_ATE_TOL_M = 0.30
KITTI_FRAMES = 51


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def synthetic_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A freshly rendered 60-frame half circle, 320x240 (about 3 s to render)."""
    return write_sequence(RENDER, tmp_path_factory.mktemp("synthetic") / "circle")


@pytest.fixture(scope="module")
def synthetic_seq(synthetic_dir: Path) -> StereoSequence:
    return open_sequence(synthetic_dir)


@pytest.fixture(scope="module")
def synthetic_frames(synthetic_seq: StereoSequence) -> list[StereoFrame]:
    return list(synthetic_seq)


@pytest.fixture(scope="module")
def synthetic_run(synthetic_seq: StereoSequence) -> tuple[PipelineResult, list[object]]:
    """One full SLAM run with the 'synthetic' preset and every event it emitted."""
    events: list[object] = []
    result = run_sequence(
        synthetic_seq, PipelineConfig.preset("synthetic"), subscribers=[events.append]
    )
    return result, events


def _is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    R = T[:3, :3]
    return (
        T.shape == (4, 4)
        and bool(np.isfinite(T).all())
        and np.allclose(R.T @ R, np.eye(3), atol=atol)
        and np.linalg.det(R) > 0
        and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0])
    )


# ----------------------------------------------------------------------------- synthetic runs
def test_synthetic_end_to_end_accuracy(synthetic_run, synthetic_seq) -> None:
    result, _ = synthetic_run
    n = len(synthetic_seq)
    assert n == NUM_FRAMES
    assert result.world_from_cam.shape == (n, 4, 4)
    assert result.timestamps.shape == (n,)
    np.testing.assert_allclose(result.timestamps, synthetic_seq.timestamps)
    assert len(result.statuses) == n
    assert result.lost_frames == []
    assert "lost" not in result.statuses
    assert result.complete
    assert all(_is_rigid(T) for T in result.world_from_cam)

    err = ate(result.world_from_cam, synthetic_seq.groundtruth, mode="se3")
    log.info("synthetic ATE RMSE %.4f m (max %.4f m)", err.rmse, err.max)
    assert err.rmse <= ATE_TOL_M, f"ATE RMSE {err.rmse:.4f} m > {ATE_TOL_M} m"

    k = len(result.keyframe_indices)
    assert 2 <= k < n
    assert result.keyframe_indices[0] == 0
    assert np.all(np.diff(result.keyframe_indices) > 0)
    assert result.keyframe_poses.shape == (k, 4, 4)

    assert len(result.landmark_ids) > 100
    assert result.landmarks.shape == (len(result.landmark_ids), 3)
    assert np.isfinite(result.landmarks).all()
    assert len(np.unique(result.landmark_ids)) == len(result.landmark_ids)
    assert result.landmark_colors.shape == (len(result.landmark_ids),)
    assert result.landmark_colors.dtype == np.uint8
    # landmarks lie inside the 10 m x 10 m x 4 m room (small tolerance for estimation error)
    sx, sy, sz = RENDER.room_size
    lo = np.array([-sx / 2, -sy / 2, 0.0]) - 0.5
    hi = np.array([sx / 2, sy / 2, sz]) + 0.5
    # the map is in the frame of the first camera: bring it to the world with frame 0's truth
    gt0 = synthetic_seq.groundtruth[0]
    world = result.landmarks @ gt0[:3, :3].T + gt0[:3, 3]
    inside = np.all((world >= lo) & (world <= hi), axis=1)
    assert inside.mean() > 0.95, f"only {inside.mean():.1%} of landmarks inside the room"


def test_synthetic_visual_odometry_only(synthetic_seq) -> None:
    config = PipelineConfig.preset("synthetic").with_(use_backend=False)
    events: list[object] = []
    result = run_sequence(synthetic_seq, config, subscribers=[events.append])
    n = len(synthetic_seq)
    assert result.world_from_cam.shape == (n, 4, 4)
    assert len(result.statuses) == n
    assert result.lost_frames == []
    assert all(_is_rigid(T) for T in result.world_from_cam)
    assert 2 <= len(result.keyframe_indices) < n
    assert len(result.landmark_ids) > 100
    assert np.isfinite(result.landmarks).all()
    assert sum(isinstance(e, FrameTracked) for e in events) == n
    err = ate(result.world_from_cam, synthetic_seq.groundtruth)
    log.info("synthetic VO-only ATE RMSE %.4f m", err.rmse)
    assert err.rmse <= 2 * ATE_TOL_M


def test_deterministic(synthetic_run, synthetic_seq) -> None:
    first, _ = synthetic_run
    second = run_sequence(synthetic_seq, PipelineConfig.preset("synthetic"))
    np.testing.assert_allclose(second.world_from_cam, first.world_from_cam, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(second.keyframe_indices, first.keyframe_indices)
    np.testing.assert_array_equal(second.landmark_ids, first.landmark_ids)
    np.testing.assert_allclose(second.landmarks, first.landmarks, rtol=0, atol=1e-12)
    assert second.statuses == first.statuses


# ----------------------------------------------------------------------------- events
def test_events_match_the_result(synthetic_run) -> None:
    result, events = synthetic_run
    n = len(result.timestamps)
    tracked = [e for e in events if isinstance(e, FrameTracked)]
    added = [e for e in events if isinstance(e, KeyframeAdded)]
    updates = [e for e in events if isinstance(e, MapUpdated)]
    assert not any(isinstance(e, TrackingLost) for e in events)

    assert len(tracked) == n
    assert [e.index for e in tracked] == list(range(n))
    np.testing.assert_allclose([e.timestamp for e in tracked], result.timestamps)
    assert [e.status for e in tracked] == result.statuses
    assert all(_is_rigid(e.world_from_cam) for e in tracked)
    assert all(e.fps > 0 for e in tracked)
    kf_from_events = [e.index for e in tracked if e.is_keyframe]
    assert kf_from_events == result.keyframe_indices.tolist()

    assert len(added) == len(result.keyframe_indices)
    assert [e.index for e in added] == result.keyframe_indices.tolist()
    assert all(_is_rigid(e.world_from_cam) for e in added)
    assert sum(len(e.new_landmark_ids) for e in added) >= len(result.landmark_ids)
    for e in added:
        assert e.new_landmark_positions.shape == (len(e.new_landmark_ids), 3)

    # one map update per keyframe, right after its KeyframeAdded, carrying that keyframe's pose
    assert len(updates) == len(added)
    order = [type(e).__name__ for e in events if not isinstance(e, FrameTracked)]
    assert order == ["KeyframeAdded", "MapUpdated"] * len(added)
    for kf_event, update in zip(added, updates, strict=True):
        assert kf_event.index in update.keyframe_poses
        np.testing.assert_allclose(update.keyframe_poses[kf_event.index], kf_event.world_from_cam)
        assert all(_is_rigid(T) for T in update.keyframe_poses.values())
        assert set(update.keyframe_poses) <= set(result.keyframe_indices.tolist())
        assert update.landmark_positions.shape == (len(update.landmark_ids), 3)
        assert np.isfinite(update.landmark_positions).all()
        assert update.update_ms >= 0
    seen = set().union(*(u.keyframe_poses for u in updates))
    assert seen == set(result.keyframe_indices.tolist())


def test_backend_revises_earlier_keyframes(synthetic_run) -> None:
    """MapUpdated events report new poses for keyframes that were already in the map."""
    result, events = synthetic_run
    last: dict[int, np.ndarray] = {}
    revisions: list[tuple[int, float]] = []
    for update in (e for e in events if isinstance(e, MapUpdated)):
        for index, pose in update.keyframe_poses.items():
            if index in last:
                change = float(np.abs(pose - last[index]).max())
                if change > 1e-9:
                    revisions.append((index, change))
            last[index] = pose
    assert revisions, "no keyframe pose was ever revised by the back end"
    revised_kfs = {i for i, _ in revisions}
    assert len(revised_kfs) >= 2
    # revisions are corrections, not jumps: below a few centimetres on this clean sequence
    assert max(c for _, c in revisions) < 0.05


def test_raising_subscriber_does_not_stop_the_run(
    synthetic_frames, synthetic_seq, caplog: pytest.LogCaptureFixture
) -> None:
    frames = synthetic_frames[:15]
    pipeline = Pipeline(synthetic_seq.camera, PipelineConfig.preset("synthetic"))
    calls = {"bad": 0}

    def bad(event: object) -> None:
        calls["bad"] += 1
        raise RuntimeError("viewer bug")

    good: list[object] = []
    pipeline.subscribe(bad)
    pipeline.subscribe(good.append)
    late: list[object] = []
    unsubscribe = pipeline.subscribe(late.append)
    unsubscribe()
    with caplog.at_level(logging.ERROR, logger="vslam.pipeline.events"):
        result = pipeline.run(frames)
    assert result.world_from_cam.shape == (15, 4, 4)
    assert result.lost_frames == []
    assert calls["bad"] == len(good) > 15  # every event reached both, frames and keyframes
    assert sum(isinstance(e, FrameTracked) for e in good) == 15
    assert late == []
    assert any("viewer bug" in (r.exc_text or "") or r.exc_info for r in caplog.records)
    assert any("event subscriber" in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------------------- live use
def test_live_frame_by_frame_matches_run(synthetic_run, synthetic_frames, synthetic_seq) -> None:
    batch, _ = synthetic_run
    pipeline = Pipeline(synthetic_seq.camera, PipelineConfig.preset("synthetic"))
    for frame in synthetic_frames:
        out = pipeline.process(frame)
        assert out.index == frame.index
        assert out.world_from_cam.shape == (4, 4)
    result = pipeline.finish()
    assert result.world_from_cam.shape == (len(synthetic_frames), 4, 4)
    assert result.lost_frames == []
    # same frames, same configuration: the same trajectory as the batch run
    np.testing.assert_allclose(result.world_from_cam, batch.world_from_cam, rtol=0, atol=1e-12)


def test_live_finish_midway_then_continue(synthetic_frames, synthetic_seq) -> None:
    """finish() can be called at any time of a live session and the session goes on."""
    pipeline = Pipeline(synthetic_seq.camera, PipelineConfig.preset("synthetic"))
    for frame in synthetic_frames[:20]:
        pipeline.process(frame)
    partial = pipeline.finish()
    assert partial.world_from_cam.shape == (20, 4, 4)
    assert ate(partial.world_from_cam, synthetic_seq.groundtruth[:20]).rmse <= ATE_TOL_M
    for frame in synthetic_frames[20:]:
        pipeline.process(frame)
    full = pipeline.finish()
    assert full.world_from_cam.shape == (len(synthetic_frames), 4, 4)
    assert full.lost_frames == []
    assert ate(full.world_from_cam, synthetic_seq.groundtruth).rmse <= ATE_TOL_M


@pytest.mark.parametrize(
    ("num_blank", "relocalize", "recovery"),
    [(1, True, "tracking"), (6, True, "tracking"), (6, False, "reinitialized")],
)
def test_blank_frames_are_lost_then_recovered(
    synthetic_frames, synthetic_seq, num_blank: int, relocalize: bool, recovery: str
) -> None:
    """All-zero frames inserted mid-sequence: lost, then found again in the same map; without
    relocalisation a long gap re-initialises (a new map segment)."""
    at = 30
    frames = synthetic_frames
    blank = np.zeros_like(frames[0].left)
    dt = frames[at].timestamp - frames[at - 1].timestamp
    fed = list(frames[:at])
    for k in range(num_blank):
        t = frames[at - 1].timestamp + dt * (k + 1) / (num_blank + 1)
        fed.append(StereoFrame(at + k, t, blank, blank.copy()))
    fed += [StereoFrame(f.index + num_blank, f.timestamp, f.left, f.right) for f in frames[at:]]

    config = PipelineConfig.preset("synthetic")
    config = config.with_(loops=config.loops.with_(relocalize=relocalize))
    pipeline = Pipeline(synthetic_seq.camera, config)
    lost_events: list[int] = []
    pipeline.subscribe(lambda e: lost_events.append(e.index) if isinstance(e, TrackingLost) else 0)
    statuses = [pipeline.process(f).status for f in fed]
    result = pipeline.finish()

    blanks = list(range(at, at + num_blank))
    assert result.world_from_cam.shape == (len(fed), 4, 4)
    assert np.isfinite(result.world_from_cam).all()
    assert result.statuses == statuses
    assert [statuses[i] for i in blanks] == ["lost"] * num_blank
    assert result.lost_frames == blanks
    assert lost_events == blanks
    after = statuses[at + num_blank :]
    assert after[0] == recovery
    assert all(s in ("tracking", "reinitialized") for s in after)
    assert after[-10:] == ["tracking"] * 10
    # the real frames are still well localised
    real = [i for i in range(len(fed)) if i not in blanks]
    err = ate(result.world_from_cam[real], synthetic_seq.groundtruth)
    assert err.rmse <= ATE_TOL_M, f"ATE RMSE {err.rmse:.4f} m after {num_blank} blank frame(s)"


# ----------------------------------------------------------------------------- bad input
def test_frame_size_mismatch_raises(synthetic_frames, synthetic_seq) -> None:
    cam = synthetic_seq.camera
    pipeline = Pipeline(cam, PipelineConfig.preset("synthetic"))
    small = np.zeros((cam.height // 2, cam.width // 2), np.uint8)
    with pytest.raises(ValueError, match=r"160x120 differs from the calibration's 320x240"):
        pipeline.process(StereoFrame(0, 0.0, small, small.copy()))
    # the rejected frame left no trace: the pipeline still works from the first real frame
    for frame in synthetic_frames[:3]:
        pipeline.process(frame)
    with pytest.raises(ValueError, match="differs from the calibration"):
        pipeline.process(StereoFrame(3, synthetic_frames[3].timestamp, small, small.copy()))
    assert pipeline.finish().world_from_cam.shape == (3, 4, 4)


def test_timestamp_going_backwards_raises(synthetic_frames, synthetic_seq) -> None:
    pipeline = Pipeline(synthetic_seq.camera, PipelineConfig.preset("synthetic"))
    for frame in synthetic_frames[:5]:
        pipeline.process(frame)
    f = synthetic_frames[5]
    back = StereoFrame(5, synthetic_frames[3].timestamp, f.left, f.right)
    with pytest.raises(ValueError, match="before the previous frame"):
        pipeline.process(back)
    pipeline.process(f)
    assert pipeline.finish().world_from_cam.shape == (6, 4, 4)


def test_unknown_preset_raises() -> None:
    with pytest.raises(ConfigError, match="unknown pipeline preset 'no_such_preset'"):
        PipelineConfig.preset("no_such_preset")


# ----------------------------------------------------------------------------- real data
@pytest.mark.data
def test_kitti_seq_a(kitti_seq_a: Path) -> None:
    seq = open_sequence(kitti_seq_a)
    assert len(seq) == KITTI_FRAMES
    result = run_sequence(seq, PipelineConfig.preset("kitti"))
    assert result.world_from_cam.shape == (KITTI_FRAMES, 4, 4)
    assert len(result.statuses) == KITTI_FRAMES
    assert result.lost_frames == []
    assert np.isfinite(result.landmarks).all()
    err = ate(result.world_from_cam, seq.groundtruth)
    drift = endpoint_drift(result.world_from_cam, seq.groundtruth)
    log.warning(
        "kitti_seqA: ATE RMSE %.3f m, end-point drift %.3f m (%.2f %% of %.1f m), %.2f deg",
        err.rmse,
        drift.error_m,
        drift.error_pct,
        drift.path_length_m,
        drift.rot_error_deg,
    )
    assert err.rmse <= KITTI_ATE_TOL_M, f"ATE RMSE {err.rmse:.3f} m > {KITTI_ATE_TOL_M} m"
