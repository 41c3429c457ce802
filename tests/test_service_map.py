"""SLAM jobs that start from a saved map: the form's `map` file or `map_job_id` (an earlier
succeeded job of the same tenant), and every way such a map is refused with a 422.

A real `vslam serve` on 127.0.0.1 with two tenants (alice, bob; `VSLAM_API_KEYS`), real HTTP.
The good map is a version-2 map.npz of a real run on the rendered sequence (tests/map_helpers.py).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from map_helpers import with_slam_map, write_map_run, write_version_1
from service_helpers import ServiceProcess, submit, wait_state, zip_folder

from server.db import TERMINAL
from server.keys import hash_key
from vslam.io import open_sequence
from vslam.mapio import MAP_FILENAME, save_map
from vslam.pipeline import PipelineConfig, run_sequence
from vslam.synthetic.render import RenderConfig, write_sequence

RENDER = RenderConfig(num_frames=30, turns=0.25).resized(320, 240)
OTHER_RENDER = RenderConfig(num_frames=3, turns=0.05).resized(256, 192)
KEYS = {"alice": "alice-map-key-7f1d", "bob": "bob-map-key-2c9e"}
UNKNOWN_JOB = "0123456789abcdef0123456789abcdef"


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The sequence and its zip, another camera's zip, the good map and broken ones."""
    root = tmp_path_factory.mktemp("service_map")
    seq = write_sequence(RENDER, root / "seq")
    (root / "seq.zip").write_bytes(zip_folder(seq))
    other = write_sequence(OTHER_RENDER, root / "other")
    (root / "other.zip").write_bytes(zip_folder(other))
    result = run_sequence(open_sequence(seq), PipelineConfig.preset("synthetic"))
    good = write_map_run(result, open_sequence(seq), root / "run") / MAP_FILENAME
    with np.load(good) as z:
        data = {k: z[k] for k in z.files}
    newer = dict(data, format_version=np.asarray(3, np.int64))
    np.savez(root / "newer.npz", **newer)
    write_version_1(good, root / "v1.npz")
    np.savez(root / "foreign.npz", poses=np.eye(4))
    (root / "garbage.npz").write_bytes(b"garbage, not a map")
    raw = good.read_bytes()
    (root / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    save_map(root / "plain.npz", with_slam_map(result, None))  # a run that kept no SlamMap
    return {
        "seq.zip": root / "seq.zip",
        "other.zip": root / "other.zip",
        "good": good,
        **{n: root / f"{n}.npz" for n in ("newer", "v1", "foreign", "garbage", "truncated")},
        "plain": root / "plain.npz",
    }


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    root = tmp_path_factory.mktemp("service_map_server")
    env = {"VSLAM_API_KEYS": ",".join(f"{n}:{hash_key(k)}:user" for n, k in KEYS.items())}
    svc = ServiceProcess(root / "data", workers=1, env=env).start()
    yield svc
    svc.stop()


@pytest.fixture(scope="module")
def clients(server: ServiceProcess) -> Iterator[dict[str, httpx.Client]]:
    out = {
        name: httpx.Client(
            base_url=server.url,
            headers={"Authorization": f"Bearer {key}"},
            timeout=120,
            trust_env=False,
        )
        for name, key in KEYS.items()
    }
    yield out
    for c in out.values():
        c.close()


@pytest.fixture(scope="module")
def jobs(clients: dict[str, httpx.Client], files: dict[str, Path]) -> dict[str, str]:
    """A succeeded job of alice and a job of bob (started from no map)."""
    data = files["seq.zip"].read_bytes()
    ids = {}
    for name in ("alice", "bob"):
        r = submit(clients[name], data)
        assert r.status_code == 202, r.text
        ids[name] = r.json()["id"]
    for name, job_id in ids.items():
        assert wait_state(clients[name], job_id, TERMINAL, 300)["state"] == "succeeded"
    return ids


def post(
    client: httpx.Client, zip_path: Path, options: dict | None = None, map_path: Path | None = None
) -> httpx.Response:
    files = {"file": (zip_path.name, zip_path.read_bytes(), "application/zip")}
    if map_path is not None:
        files["map"] = (map_path.name, map_path.read_bytes(), "application/octet-stream")
    form = {"options": json.dumps(options)} if options is not None else None
    return client.post("/v1/jobs", files=files, data=form)


def refused(r: httpx.Response, code: str, *fragments: str) -> str:
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == code, body
    for fragment in fragments:
        assert fragment in body["detail"], body
    assert "Traceback" not in body["detail"]
    return body["detail"]


def job_count(client: httpx.Client) -> int:
    return client.get("/v1/jobs").json()["total"]


BAD_UPLOADS = {
    "garbage": "not a vslam map file",
    "truncated": "corrupt map file",
    "foreign": "without the 'magic' entry",
    "newer": "map format version 3 is newer than this vslam reads",
    "v1": "a version-1 map has no keyframe descriptors, so it cannot be reused",
    "plain": "holds no SLAM map",
}


def test_uploaded_maps_that_cannot_start_a_job(
    clients: dict[str, httpx.Client], files: dict[str, Path], server: ServiceProcess
) -> None:
    alice = clients["alice"]
    before = job_count(alice)
    for name, fragment in BAD_UPLOADS.items():
        detail = refused(
            post(alice, files["seq.zip"], map_path=files[name]),
            "invalid_map",
            f"the uploaded map '{name}.npz': ",
            fragment,
        )
        assert str(server.data_dir) not in detail  # no server path
    assert job_count(alice) == before
    assert not list((server.data_dir / "uploads").iterdir())  # nothing left behind


def test_a_map_of_another_camera_is_refused(
    clients: dict[str, httpx.Client], files: dict[str, Path]
) -> None:
    refused(
        post(clients["alice"], files["other.zip"], map_path=files["good"]),
        "map_camera_mismatch",
        "the uploaded map 'map.npz': the map was made with another camera",
        "map camera fx=",
        "320x240",
        "this camera fx=",
        "256x192",
    )


def test_map_options_that_do_not_fit(
    clients: dict[str, httpx.Client], files: dict[str, Path], jobs: dict[str, str]
) -> None:
    alice, seq = clients["alice"], files["seq.zip"]
    refused(
        post(alice, seq, {"map_job_id": jobs["alice"]}, files["good"]),
        "bad_options",
        "either as the `map` file or as `map_job_id`, not both",
    )
    refused(post(alice, seq, {"localize_only": True}), "bad_options", "localize_only needs")
    refused(
        post(alice, seq, {"mode": "sfm"}, files["good"]),
        "bad_options",
        "a `map` file only applies to mode 'slam'",
    )
    refused(
        post(alice, seq, {"mode": "sfm", "map_job_id": jobs["alice"]}),
        "bad_options",
        "map_job_id only apply to mode 'slam'",
    )


def test_map_job_id_of_no_job_or_of_another_tenant(
    clients: dict[str, httpx.Client], files: dict[str, Path], jobs: dict[str, str]
) -> None:
    alice, seq = clients["alice"], files["seq.zip"]
    unknown = post(alice, seq, {"map_job_id": UNKNOWN_JOB})
    refused(unknown, "unknown_map_job", f"map_job_id: no job '{UNKNOWN_JOB}'")
    bobs = post(alice, seq, {"map_job_id": jobs["bob"]})
    detail = refused(bobs, "unknown_map_job", f"map_job_id: no job '{jobs['bob']}'")
    # the same answer as for a job that does not exist: bob's job does not leak
    assert detail == unknown.json()["detail"].replace(UNKNOWN_JOB, jobs["bob"])
    assert get_state(clients["bob"], jobs["bob"]) == "succeeded"


def get_state(client: httpx.Client, job_id: str) -> str:
    return client.get(f"/v1/jobs/{job_id}").json()["state"]


def test_map_job_id_whose_map_is_damaged(
    clients: dict[str, httpx.Client],
    files: dict[str, Path],
    jobs: dict[str, str],
    server: ServiceProcess,
) -> None:
    """The earlier job's map.npz damaged on the server's disk: 422 naming the job's map."""
    stored = server.data_dir / "jobs" / jobs["alice"] / "results" / MAP_FILENAME
    original = stored.read_bytes()
    try:
        stored.write_bytes(original[: len(original) // 3])
        detail = refused(
            post(clients["alice"], files["seq.zip"], {"map_job_id": jobs["alice"]}),
            "invalid_map",
            f"the map of job {jobs['alice']}: corrupt map file",
        )
        assert str(server.data_dir) not in detail
    finally:
        stored.write_bytes(original)


def test_jobs_start_from_an_uploaded_map_and_from_a_job(
    clients: dict[str, httpx.Client], files: dict[str, Path], jobs: dict[str, str]
) -> None:
    alice = clients["alice"]
    r = post(alice, files["seq.zip"], {"localize_only": True}, files["good"])
    assert r.status_code == 202, r.text
    job = wait_state(alice, r.json()["id"], TERMINAL, 300)
    assert job["state"] == "succeeded", job
    summary = alice.get(f"/v1/jobs/{job['id']}/summary").json()
    assert summary["start_map"]["path"] == "the uploaded map"
    assert summary["start_map"]["keyframes"] > 0 and summary["localize_only"] is True
    r = post(alice, files["seq.zip"], {"map_job_id": jobs["alice"]})
    assert r.status_code == 202, r.text
    job = wait_state(alice, r.json()["id"], TERMINAL, 300)
    assert job["state"] == "succeeded", job
    summary = alice.get(f"/v1/jobs/{job['id']}/summary").json()
    assert summary["start_map"]["path"] == f"the map of job {jobs['alice']}"
    assert summary["localize_only"] is False
