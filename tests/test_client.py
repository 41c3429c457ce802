"""`vslam.client` against a real `vslam serve` on 127.0.0.1: submit a folder and a zip, follow
a job's events to its end, download its results, cancel and delete, stream a live session
from a sequence's frames, and the errors a caller sees."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from service_helpers import RENDER, ServiceProcess, zip_folder

from vslam.client import ServiceError, VslamClient, calibration_of
from vslam.io import open_sequence, read_tum
from vslam.synthetic.render import write_sequence

TOKEN = "client-test-token-8c1d"
FRAMES = 12


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """RENDER's first 12 frames (vslam folder format)."""
    return write_sequence(
        RENDER.with_(num_frames=FRAMES), tmp_path_factory.mktemp("client") / "seq"
    )


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    root = tmp_path_factory.mktemp("client-server")
    env = {"VSLAM_MAX_SESSIONS": "1", "VSLAM_LIVE_VIEWER": "false"}
    svc = ServiceProcess(root / "data", token=TOKEN, workers=1, env=env).start()
    try:
        yield svc
    finally:
        svc.stop()


@pytest.fixture
def client(server: ServiceProcess) -> Iterator[VslamClient]:
    with VslamClient(server.url, token=TOKEN, timeout=60) as c:
        yield c


def test_a_folder_job_from_submit_to_download(
    client: VslamClient, sequence: Path, tmp_path: Path
) -> None:
    assert client.health()["status"] == "ok"
    job = client.submit(sequence, options={"sync_backend": True})
    assert job.state == "queued" and job.frames_total == FRAMES and not job.done
    events: list[dict] = []
    final = client.wait(job.id, timeout=120, on_event=events.append)
    assert final.state == "succeeded" and final.done and final.results == "complete", final
    assert final.fraction == 1.0 and final.frames_done == FRAMES
    kinds = [e["type"] for e in events]
    assert kinds[0] == "state" and kinds[-1] == "state"
    assert "pose" in kinds or "progress" in kinds  # a late subscriber may see only the states
    assert job.id in {j.id for j in client.jobs(state="succeeded")}
    out = client.download(job.id, tmp_path / "results")
    assert (out / "summary.json").is_file() and (out / "map.ply").is_file()
    poses = read_tum(out / "trajectory_tum.txt").poses
    assert poses.shape == (FRAMES, 4, 4)
    assert client.summary(job.id)["frames"] == FRAMES
    assert len(client.trajectory(job.id, "kitti").splitlines()) == FRAMES
    archive = client.download(job.id, tmp_path / "r.zip", extract=False)
    assert archive.stat().st_size > 0


def test_a_zip_job_cancelled_and_deleted(
    client: VslamClient, sequence: Path, tmp_path: Path
) -> None:
    archive = tmp_path / "seq.zip"
    archive.write_bytes(zip_folder(sequence))
    first = client.submit(archive, options={"sync_backend": True})
    second = client.submit(archive)  # queued behind the first on the one worker
    cancelled = client.cancel(second.id)
    assert cancelled.state in ("canceled", "running")
    assert client.wait(second.id, timeout=120).state == "canceled"
    assert client.cancel(second.id).state == "canceled"  # idempotent
    with pytest.raises(ServiceError) as info:
        client.download(second.id, tmp_path / "none")  # a canceled job has no results
    assert info.value.status == 409
    client.delete(second.id)
    with pytest.raises(ServiceError) as info:
        client.job(second.id)
    assert info.value.status == 404 and info.value.code == "not_found"
    assert client.wait(first.id, timeout=120).state == "succeeded"
    with pytest.raises(ServiceError) as info:
        client.cancel(first.id)
    assert info.value.status == 409 and info.value.code == "already_finished"


def test_a_live_session_from_a_sequence(client: VslamClient, sequence: Path) -> None:
    seq = open_sequence(sequence)
    with client.session(calibration_of(seq.camera), preset="synthetic", sync_backend=True) as live:
        assert live.hello["type"] == "hello" and live.hello["width"] == seq.camera.width
        replies = list(live.run(seq))
        poses = [r for r in replies if r["type"] == "pose"]
        assert len(poses) == FRAMES and [p["frame"] for p in poses] == list(range(FRAMES))
        assert poses[-1]["status"] in ("tracking", "initialized")
        tracked = np.array([p["tum"][1:4] for p in poses if p["tum"] is not None])
        assert len(tracked) >= FRAMES - 1 and np.isfinite(tracked).all()
        assert len(live.trajectory().splitlines()) >= FRAMES - 1
        assert live.map_ply().startswith(b"ply")
        assert live.info()["frames_processed"] == FRAMES
        # raw arrays and timestamps work as well as StereoFrames
        frame = next(iter(seq))
        (reply,) = [r for r in live.send(frame.left, frame.right, 100.0) if r["type"] == "pose"]
        assert reply["frame"] == FRAMES
    with pytest.raises(ServiceError) as info:
        live.info()
    assert info.value.status == 404


def test_errors_say_what_is_wrong(server: ServiceProcess, sequence: Path, tmp_path: Path) -> None:
    with VslamClient(server.url, token="wrong") as anon:
        with pytest.raises(ServiceError) as info:
            anon.jobs()
        assert info.value.status == 401 and info.value.code == "unauthorized"
        with pytest.raises(ServiceError) as info:
            list(anon.events("0" * 32))
        assert info.value.status == 401
    with VslamClient(server.url, token=TOKEN) as client:
        with pytest.raises(FileNotFoundError, match="no such folder or zip"):
            client.submit(tmp_path / "missing")
        with pytest.raises(ServiceError) as info:
            client.submit(sequence, options={"preset": "nonsense"})
        assert info.value.status == 422 and "preset" in info.value.detail
