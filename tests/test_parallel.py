"""The back end in its own process (parallel mode) on a rendered circle: the same map as sync
mode, tracking that goes on while the back end is busy, a killed back end restarted from the
map, a failing one reported with its traceback, and messages that are plain arrays.

Everything is real: the rendered images, the tracker, GTSAM in a real child process."""

from __future__ import annotations

import copy
import gc
import io
import os
import pickle
import signal
import time

import numpy as np
import pytest

from vslam.eval import ate
from vslam.frames import StereoFrame, StereoSequence
from vslam.io import open_sequence
from vslam.pipeline import BackendRestarted, Pipeline, PipelineConfig
from vslam.pipeline.backend_process import BackendProcess, BackendProcessError
from vslam.pipeline.events import KeyframeAdded, MapUpdated
from vslam.pipeline.mapping_worker import MappingWorker
from vslam.pipeline.messages import Correction, KeyframeMessage, MapState
from vslam.synthetic.render import RenderConfig, write_sequence
from vslam.synthetic.variants import disparity_offset

RENDER = RenderConfig(num_frames=60, turns=0.5, seed=0).resized(320, 240)
ATE_TOL_M = 0.01 * RENDER.radius


@pytest.fixture(scope="module")
def seq(tmp_path_factory: pytest.TempPathFactory) -> StereoSequence:
    return open_sequence(write_sequence(RENDER, tmp_path_factory.mktemp("par") / "circle"))


@pytest.fixture(scope="module")
def frames(seq: StereoSequence) -> list[StereoFrame]:
    return list(seq)


def _config(parallel: bool = True) -> PipelineConfig:
    return PipelineConfig.preset("synthetic").with_(parallel=parallel)


def _dead(pid: int, wait_s: float = 10.0) -> bool:
    """The process `pid` has exited (and was reaped) within `wait_s`."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_parallel_run_gives_the_sync_map(seq: StereoSequence) -> None:
    sync = Pipeline(seq.camera, _config(False)).run(seq)
    pipeline = Pipeline(seq.camera, _config(True))
    assert pipeline.remote is not None
    pid = pipeline.remote.pid
    assert pipeline.wait_ready()
    # No niceness by default: a niced back end starves on a busy machine (back-pressure,
    # PipelineConfig.max_backend_lag, bounds its lag instead).
    assert os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0)
    events: list[object] = []
    pipeline.subscribe(events.append)
    result = pipeline.run(seq)
    assert _dead(pid), "the back-end process outlived the run"

    assert result.complete and result.lost_frames == []
    assert result.world_from_cam.shape == sync.world_from_cam.shape
    err_sync = ate(sync.world_from_cam, seq.groundtruth).rmse
    err_par = ate(result.world_from_cam, seq.groundtruth).rmse
    assert err_par <= ATE_TOL_M, err_par
    assert err_par <= 1.5 * err_sync + 0.002, (err_par, err_sync)

    # Every keyframe is announced with its frame, in order, and revised by the back end later.
    added = [e for e in events if isinstance(e, KeyframeAdded)]
    assert [e.index for e in added] == result.keyframe_indices.tolist()
    updates = [e for e in events if isinstance(e, MapUpdated)]
    assert updates and all(u.update_ms > 0 for u in updates)
    revised = set().union(*(u.keyframe_poses for u in updates))
    assert set(result.keyframe_indices.tolist()) <= revised
    rt = result.realtime
    assert rt["backend_mode"] == "parallel" and sync.realtime["backend_mode"] == "sync"
    assert rt["backend_updates"] == len(updates) >= 1
    assert rt["backend_restarts"] == 0
    assert rt["latency_ms"]["p50"] > 0 and rt["latency_ms"]["p95"] >= rt["latency_ms"]["p50"]
    assert set(rt["backend_lag_keyframes"]) == {"mean", "p50", "p95", "max"}
    # The returned map is the back end's: the same landmarks and the keyframes' final poses.
    assert result.slam_map is not None
    assert set(result.landmark_ids.tolist()) <= set(result.slam_map.landmarks.position)
    for row in result.keyframe_indices.tolist():
        kf = int(result.frame_indices[row])
        np.testing.assert_allclose(
            result.slam_map.keyframes[kf].world_from_cam, result.world_from_cam[row]
        )


def test_tracking_goes_on_while_the_back_end_is_busy(seq: StereoSequence) -> None:
    """A slow back end (many iterations per update) lags behind; tracking does not wait, and the
    keyframes that queue up go into one update together."""
    cfg = _config()
    slow = cfg.with_(backend=cfg.backend.with_(extra_iterations=40))
    result = Pipeline(seq.camera, slow).run(seq)
    rt = result.realtime
    assert rt["backend_lag_keyframes"]["max"] >= 2, rt
    assert rt["keyframes_per_update"]["max"] >= 2, rt
    assert rt["backend_updates"] < len(result.keyframe_indices)
    assert ate(result.world_from_cam, seq.groundtruth).rmse <= ATE_TOL_M


def test_a_killed_back_end_is_restarted_from_the_map(
    seq: StereoSequence, frames: list[StereoFrame]
) -> None:
    pipeline = Pipeline(seq.camera, _config())
    events: list[object] = []
    pipeline.subscribe(events.append)
    assert pipeline.remote is not None
    first = pipeline.remote.pid
    for frame in frames[:30]:
        pipeline.process(frame)
    os.kill(first, signal.SIGKILL)
    for frame in frames[30:]:
        pipeline.process(frame)
    result = pipeline.finish()
    pipeline.close()

    restarted = [e for e in events if isinstance(e, BackendRestarted)]
    assert len(restarted) == 1, restarted
    assert restarted[0].reason == f"signal {int(signal.SIGKILL)}"
    assert restarted[0].keyframes >= 3 and restarted[0].restarts == 1
    assert 30 <= restarted[0].index < len(frames)
    assert pipeline.remote.pid != first
    assert result.realtime["backend_restarts"] == 1
    assert result.complete and result.world_from_cam.shape == (len(frames), 4, 4)
    assert ate(result.world_from_cam, seq.groundtruth).rmse <= ATE_TOL_M
    # The new back end holds the keyframes from before the death too.
    assert len(result.slam_map) == len(result.keyframe_indices)


def _message(index: int, world_from_cam: np.ndarray) -> KeyframeMessage:
    none = np.zeros(0, np.int64)
    return KeyframeMessage(
        index=index,
        timestamp=float(index),
        world_from_cam=world_from_cam,
        status="tracking",
        observation_ids=none,
        observations=np.zeros((0, 3)),
        observation_descriptors=np.zeros((0, 32), np.uint8),
        mono_ids=none,
        mono_uv=np.zeros((0, 2)),
        mono_descriptors=np.zeros((0, 32), np.uint8),
        new_landmark_ids=none,
        new_landmark_positions=np.zeros((0, 3)),
        previous_keyframe_from_cam=None,
        disparity_offset=0.0,
        active_ids=none,
    )


def test_an_error_in_the_back_end_is_raised_with_its_traceback(seq: StereoSequence) -> None:
    """Mapping's own exceptions are not deaths to restart from: they reach the caller."""
    from vslam.map import SlamMap

    remote = BackendProcess(seq.camera, _config(), None, SlamMap)
    try:
        remote.submit(_message(5, np.eye(4)))
        remote.submit(_message(5, np.eye(4)))  # the same keyframe twice: the back end refuses
        with pytest.raises(BackendProcessError, match=r"ValueError(.|\n)*keyframe") as info:
            remote.state()
        assert "Traceback" in str(info.value)
        assert remote.restarts == 0
    finally:
        remote.close()


class _ArraysOnly(pickle.Unpickler):
    """Unpickles numpy arrays, builtins and the message classes; refuses anything else."""

    ALLOWED = ("numpy", "builtins", "vslam.pipeline.messages", "copyreg", "_codecs")

    def find_class(self, module: str, name: str) -> object:
        if module.split(".")[0] in ("numpy", "builtins", "copyreg", "_codecs") or (
            module == "vslam.pipeline.messages"
        ):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"{module}.{name} is not a plain message type")


def test_messages_are_small_plain_arrays(seq: StereoSequence) -> None:
    pipeline = Pipeline(seq.camera, _config())
    assert pipeline.remote is not None
    sent: list[KeyframeMessage] = []
    received: list[Correction] = []
    submit, poll, state = pipeline.remote.submit, pipeline.remote.poll, pipeline.remote.state

    def spy_submit(message: KeyframeMessage) -> None:
        sent.append(message)
        submit(message)

    def spy_poll() -> list[Correction]:
        out = poll()
        received.extend(out)
        return out

    def spy_state(iterations: int = 0) -> tuple[list[Correction], MapState]:
        out, whole = state(iterations)
        received.extend(out)
        return out, whole

    pipeline.remote.submit = spy_submit  # type: ignore[method-assign]
    pipeline.remote.poll = spy_poll  # type: ignore[method-assign]
    pipeline.remote.state = spy_state  # type: ignore[method-assign]
    pipeline.run(seq)
    assert sent and received
    for message in [*sent, *received]:
        data = pickle.dumps(message)
        assert len(data) < 200_000, (type(message).__name__, len(data))
        back = _ArraysOnly(io.BytesIO(data)).load()
        assert type(back) is type(message)
    for correction in received:
        assert correction.poses.shape == (len(correction.pose_ids), 4, 4)
        assert correction.landmarks.shape == (len(correction.landmark_ids), 3)
    assert [c.revision for c in received] == sorted({c.revision for c in received})


def test_sync_and_parallel_are_one_config_switch(seq: StereoSequence) -> None:
    cfg = PipelineConfig.preset("kitti")
    assert cfg.parallel is False  # the library default is deterministic
    assert cfg.with_(parallel=True).parallel is True
    # Visual odometry has no back end to run apart.
    vo = Pipeline(seq.camera, cfg.with_(parallel=True, use_backend=False))
    assert vo.remote is None and not vo.parallel


def test_a_dropped_pipeline_stops_its_back_end(
    seq: StereoSequence, frames: list[StereoFrame]
) -> None:
    """A pipeline left without close() (a live user who forgot it) does not leak its process."""
    pipeline = Pipeline(seq.camera, _config())
    for frame in frames[:5]:
        pipeline.process(frame)
    assert pipeline.remote is not None
    pid = pipeline.remote.pid
    del pipeline
    gc.collect()
    assert _dead(pid), "the back-end process outlived its pipeline"


def test_a_batch_with_a_new_disparity_offset_maps_as_one_keyframe_at_a_time(
    seq: StereoSequence,
) -> None:
    """Keyframes that queued up while the front end's disparity offset moved: the ones staged
    before the change are mapped before the back end re-expresses its factors, so the batch
    ends where feeding them one at a time ends."""
    shifted = disparity_offset(seq, -1.0)
    pipeline = Pipeline(seq.camera, _config(False))
    assert pipeline.worker is not None
    sent: list[KeyframeMessage] = []
    handle = pipeline.worker.handle

    def spy(messages: list[KeyframeMessage]) -> list[Correction]:
        sent.extend(copy.deepcopy(messages))
        return handle(messages)

    pipeline.worker.handle = spy  # type: ignore[method-assign]
    pipeline.run(shifted)
    offsets = [m.disparity_offset for m in sent[:10]]
    assert offsets[0] == 0.0 and len(set(offsets)) > 1, offsets  # it moved early

    def final(batches: list[list[KeyframeMessage]]) -> np.ndarray:
        worker = MappingWorker(seq.camera, _config(), parallel=True)
        for batch in batches:
            worker.handle(copy.deepcopy(batch))
        state = worker.state(3)
        return state.poses[np.argsort(state.pose_ids)]

    one_by_one = final([[m] for m in sent])
    together = final([sent[:12], sent[12:]])
    gt = seq.groundtruth[sorted(m.index for m in sent)]
    assert ate(one_by_one, gt).rmse <= ATE_TOL_M
    assert ate(together, gt).rmse <= ATE_TOL_M
    np.testing.assert_allclose(together[:, :3, 3], one_by_one[:, :3, 3], atol=0.01)


def _break_our_end(remote: BackendProcess) -> int:
    """Make our end of `remote`'s pipe refuse to send (EBADF) while the child's end stays
    connected, so the child lives on, waiting; returns a descriptor that keeps it connected."""
    fd = remote._conn.fileno()
    keep = os.dup(fd)
    read_only = os.open(os.devnull, os.O_RDONLY)
    os.dup2(read_only, fd)
    os.close(read_only)
    return keep


@pytest.mark.parametrize("caller", ["submit", "state"])
def test_a_send_that_fails_while_the_back_end_lives_is_raised_within_seconds(
    seq: StereoSequence, caller: str
) -> None:
    """The sender thread used to end silently on OSError: keyframes piled up, and state()
    waited for its 600 s time-out. The next call now raises the reason, and the child stops."""
    from vslam.map import SlamMap

    remote = BackendProcess(seq.camera, _config(), None, SlamMap)
    keep = None
    try:
        assert remote.wait_ready(60)
        pid = remote.pid
        keep = _break_our_end(remote)
        t0 = time.monotonic()
        remote.submit(_message(0, np.eye(4)))  # the sender fails on this one
        reason = r"sending to the back-end process failed: OSError: .*Bad file descriptor"
        with pytest.raises(BackendProcessError, match=reason) as info:
            if caller == "state":
                remote.state(timeout_s=15)
            else:
                for k in range(1, 200):  # the tracker goes on adding keyframes
                    remote.submit(_message(k, np.eye(4)))
                    time.sleep(0.05)
        assert time.monotonic() - t0 < 8
        assert isinstance(info.value.__cause__, OSError)
        assert remote.restarts == 0  # the process lived: not a death to restart from
        assert _dead(pid)  # and it was stopped, not left waiting
    finally:
        remote.close()
        if keep is not None:
            os.close(keep)


def test_a_busy_back_end_defers_motion_keyframes_and_lags_less(seq: StereoSequence) -> None:
    """Every frame asks for a keyframe (gap 1), more than the back end keeps up with. With a
    lag bound of 1 keyframe, tracking defers the keyframes the motion asks for while one
    waits (each at most one frame: twice the gap), so the back end lags less than without
    back-pressure, and the map is as accurate. Sync mode, never busy, defers none."""
    every_frame = PipelineConfig.preset("synthetic")
    every_frame = every_frame.with_(frontend=every_frame.frontend.with_(kf_max_gap=1))
    sync = Pipeline(seq.camera, every_frame).run(seq)
    assert len(sync.keyframe_indices) == len(seq)
    assert sync.realtime["keyframes_deferred"] == {"total": 0}

    runs = {}
    for bound in (0, 1):  # 0: no back-pressure
        pipeline = Pipeline(seq.camera, every_frame.with_(parallel=True, max_backend_lag=bound))
        assert pipeline.wait_ready()
        runs[bound] = pipeline.run(seq)
    free, bounded = runs[0].realtime, runs[1].realtime
    assert free["keyframes_deferred"] == {"total": 0}
    assert len(runs[0].keyframe_indices) == len(seq)
    deferred = bounded["keyframes_deferred"]
    assert deferred["total"] > 0 and set(deferred) == {"total", "max_gap"}, deferred
    assert len(runs[1].keyframe_indices) + deferred["total"] == len(seq), deferred
    # No two deferrals in a row: a keyframe at least every second frame.
    assert np.diff(runs[1].frame_indices[runs[1].keyframe_indices]).max() <= 2
    lag_free, lag_bounded = free["backend_lag_keyframes"], bounded["backend_lag_keyframes"]
    assert lag_bounded["mean"] < lag_free["mean"], (lag_bounded, lag_free)
    for result in runs.values():
        assert result.complete and result.lost_frames == []
        assert ate(result.world_from_cam, seq.groundtruth).rmse <= ATE_TOL_M
