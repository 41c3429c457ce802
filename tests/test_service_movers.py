"""Moving objects through the service: a real `vslam serve` on 127.0.0.1, the real pipeline on
rendered frames (a static scene, and one with a textured box crossing the view), real
WebSockets.

Whatever `moving_objects` messages the job events WebSocket carries, the job record, its
summary.json, its moving_objects.json download and results.zip must say the same; a live
session must forward the same messages before each frame's `pose` and count the tracks. With
the mover they must not be empty.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import service_helpers
import yaml
from service_helpers import (  # noqa: F401 (fixtures)
    ServiceProcess,
    get_job,
    submit,
    synthetic_dir_fixture,
    ws_connect,
    ws_messages,
    zip_folder,
)

from server.sessions import encode_frame
from vslam.pipeline.movers import MOVING_OBJECTS_FILE
from vslam.synthetic.render import RenderConfig, write_sequence

TOKEN = "movers-token-7e21"
#: 30 frames of the service tests' arc with one box crossing the view square-on at 1 m/s.
MOVER_RENDER = RenderConfig(
    num_frames=30, turns=0.25, movers=1, mover_layout="crossing", mover_speed=1.0
).resized(320, 240)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    root = tmp_path_factory.mktemp("movers")
    env = {"VSLAM_LIVE_VIEWER": "false"}
    svc = ServiceProcess(root / "data", token=TOKEN, workers=1, env=env).start()
    yield svc
    svc.stop()


@pytest.fixture
def client(server: ServiceProcess) -> Iterator[httpx.Client]:
    with server.client(trust_env=False) as c:
        yield c


@pytest.fixture(scope="module")
def mover_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sequence(MOVER_RENDER, tmp_path_factory.mktemp("movers") / "crossing")


def run_job(client: httpx.Client, server: ServiceProcess, folder: Path) -> tuple[dict, list]:
    """(final job record, every events-WebSocket message) of a synthetic-preset job."""
    return service_helpers.run_job(client, server, folder, "synthetic", TOKEN)


def check_job_reports(client: httpx.Client, job: dict, events: list[dict]) -> list[dict]:
    """Assert that the record, summary.json, moving_objects.json and results.zip agree with
    the `moving_objects` messages of `events`; returns those messages."""
    messages = [e for e in events if e["type"] == "moving_objects"]
    for msg in messages:
        assert isinstance(msg["index"], int) and isinstance(msg["ended"], list)
        for obj in msg["objects"]:
            assert len(obj["centroid"]) == len(obj["extent"]) == len(obj["velocity"]) == 3
            assert 0 < len(obj["points"]) <= 64 and obj["num_points"] >= len(obj["points"])
    base = f"/v1/jobs/{job['id']}"
    assert job["links"]["moving_objects"] == f"{base}/moving_objects.json"
    r = client.get(job["links"]["moving_objects"])
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    document = r.json()
    assert document["frames"] == [{k: v for k, v in m.items() if k != "type"} for m in messages]
    summary = client.get(f"{base}/summary").json()
    record = summary["moving_objects"]
    assert job["moving_objects"] == record
    assert record["per_frame"] == [
        {"frame": m["index"], "ids": [o["id"] for o in m["objects"]]}
        for m in messages
        if m["objects"]
    ]
    ids = {o["id"] for m in messages for o in m["objects"]}
    assert record["tracks"] == len(ids) == len(record["per_track"])
    progress = [e for e in events if e["type"] == "progress"]
    assert progress and progress[-1]["moving_objects"] == len(ids)
    with zipfile.ZipFile(io.BytesIO(client.get(f"{base}/results.zip").content)) as zf:
        assert json.loads(zf.read(MOVING_OBJECTS_FILE)) == document
    return messages


def test_static_scene_job_reports_its_moving_objects(
    client: httpx.Client, server: ServiceProcess, synthetic_dir: Path
) -> None:
    """A rendered static scene: the reports agree (and hardly any object is found)."""
    job, events = run_job(client, server, synthetic_dir)
    messages = check_job_reports(client, job, events)
    assert sum(1 for m in messages if m["objects"]) <= 0.2 * job["progress"]["frames_total"]


def test_unknown_job_has_no_moving_objects(client: httpx.Client) -> None:
    r = client.get("/v1/jobs/0123456789abcdef/moving_objects.json")
    assert r.status_code == 404 and r.json()["code"] == "not_found"


def stream_session(
    client: httpx.Client, server: ServiceProcess, folder: Path
) -> tuple[list[dict], list[dict], dict]:
    """(pose replies, moving_objects messages, final session record) of streaming `folder`."""
    cal = yaml.safe_load((folder / "calib.yaml").read_text())
    calibration = {k: cal[k] for k in ("fx", "fy", "cx", "cy", "baseline", "width", "height")}
    r = client.post("/v1/sessions", json={"calibration": calibration, "preset": "synthetic"})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    times = [float(t) for t in (folder / "times.txt").read_text().split()]
    pairs = zip(
        sorted((folder / "left").iterdir()), sorted((folder / "right").iterdir()), strict=True
    )
    poses: list[dict] = []
    movers: list[dict] = []
    try:
        with ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream", token=TOKEN) as ws:
            assert json.loads(ws.recv(timeout=30))["type"] == "hello"
            for i, (t, (left, right)) in enumerate(zip(times, pairs, strict=True)):
                ws.send(encode_frame(t, left.read_bytes(), right.read_bytes(), frame=i))
                while True:  # events first, then the frame's own reply
                    msg = json.loads(ws.recv(timeout=120))
                    if msg["type"] == "moving_objects":
                        assert msg["index"] == i  # before the pose of its own frame
                        movers.append(msg)
                    if msg["type"] in ("pose", "dropped", "error"):
                        break
                assert msg["type"] == "pose", msg
                poses.append(msg)
                assert msg["moving_objects"] == len({o["id"] for m in movers for o in m["objects"]})
        info = client.get(f"/v1/sessions/{sid}").json()
    finally:
        client.delete(f"/v1/sessions/{sid}")
    return poses, movers, info


def test_static_scene_session_streams_its_moving_objects(
    client: httpx.Client, server: ServiceProcess, synthetic_dir: Path
) -> None:
    poses, movers, info = stream_session(client, server, synthetic_dir)
    assert len(poses) == 30
    assert info["moving_objects"] == poses[-1]["moving_objects"]
    assert sum(1 for m in movers if m["objects"]) <= 6


def test_a_crossing_mover_is_reported_by_the_job(
    client: httpx.Client, server: ServiceProcess, mover_dir: Path
) -> None:
    job, events = run_job(client, server, mover_dir)
    messages = check_job_reports(client, job, events)
    with_objects = [m for m in messages if m["objects"]]
    assert len(with_objects) >= 10, f"the mover was reported in {len(with_objects)} frames"
    record = job["moving_objects"]
    assert record["frames_with_objects"] == len(with_objects)
    longest = max(record["per_track"], key=lambda t: t["frames"])
    assert longest["frames"] >= 10
    # rendered at 1 m/s; the reported speed (world frame, smoothed) is of that order
    assert 0.4 <= longest["mean_speed_mps"] <= 2.0, longest
    obj = next(o for m in with_objects for o in m["objects"] if o["id"] == longest["id"])
    assert obj["points"] and max(obj["extent"]) < 3.0  # a box of about 1 x 0.6 x 1 m


def test_a_crossing_mover_is_streamed_by_a_session(
    client: httpx.Client, server: ServiceProcess, mover_dir: Path
) -> None:
    poses, movers, info = stream_session(client, server, mover_dir)
    assert len(poses) == MOVER_RENDER.num_frames
    with_objects = [m for m in movers if m["objects"]]
    assert len(with_objects) >= 10, f"the mover was streamed in {len(with_objects)} frames"
    assert info["moving_objects"] == poses[-1]["moving_objects"] >= 1
