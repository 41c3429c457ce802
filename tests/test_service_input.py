"""The service against hostile input data: unusable first frames, absurd calibrations, huge images.

A real `vslam serve` subprocess on 127.0.0.1 (tests/service_helpers.py), real kitti_seqA frames
made hostile in a temporary folder (tests/sequence_helpers.py), real HTTP and WebSockets.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from sequence_helpers import write_kitti_with_bad_start, write_kitti_with_fx
from service_helpers import ServiceProcess, submit, wait_state, ws_connect, zip_folder

from server.db import TERMINAL
from server.sessions import encode_frame

TOKEN = "input-token-51c2"
KITTI_CALIBRATION = {
    "fx": 707.0912,
    "fy": 707.0912,
    "cx": 601.8873,
    "cy": 183.1104,
    "baseline": 0.5372,
    "width": 1226,
    "height": 370,
}
#: 10000 x 10000 px: over the service's 2**26 px (67 megapixel) decoding limit.
HUGE_SIDE = 10_000


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    root = tmp_path_factory.mktemp("input_server")
    svc = ServiceProcess(root / "data", token=TOKEN, workers=1).start()
    yield svc
    svc.stop()


@pytest.fixture
def client(server: ServiceProcess) -> Iterator[httpx.Client]:
    with server.client(trust_env=False) as c:
        yield c


def wait_done(client: httpx.Client, job_id: str) -> dict:
    return wait_state(client, job_id, TERMINAL, timeout=300)


def next_reply(ws) -> dict:
    """The next per-frame reply (pose / dropped / error), skipping map and keyframe events."""
    while True:
        msg = json.loads(ws.recv(timeout=120))
        if msg["type"] in ("pose", "dropped", "error"):
            return msg


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def no_opencv_internals(text: str) -> None:
    for internal in (".cpp", "/io/opencv", "OpenCV(", "Assertion failed", "Traceback"):
        assert internal not in text, text


# ----------------------------------------------------------------------------- first frames
@pytest.mark.data
@pytest.mark.slow
def test_job_whose_first_frames_cannot_start_a_map(client: httpx.Client, tmp_path: Path) -> None:
    seq = write_kitti_with_bad_start(tmp_path / "seq", (0, 255, 128), frames=8)
    r = submit(client, zip_folder(seq), {"preset": "kitti"})
    assert r.status_code == 202, r.text
    job = wait_done(client, r.json()["id"])
    assert job["state"] == "succeeded", job
    assert job["progress"]["frames_done"] == 8
    summary = client.get(f"/v1/jobs/{job['id']}/summary").json()
    assert summary["uninitialized_frames"] == [0, 1, 2]
    assert summary["frames"] == 5
    tum = client.get(f"/v1/jobs/{job['id']}/trajectory", params={"format": "tum"}).text
    stamps = [float(line.split()[0]) for line in tum.splitlines() if not line.startswith("#")]
    np.testing.assert_allclose(stamps, np.arange(3, 8) / 10.0, atol=1e-6)


@pytest.mark.data
@pytest.mark.slow
def test_job_where_no_frame_can_start_a_map_fails_clearly(
    client: httpx.Client, tmp_path: Path
) -> None:
    seq = write_kitti_with_bad_start(tmp_path / "seq", (0, 255, 128, 0), frames=4)
    r = submit(client, zip_folder(seq))
    assert r.status_code == 202, r.text
    job = wait_done(client, r.json()["id"])
    assert job["state"] == "failed"
    assert job["error"].startswith("none of the 4 frames could start a map"), job["error"]
    assert "internal error" not in job["error"] and "KeyError" not in job["error"]


@pytest.mark.data
@pytest.mark.slow
def test_session_frames_before_the_map_are_not_initialised(
    client: httpx.Client, server: ServiceProcess, tmp_path: Path
) -> None:
    seq = write_kitti_with_bad_start(tmp_path / "seq", (0, 255, 128), frames=6)
    r = client.post("/v1/sessions", json={"calibration": KITTI_CALIBRATION, "preset": "kitti"})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    pairs = [
        ((seq / "image_l" / f"{i:06d}.png").read_bytes(), (seq / "image_r" / f"{i:06d}.png"))
        for i in range(6)
    ]
    replies = []
    with ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream", TOKEN) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        for i, (left, right) in enumerate(pairs):
            ws.send(encode_frame(0.1 * i, left, right.read_bytes(), frame=i))
            replies.append(next_reply(ws))
            if i == 2:  # only unusable frames so far: an empty trajectory, not an error
                r = client.get(f"/v1/sessions/{sid}/trajectory", params={"format": "tum"})
                rows = [ln for ln in r.text.splitlines() if ln and not ln.startswith("#")]
                assert r.status_code == 200 and rows == [], r.text
                info = client.get(f"/v1/sessions/{sid}").json()
                assert info["last_status"] == "not_initialized" and info["last_pose"] is None
    assert [m["type"] for m in replies] == ["pose"] * 6, replies
    assert [m["status"] for m in replies] == ["not_initialized"] * 3 + [
        "initialized",
        "tracking",
        "tracking",
    ]
    assert all(m["world_from_cam"] is None and m["tum"] is None for m in replies[:3])
    assert np.allclose(replies[3]["world_from_cam"], np.eye(4))
    assert replies[5]["world_from_cam"][2][3] > 1.0  # about 1 m forward per frame
    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["frames_processed"] == 6 and info["frames_failed"] == 0
    assert client.delete(f"/v1/sessions/{sid}").status_code == 204


# ----------------------------------------------------------------------------- calibrations
ABSURD_SESSIONS = [
    ("fx", 1e300),
    ("fx", 5e-324),
    ("fy", 5e-324),
    ("baseline", 5e-324),
    ("baseline", 537.2),
    ("cx", 1e308),
    ("cy", -40.0),
]


@pytest.mark.parametrize(("field", "value"), ABSURD_SESSIONS)
def test_session_with_an_absurd_calibration_is_refused(
    client: httpx.Client, field: str, value: float
) -> None:
    before = client.get("/v1/sessions").json()
    body = {"calibration": KITTI_CALIBRATION | {field: value}}
    r = client.post("/v1/sessions", json=body)
    if r.status_code == 201:  # the defect: do not let it hold a slot for the next tests
        client.delete(f"/v1/sessions/{r.json()['id']}")
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert f"{field} = {value!r}".removesuffix(".0") in detail, detail
    assert client.get("/v1/sessions").json() == before  # no session slot is held


def test_session_with_all_three_tiny_is_refused(client: httpx.Client) -> None:
    tiny = {"fx": 5e-324, "fy": 5e-324, "baseline": 5e-324}
    r = client.post("/v1/sessions", json={"calibration": KITTI_CALIBRATION | tiny})
    assert r.status_code == 422 and "fx = 5e-324 px is outside" in r.json()["detail"]
    r = client.post("/v1/sessions", content=b'{"calibration": {"fx": NaN}}')
    assert r.status_code == 422


@pytest.mark.data
@pytest.mark.parametrize(("fx", "words"), [(1e300, "fx = 1e+300 px"), (5e-324, "fx = 5e-324 px")])
def test_job_with_an_absurd_calib_txt_is_refused(
    client: httpx.Client, tmp_path: Path, fx: float, words: str
) -> None:
    seq = write_kitti_with_fx(tmp_path / "seq", fx)
    r = submit(client, zip_folder(seq))
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail.startswith(f"calib.txt: {words} is outside 0.1 to 100 times"), detail


@pytest.mark.data
def test_job_with_a_principal_point_outside_the_image_is_refused(
    client: httpx.Client, tmp_path: Path
) -> None:
    seq = write_kitti_with_bad_start(tmp_path / "seq", (), frames=3)
    rows = (seq / "calib.txt").read_text().splitlines()
    for k in (0, 1):
        values = rows[k].split()
        values[2] = "1e308"
        rows[k] = " ".join(values)
    (seq / "calib.txt").write_text("\n".join(rows) + "\n")
    r = submit(client, zip_folder(seq))
    assert r.status_code == 422, r.text
    assert "calib.txt: cx = 1e+308 px is outside the image" in r.json()["detail"]


# ----------------------------------------------------------------------------- huge images
@pytest.fixture(scope="module")
def huge_png() -> bytes:
    """A 100-megapixel PNG (uniform, so about 100 KB)."""
    return png(np.zeros((HUGE_SIDE, HUGE_SIDE), np.uint8))


def test_job_with_a_100_megapixel_image_names_the_file_and_its_size(
    client: httpx.Client, tmp_path: Path, huge_png: bytes
) -> None:
    seq = tmp_path / "seq"
    for side in ("left", "right"):
        (seq / side).mkdir(parents=True)
        (seq / side / "000000.png").write_bytes(huge_png)
        (seq / side / "000001.png").write_bytes(huge_png)
    calib = KITTI_CALIBRATION | {"width": HUGE_SIDE, "height": HUGE_SIDE}
    calib |= {"cx": 4999.5, "cy": 4999.5, "fx": 7000.0, "fy": 7000.0}
    (seq / "calib.yaml").write_text("".join(f"{k}: {v}\n" for k, v in calib.items()))
    r = submit(client, zip_folder(seq))
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail == (
        "left/000000.png: image of 10000x10000 px (100 megapixels) is over the decoding limit "
        "of 67.1 megapixels"
    ), detail
    no_opencv_internals(detail)


def test_session_frame_of_100_megapixels_is_a_clean_error(
    client: httpx.Client, server: ServiceProcess, huge_png: bytes
) -> None:
    r = client.post("/v1/sessions", json={"calibration": KITTI_CALIBRATION})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    with ws_connect(f"{server.ws_url}/v1/sessions/{sid}/stream", TOKEN) as ws:
        json.loads(ws.recv(timeout=30))
        ws.send(encode_frame(0.0, huge_png, huge_png, frame=7))
        msg = next_reply(ws)
    assert msg["type"] == "error" and msg["frame"] == 7
    assert msg["error"] == (
        "left image cannot be decoded: image of 10000x10000 px (100 megapixels) is over the "
        "decoding limit of 67.1 megapixels"
    ), msg
    no_opencv_internals(msg["error"])
    assert client.delete(f"/v1/sessions/{sid}").status_code == 204
