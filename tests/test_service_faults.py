"""Tests of the service under faults and careless or hostile clients (issue 17): what reaches
the log, the queue limit under concurrent uploads, restarts and what is kept or removed, and
the errors a session stream answers. Each runs a real `vslam serve` on 127.0.0.1."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest
from service_helpers import ServiceProcess, ws_connect
from websockets.exceptions import InvalidStatus

TOKEN = "faults-token-91c2e"
#: A plausible rectified stereo calibration (pixels and metres) for sessions.
CALIBRATION = {
    "fx": 300.0,
    "fy": 300.0,
    "cx": 160.0,
    "cy": 120.0,
    "baseline": 0.1,
    "width": 320,
    "height": 240,
}


# ----------------------------------------------------------------------------- the log
def test_the_api_token_never_reaches_the_log(tmp_path: Path) -> None:
    """A token given as `?token=` (WebSocket handshakes, accepted or refused, and plain HTTP)
    is masked in every line the server and its workers log."""
    svc = ServiceProcess(tmp_path / "data", token=TOKEN, workers=1, log_level="info").start()
    try:
        with svc.client(trust_env=False) as client:
            r = client.post("/v1/sessions", json={"calibration": CALIBRATION})
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
        with ws_connect(f"{svc.ws_url}/v1/sessions/{sid}/stream?token={TOKEN}") as ws:
            assert json.loads(ws.recv(timeout=60))["type"] == "hello"
        with pytest.raises(InvalidStatus) as refused:
            ws_connect(f"{svc.ws_url}/v1/jobs/{'0' * 32}/events?token={TOKEN}")
        assert refused.value.response.status_code == 404
        with pytest.raises(InvalidStatus) as refused:
            ws_connect(f"{svc.ws_url}/v1/sessions/{sid}/stream?a=1&token=x{TOKEN}&b=2")
        assert refused.value.response.status_code == 401
        r = httpx.get(f"{svc.url}/v1/jobs?token={TOKEN}", trust_env=False, timeout=30)
        assert r.status_code == 200
    finally:
        svc.stop()
    text = svc.log_path.read_text(errors="replace")
    assert "WebSocket" in text and "token=***" in text, text[-3000:]
    assert TOKEN not in text, [line for line in text.splitlines() if TOKEN in line]
