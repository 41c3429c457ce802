"""The OpenAPI document says what the server sends: schemathesis (property-based, seeded,
bounded) against a real `vslam serve` on 127.0.0.1, with the token, a succeeded job and a live
session to reach the result routes. It fails on any 5xx and on any response the document does
not describe (status, body, content type, `Allow` headers, ...)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from service_helpers import CALIBRATION, ServiceProcess, submit, wait_state, zip_folder

from vslam.synthetic.render import RenderConfig, write_sequence

TOKEN = "openapi-token-5d0b"
SEED = 20261216
MAX_EXAMPLES = 12
#: Uploads and calibrations are checked beyond what a JSON schema can say (the bytes must be
#: a zip of a sequence; the principal point must lie inside the image): a schema-valid request
#: may get these 4xx, each documented, for bad content.
UPLOAD_STATUSES = ["2xx", "400", "401", "404", "409", "413", "415", "422", "429"]
SESSION_STATUSES = ["2xx", "401", "404", "409", "422", "429"]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServiceProcess, str, str]]:
    """(server, id of a succeeded job, id of a live session)."""
    root = tmp_path_factory.mktemp("openapi")
    seq = write_sequence(RenderConfig(num_frames=12, turns=0.1).resized(320, 240), root / "seq")
    env = {"VSLAM_MAX_SESSIONS": "1", "VSLAM_LIVE_VIEWER": "false", "VSLAM_MAX_UPLOAD_MB": "20"}
    svc = ServiceProcess(root / "data", token=TOKEN, workers=1, env=env).start()
    try:
        with svc.client(trust_env=False) as client:
            r = submit(client, zip_folder(seq))
            assert r.status_code == 202, r.text
            job = wait_state(client, r.json()["id"], {"succeeded", "failed", "canceled"})
            assert job["state"] == "succeeded", job
            r = client.post("/v1/sessions", json={"calibration": CALIBRATION})
            assert r.status_code == 201, r.text
            yield svc, job["id"], r.json()["id"]
    finally:
        svc.stop()


def _config(job_id: str, session_id: str) -> str:
    """schemathesis.toml: the token, the ids to use (DELETE gets generated ids, so the job and
    the session stay for the other operations) and the statuses bad content may get."""
    return f"""
headers = {{ Authorization = "Bearer {TOKEN}" }}

[[operations]]
include-path-regex = "^/v1/jobs/\\\\{{job_id\\\\}}"
include-method-regex = "^(GET|POST)$"
parameters = {{ "path.job_id" = "{job_id}" }}

[[operations]]
include-path-regex = "^/v1/sessions/\\\\{{session_id\\\\}}"
include-method = "GET"
parameters = {{ "path.session_id" = "{session_id}" }}

[[operations]]
include-path = "/v1/jobs"
include-method = "POST"
checks.positive_data_acceptance.expected-statuses = {UPLOAD_STATUSES!r}

[[operations]]
include-path = "/v1/sessions"
include-method = "POST"
checks.positive_data_acceptance.expected-statuses = {SESSION_STATUSES!r}
""".replace("'", '"')


@pytest.mark.slow
def test_the_openapi_document_matches_the_server(
    live: tuple[ServiceProcess, str, str], tmp_path: Path
) -> None:
    svc, job_id, session_id = live
    config = tmp_path / "schemathesis.toml"
    config.write_text(_config(job_id, session_id))
    cmd = [
        sys.executable,
        "-m",
        "schemathesis.cli",
        "--no-color",
        "--config-file",
        str(config),
        "run",
        f"{svc.url}/openapi.json?token={TOKEN}",
        "--checks",
        "all",
        "--phases",
        "examples,coverage,fuzzing",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--request-timeout",
        "30",
        "--warnings",
        "off",
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-20000:] + run.stderr[-3000:]
