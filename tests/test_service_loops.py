"""Loop closure and relocalisation through the service: a real `vslam serve` on 127.0.0.1, the
real pipeline on real KITTI frames, real WebSockets.

- there and back on kitti_seqA (forward, then back over every second frame, re-exposed): the
  job events WebSocket and a live session must carry `loop_closed`, and the job record and
  summary.json its loop;
- kitti_seqA with 5 frames blacked out: `relocalized` on the first good frame after them;
- forward-only: no loop, and the records still say so.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import service_helpers
from conftest import require_data
from service_helpers import ServiceProcess, ws_connect

from server.sessions import encode_frame
from vslam.io import open_sequence

TOKEN = "loops-token-41c9"
#: Frames of kitti_seqA; the way back of there_and_back starts here.
KITTI_FRAMES = 51
BLACKOUT_START = 20
BLACKOUT_COUNT = 5


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    root = tmp_path_factory.mktemp("loops")
    env = {"VSLAM_MAX_UPLOAD_MB": "200", "VSLAM_MAX_UNCOMPRESSED_MB": "400"}
    env["VSLAM_LIVE_VIEWER"] = "false"
    svc = ServiceProcess(root / "data", token=TOKEN, workers=1, env=env).start()
    yield svc
    svc.stop()


@pytest.fixture
def client(server: ServiceProcess) -> Iterator[httpx.Client]:
    with server.client(trust_env=False) as c:
        yield c


@pytest.fixture(scope="module")
def there_and_back_seq() -> object:
    from vslam.synthetic.variants import there_and_back

    return there_and_back(open_sequence(require_data("kitti_seqA")), seed=16)


@pytest.fixture(scope="module")
def there_and_back_dir(there_and_back_seq: object, tmp_path_factory: pytest.TempPathFactory):
    from vslam.synthetic.variants import write_variant

    return write_variant(there_and_back_seq, tmp_path_factory.mktemp("tab") / "there_and_back")


@pytest.fixture(scope="module")
def blackout_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vslam.synthetic.variants import blackout, write_variant

    seq = blackout(open_sequence(require_data("kitti_seqA")), BLACKOUT_START, BLACKOUT_COUNT)
    return write_variant(seq, tmp_path_factory.mktemp("blackout") / "blackout")


def run_job(client: httpx.Client, server: ServiceProcess, folder: Path) -> tuple[dict, list]:
    """(final job record, every events-WebSocket message) of a kitti-preset job on `folder`."""
    return service_helpers.run_job(client, server, folder, "kitti", TOKEN)


def assert_pose(matrix: object) -> None:
    T = np.asarray(matrix, dtype=np.float64)
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)


def assert_loop_message(msg: dict) -> None:
    assert msg["type"] == "loop_closed"
    assert msg["query_frame"] >= KITTI_FRAMES > msg["match_frame"] >= 0  # found on the way back
    assert msg["inliers"] > 0 and msg["fused"] >= 0 and msg["update_ms"] > 0
    assert msg["method"] in ("isam2", "pose_graph")
    assert msg["correction_m"] >= 0 and msg["correction_deg"] >= 0
    assert msg["keyframes"] and msg["keyframes_moved"] == len(msg["keyframes"])
    for key, pose in msg["keyframes"].items():
        assert int(key) >= 0
        assert_pose(pose)


def test_forward_only_job_reports_no_loop(client: httpx.Client, server: ServiceProcess) -> None:
    """kitti_seqA forward: no loop_closed message, and the record's lists say none."""
    job, events = run_job(client, server, require_data("kitti_seqA"))
    kinds = {e["type"] for e in events}
    assert "loop_closed" not in kinds and "pose" in kinds
    assert job["loops"] == []
    assert job["relocalization"]["attempts"] == len(
        [e for e in events if e["type"] in ("relocalized", "relocalization_failed")]
    )
    progress = [e for e in events if e["type"] == "progress"]
    assert progress and all(e["loops"] == 0 for e in progress)
    summary = client.get(f"/v1/jobs/{job['id']}/summary").json()
    assert summary["loops"] == job["loops"] and summary["relocalization"] == job["relocalization"]


def test_there_and_back_job_reports_its_loop(
    client: httpx.Client, server: ServiceProcess, there_and_back_dir: Path
) -> None:
    job, events = run_job(client, server, there_and_back_dir)
    loops = [e for e in events if e["type"] == "loop_closed"]
    assert loops, f"no loop_closed among {sorted({e['type'] for e in events})}"
    for msg in loops:
        assert_loop_message(msg)
    # the record and summary.json list the same loops the WebSocket announced
    assert [(lp["query_frame"], lp["match_frame"]) for lp in job["loops"]] == [
        (m["query_frame"], m["match_frame"]) for m in loops
    ]
    summary = client.get(f"/v1/jobs/{job['id']}/summary").json()
    assert summary["loops"] == job["loops"]
    assert [e for e in events if e["type"] == "progress"][-1]["loops"] == len(loops)


def test_there_and_back_session_streams_its_loop(
    client: httpx.Client, server: ServiceProcess, there_and_back_seq: object
) -> None:
    seq = there_and_back_seq
    left = seq.camera.left
    calibration = {
        "fx": left.fx,
        "fy": left.fy,
        "cx": left.cx,
        "cy": left.cy,
        "baseline": seq.camera.baseline,
        "width": left.width,
        "height": left.height,
    }
    # Sync back end: every loop is closed before its frame's reply. In parallel mode (the
    # default) a loop closed in the back-end process reaches the stream with a later frame, so
    # the last loops of a finite clip could come after its last frame.
    body = {"calibration": calibration, "preset": "kitti", "sync_backend": True}
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    loops: list[dict] = []
    poses = 0
    try:
        with ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream", token=TOKEN) as ws:
            assert json.loads(ws.recv(timeout=30))["type"] == "hello"
            for i in range(len(seq)):
                frame = seq.frame(i)
                pngs = [cv2.imencode(".png", img)[1].tobytes() for img in (frame.left, frame.right)]
                ws.send(encode_frame(frame.timestamp, *pngs, frame=i))
                while True:  # events first, then the frame's own reply
                    msg = json.loads(ws.recv(timeout=120))
                    if msg["type"] == "loop_closed":
                        loops.append(msg)
                    if msg["type"] in ("pose", "dropped", "error"):
                        break
                assert msg["type"] == "pose", msg
                poses += 1
                assert msg["loops"] == len(loops)
        info = client.get(f"/v1/sessions/{sid}").json()
    finally:
        client.delete(f"/v1/sessions/{sid}")
    assert poses == len(seq)
    assert loops, "no loop_closed message in the session stream"
    for msg in loops:
        assert_loop_message(msg)
    assert info["loops"] == len(loops)


def test_blackout_job_reports_the_relocalisation(
    client: httpx.Client, server: ServiceProcess, blackout_dir: Path
) -> None:
    job, events = run_job(client, server, blackout_dir)
    first_good = BLACKOUT_START + BLACKOUT_COUNT
    relocs = [e for e in events if e["type"] == "relocalized"]
    assert relocs, f"no relocalized among {sorted({e['type'] for e in events})}"
    assert relocs[0]["index"] == first_good
    assert relocs[0]["inliers"] > 0 and relocs[0]["match_frame"] < BLACKOUT_START
    assert_pose(relocs[0]["world_from_cam"])
    assert len(relocs[0]["tum"]) == 8
    failed = [e for e in events if e["type"] == "relocalization_failed"]
    assert all(BLACKOUT_START <= e["index"] < first_good and e["reason"] for e in failed)
    record = job["relocalization"]
    assert record["successes"][0]["frame"] == first_good
    assert record["failures"] == len(failed) and record["lost_at_end"] is False
    assert client.get(f"/v1/jobs/{job['id']}/summary").json()["relocalization"] == record
