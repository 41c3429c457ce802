"""Helpers of the viewer tests: the latest keyframe poses of an event stream, and a real
headless Chromium found on PATH (`make system-deps` installs Debian's `chromium`), driven over
the DevTools protocol (no browser automation library)."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from vslam.pipeline import Event, KeyframeAdded, MapUpdated

REQUIRE = os.environ.get("VSLAM_REQUIRE_DATA") == "1"
BROWSER_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    "--window-size=1280,800",
)


def latest_keyframe_poses(events: list[Event]) -> dict[int, np.ndarray]:
    """{keyframe index: latest pose} from an event stream, as the pipeline reported them."""
    poses: dict[int, np.ndarray] = {}
    for ev in events:
        if isinstance(ev, KeyframeAdded):
            poses[ev.index] = ev.world_from_cam
        elif isinstance(ev, MapUpdated):
            poses.update(ev.keyframe_poses)
    return poses


@contextmanager
def fed_viewer(seq_dir: Path, events: list[Event], config: Any = None) -> Iterator[Any]:
    """A `SlamViewer` (no publisher thread; port 0 unless `config` says otherwise) with the
    camera of the sequence in `seq_dir`, fed `events` and synced; closed on exit."""
    from vslam.io import open_sequence
    from vslam.viewer import SlamViewer, ViewerConfig

    seq = open_sequence(seq_dir)
    with SlamViewer(config or ViewerConfig(port=0), camera=seq.camera, start=False) as viewer:
        for ev in events:
            viewer.on_event(ev)
        viewer.sync()
        yield viewer


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.fixture(scope="session", name="chromium")
def chromium_fixture() -> str:
    """Path of the chromium binary; `make system-deps` installs it (Debian's `chromium`)."""
    path = find_chromium()
    if path is None:
        message = "chromium is not installed (run `make system-deps`)"
        if REQUIRE:
            pytest.fail(f"{message} and VSLAM_REQUIRE_DATA=1")
        pytest.skip(message)
    return path


class DevTools:
    """Minimal Chrome DevTools protocol client over one page's websocket."""

    def __init__(self, ws_url: str) -> None:
        from websockets.sync.client import connect

        self._ws = connect(ws_url, max_size=64 * 1024 * 1024, open_timeout=10)
        self._id = 0

    def call(self, method: str, timeout: float = 20.0, **params: Any) -> dict[str, Any]:
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            message = json.loads(self._ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if message.get("id") == self._id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})

    def evaluate(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def screenshot(self, timeout: float = 20.0) -> tuple[bytes, np.ndarray]:
        """(PNG bytes, (800, 1280, 3) BGR image) of the page, within `timeout` seconds."""
        shot = self.call("Page.captureScreenshot", timeout=timeout, format="png")
        png = base64.b64decode(shot["data"])
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None
        return png, image

    def close(self) -> None:
        self._ws.close()


def start_browser(chromium: str, user_data: Path) -> tuple[subprocess.Popen[bytes], DevTools]:
    """A headless chromium with its own profile in `user_data`, and a client of its page."""
    proc = subprocess.Popen(
        [
            chromium,
            *BROWSER_FLAGS,
            f"--user-data-dir={user_data}",
            "--remote-debugging-port=0",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    port_file = user_data / "DevToolsActivePort"
    deadline = time.monotonic() + 30
    while not (port_file.is_file() and port_file.read_text().strip()):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"chromium did not start (exit code {proc.poll()})")
        time.sleep(0.1)
    port = int(port_file.read_text().split()[0])
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as response:
        pages = [t for t in json.loads(response.read()) if t.get("type") == "page"]
    return proc, DevTools(pages[0]["webSocketDebuggerUrl"])


def stop_browser(proc: subprocess.Popen[bytes], devtools: DevTools) -> None:
    devtools.close()
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


@contextmanager
def viewer_page(chromium: str, viewer: Any, user_data: Path) -> Iterator[DevTools]:
    """A browser showing `viewer` (a SlamViewer): yields once viser counts the browser as a
    client and its page has the WebGL canvas and the panel."""
    user_data.mkdir(parents=True, exist_ok=True)
    proc, devtools = start_browser(chromium, user_data)
    try:
        devtools.call("Page.enable")
        devtools.call(
            "Emulation.setDeviceMetricsOverride",
            width=1280,
            height=800,
            deviceScaleFactor=1,
            mobile=False,
        )
        devtools.call("Page.navigate", url=viewer.url)
        deadline = time.monotonic() + 30
        while viewer.num_clients == 0 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert viewer.num_clients >= 1, "the viewer saw no browser connection"
        ready = (
            "!!document.querySelector('canvas') && document.body.innerText.includes('Keyframes')"
        )
        while not devtools.evaluate(ready) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert devtools.evaluate(ready), devtools.evaluate("document.body.innerText")
        yield devtools
    finally:
        stop_browser(proc, devtools)


def color_pixels(image: np.ndarray, rgb: tuple[int, int, int], tol: int = 90) -> int:
    """Pixels of a BGR `image` within `tol` (sum of absolute differences) of colour `rgb`."""
    diff = np.abs(image[:, :, ::-1].astype(np.int32) - np.array(rgb)).sum(axis=2)
    return int((diff < tol).sum())


#: How long one screenshot may take: the software renderer is slow on a busy machine.
SHOT_TIMEOUT_S = 90.0


def settled_screenshot(devtools: DevTools, timeout: float = 60.0) -> tuple[bytes, np.ndarray]:
    """(PNG bytes, BGR image) once the page stopped changing (two screenshots in a row alike):
    the software renderer has drawn the whole scene. Polls, never sleeps a fixed time."""
    deadline = time.monotonic() + timeout
    _, previous = devtools.screenshot(SHOT_TIMEOUT_S)
    while True:
        time.sleep(0.5)
        png, image = devtools.screenshot(SHOT_TIMEOUT_S)
        if np.array_equal(image, previous) or time.monotonic() > deadline:
            return png, image
        previous = image


def screenshot_until(
    devtools: DevTools, done: Callable[[np.ndarray], bool], timeout: float = 60.0
) -> tuple[bytes, np.ndarray]:
    """(PNG bytes, BGR image) of the first screenshot for which `done(image)` holds, or the
    last one taken when `timeout` seconds pass first (the caller's assertions then say why)."""
    deadline = time.monotonic() + timeout
    while True:
        png, image = devtools.screenshot(SHOT_TIMEOUT_S)
        if done(image) or time.monotonic() > deadline:
            return png, image
        time.sleep(0.25)
