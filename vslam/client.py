"""A Python client for the vslam service (`vslam serve`): batch jobs and live sessions.

    from vslam.client import VslamClient

    with VslamClient("http://127.0.0.1:8000", token="...") as client:
        job = client.submit("sequences/kitti_seqA", options={"preset": "kitti"})
        job = client.wait(job.id, on_event=lambda e: print(e["type"]))   # follows the events
        client.download(job.id, "out/kitti_seqA")                          # results.zip, unpacked

        with client.session(calibration) as live:                          # frames you have
            for reply in live.run(frames):                                 # StereoFrame or arrays
                print(reply["type"], reply.get("status"))
            tum = live.trajectory()

Every method raises `ServiceError` (HTTP status, the server's `code` and `detail`) when the
server refuses; nothing is retried behind the caller's back. Uploads are a folder (zipped on
the fly into a temporary file) or a `.zip`; the server checks every image before it queues
the job. The HTTP side uses httpx, the WebSocket side the `websockets` package.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import httpx
import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from vslam.frames import StereoFrame

#: Job states after which nothing changes.
TERMINAL_STATES: frozenset[str] = frozenset({"succeeded", "failed", "canceled"})
TrajectoryFormat = Literal["tum", "kitti", "euroc"]
#: One reply of a live session's stream per frame is one of these; events come before it.
FRAME_REPLIES: frozenset[str] = frozenset({"pose", "dropped", "error"})


class ServiceError(RuntimeError):
    """The server refused a request.

    Attributes:
        status: the HTTP status (or the refused WebSocket handshake's).
        code: the server's machine-readable reason (`not_found`, `queue_full`, ...).
        detail: what is wrong, in the server's words.
    """

    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(f"HTTP {status} {code}: {detail}")
        self.status, self.code, self.detail = status, code, detail


@dataclass(frozen=True)
class Job:
    """A job's record as the server sent it (`GET /v1/jobs/{id}`), with its main fields typed.

    Attributes:
        id: 32 hex digits.
        state: queued, running, succeeded, failed or canceled.
        mode: "slam" (stereo sequence) or "sfm" (monocular image set).
        fraction: progress, 0..1.
        frames_done, frames_total: SLAM: frames processed of the sequence's; SfM: images
            registered (when it ends) of those uploaded.
        results: "complete" (succeeded), "partial" (a failed SfM job's model is kept) or None.
        error: why the job failed, or None.
        record: the whole JSON record (counts, timing, links, options ...).
    """

    id: str
    state: str
    mode: str
    fraction: float
    frames_done: int
    frames_total: int
    results: str | None
    error: str | None
    record: dict[str, Any]

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> Job:
        progress = record.get("progress") or {}
        return cls(
            id=str(record["id"]),
            state=str(record["state"]),
            mode=str(record.get("mode", "slam")),
            fraction=float(progress.get("fraction") or 0.0),
            frames_done=int(progress.get("frames_done") or 0),
            frames_total=int(progress.get("frames_total") or 0),
            results=record.get("results"),
            error=record.get("error"),
            record=dict(record),
        )

    @property
    def done(self) -> bool:
        """The job has ended (succeeded, failed or canceled)."""
        return self.state in TERMINAL_STATES


def _raise_for(response: httpx.Response) -> httpx.Response:
    """`response`, or ServiceError with the server's code and detail for a 4xx/5xx."""
    if response.status_code < 400:
        return response
    try:
        body = response.json()
        code, detail = str(body.get("code", "error")), str(body.get("detail", body))
    except (ValueError, AttributeError):
        code, detail = "error", response.text[:500]
    raise ServiceError(response.status_code, code, detail)


def zip_folder(folder: Path, dest: Path) -> Path:
    """Zip every file under `folder` into `dest` (names relative to `folder`; images stored,
    not recompressed). Hidden files and folders are left out."""
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_STORED) as archive:
        for path in sorted(folder.rglob("*")):
            rel = path.relative_to(folder)
            if path.is_file() and not any(part.startswith(".") for part in rel.parts):
                archive.write(path, rel.as_posix())
    return dest


def encode_frame(timestamp: float, left: bytes, right: bytes, frame: int | None = None) -> bytes:
    """The binary stream message of one stereo pair: a 4-byte big-endian header length, the
    JSON header `{"timestamp", "left", "right"[, "frame"]}`, then the two encoded images."""
    header: dict[str, Any] = {"timestamp": timestamp, "left": len(left), "right": len(right)}
    if frame is not None:
        header["frame"] = frame
    raw = json.dumps(header).encode()
    return len(raw).to_bytes(4, "big") + raw + left + right


def encode_image(image: np.ndarray | bytes) -> bytes:
    """PNG bytes of a (H, W) uint8 grey image (bytes are taken as an encoded PNG or JPEG)."""
    if isinstance(image, bytes | bytearray):
        return bytes(image)
    import cv2

    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim not in (2, 3):
        raise ValueError(f"images must be (H, W) uint8 arrays, got {array.dtype} {array.shape}")
    ok, png = cv2.imencode(".png", array)
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return png.tobytes()


class VslamClient:
    """A connection to one vslam service.

    Args:
        url: the service's base URL, e.g. "http://127.0.0.1:8000".
        token: an API key (`vslam keys add`, or the server's VSLAM_API_TOKEN); None for a
            server without keys.
        timeout: seconds for each HTTP request (uploads and downloads included).
    """

    def __init__(
        self, url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 120.0
    ) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.timeout = timeout
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(
            base_url=self.url, headers=headers, timeout=timeout, trust_env=False
        )

    # ------------------------------------------------------------------ plumbing
    def __enter__(self) -> VslamClient:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the HTTP connection pool."""
        self._http.close()

    @property
    def ws_url(self) -> str:
        """The base URL for WebSockets (ws:// or wss://)."""
        return "ws" + self.url[len("http") :] if self.url.startswith("http") else self.url

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        return _raise_for(self._http.request(method, path, **kwargs))

    def _websocket(self, path: str) -> ClientConnection:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        try:
            return connect(
                self.ws_url + path,
                additional_headers=headers,
                open_timeout=self.timeout,
                max_size=None,
            )
        except InvalidStatus as exc:  # a refused handshake carries the JSON error body
            response = exc.response
            try:
                body = json.loads(response.body or b"{}")
            except ValueError:
                body = {}
            raise ServiceError(
                response.status_code, body.get("code", "error"), body.get("detail", str(exc))
            ) from None

    # ------------------------------------------------------------------ service
    def health(self) -> dict[str, Any]:
        """`GET /healthz`: status ("ok", "degraded", "failing"), version, workers alive."""
        return self._request("GET", "/healthz").json()

    # ------------------------------------------------------------------ jobs
    def submit(
        self,
        path: str | Path,
        options: Mapping[str, Any] | None = None,
        *,
        start_map: str | Path | None = None,
    ) -> Job:
        """Upload a sequence (or, with `options={"mode": "sfm"}`, a set of photos) and queue it.

        Args:
            path: a folder (zipped into a temporary file first) or a `.zip` file.
            options: the job's options (`preset`, `max_frames`, `mode`, `matching`, ...; see
                the service API page).
            start_map: a `map.npz` of an earlier run to start from (SLAM jobs).
        Returns:
            the queued job (state "queued").
        Raises:
            FileNotFoundError: `path` does not exist.
            ServiceError: 4xx for a bad upload or options (the detail names the file), 429
                when the queue is full.
        """
        source = Path(path)
        if not source.exists():
            raise FileNotFoundError(f"{source}: no such folder or zip file")
        with tempfile.TemporaryDirectory(prefix="vslam-upload-") as tmp:
            archive = (
                zip_folder(source, Path(tmp) / f"{source.resolve().name}.zip")
                if source.is_dir()
                else source
            )
            with archive.open("rb") as fh:
                files: dict[str, Any] = {"file": (archive.name, fh, "application/zip")}
                if start_map is not None:
                    files["map"] = ("map.npz", Path(start_map).read_bytes(), "application/zip")
                data = {"options": json.dumps(dict(options or {}))}
                response = self._request("POST", "/v1/jobs", files=files, data=data)
        return Job.from_record(response.json())

    def job(self, job_id: str) -> Job:
        """`GET /v1/jobs/{id}`: the job's current record."""
        return Job.from_record(self._request("GET", f"/v1/jobs/{job_id}").json())

    def jobs(self, state: str | None = None, mode: str | None = None) -> list[Job]:
        """Every job the key may see (newest first), optionally only one state or mode."""
        params: dict[str, Any] = {"limit": 500, "offset": 0}
        if state is not None:
            params["state"] = state
        if mode is not None:
            params["mode"] = mode
        found: list[Job] = []
        while True:
            page = self._request("GET", "/v1/jobs", params=params).json()
            found.extend(Job.from_record(item) for item in page["items"])
            if page.get("next_offset") is None:
                return found
            params["offset"] = page["next_offset"]

    def cancel(self, job_id: str) -> Job:
        """Cancel a queued job (at once) or a running one (it stops after the current frame;
        `wait` for its end). Raises ServiceError 409 when it has ended already."""
        return Job.from_record(self._request("POST", f"/v1/jobs/{job_id}/cancel").json())

    def delete(self, job_id: str) -> None:
        """Stop the job if it runs and remove it with its files."""
        self._request("DELETE", f"/v1/jobs/{job_id}")

    def events(self, job_id: str) -> Iterator[dict[str, Any]]:
        """The job's events as they come (`WS /v1/jobs/{id}/events`): first a `state` event
        with the current record, then `progress`, `pose`, `keyframe`, `map`, ... and a final
        `state`; the iterator ends when the server closes the stream after the job's end."""
        with self._websocket(f"/v1/jobs/{job_id}/events") as ws:
            while True:
                try:
                    message = ws.recv()
                except ConnectionClosed:
                    return
                yield json.loads(message)

    def wait(
        self,
        job_id: str,
        *,
        timeout: float | None = None,
        on_event: Callable[[dict[str, Any]], None] | None = None,
    ) -> Job:
        """Follow the job's events until it ends; its final record.

        Args:
            timeout: seconds to wait at most (None: as long as it runs).
            on_event: called with every event (e.g. to show progress).
        Raises:
            TimeoutError: the job had not ended after `timeout` seconds (it goes on running).
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            for event in self.events(job_id):
                if on_event is not None:
                    on_event(event)
                if event.get("type") == "state" and event["job"]["state"] in TERMINAL_STATES:
                    return Job.from_record(event["job"])
                if deadline is not None and time.monotonic() > deadline:
                    break
            job = self.job(job_id)  # the stream closed early (a restart): look, then follow
            if job.done:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} is still {job.state} after {timeout} s")
            time.sleep(0.5)

    def download(self, job_id: str, dest: str | Path, *, extract: bool = True) -> Path:
        """The job's results (`results.zip`: everything `vslam run` or `vslam sfm` writes).

        Args:
            dest: with `extract`, the folder to unpack into (created); else the zip's path.
        Returns:
            `dest`.
        Raises:
            ServiceError: 409 while the job has no results (queued, running, failed SLAM).
        """
        target = Path(dest)
        with tempfile.TemporaryDirectory(prefix="vslam-download-") as tmp:
            archive = Path(tmp) / "results.zip"
            with self._http.stream("GET", f"/v1/jobs/{job_id}/results.zip") as response:
                if response.status_code >= 400:
                    response.read()
                    _raise_for(response)
                with archive.open("wb") as fh:
                    for chunk in response.iter_bytes():
                        fh.write(chunk)
            if not extract:
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(archive, target)
                return target
            target.mkdir(parents=True, exist_ok=True)
            with zipfile.ZipFile(archive) as zf:
                for member in zf.namelist():  # the server's own names; refuse escapes anyway
                    if Path(member).is_absolute() or ".." in Path(member).parts:
                        raise ServiceError(200, "unsafe_zip", f"results.zip member {member!r}")
                zf.extractall(target)
        return target

    def summary(self, job_id: str) -> dict[str, Any]:
        """The job's summary.json."""
        return self._request("GET", f"/v1/jobs/{job_id}/summary").json()

    def trajectory(
        self, job_id: str, fmt: TrajectoryFormat = "tum", *, keyframes: bool = False
    ) -> str:
        """The job's trajectory as text (TUM, KITTI or EuRoC CSV); `keyframes`: those only."""
        params = {"format": fmt, **({"keyframes": "true"} if keyframes else {})}
        return self._request("GET", f"/v1/jobs/{job_id}/trajectory", params=params).text

    # ------------------------------------------------------------------ live sessions
    def session(
        self,
        calibration: Mapping[str, float],
        *,
        preset: str | None = None,
        **options: Any,
    ) -> LiveSession:
        """Start a live session (`POST /v1/sessions`) and open its frame stream.

        Args:
            calibration: the rectified stereo rig, `{fx, fy, cx, cy, baseline, width, height}`
                (pixels and metres); a `vslam.geometry.StereoCamera` goes through
                `calibration_of`.
            preset: the pipeline preset (kitti, euroc, synthetic, ...).
            options: `backend`, `sync_backend`, `keyframes` as in the service API.
        Returns:
            the session, streaming; close it (or use `with`) to end it on the server.
        """
        body: dict[str, Any] = {"calibration": dict(calibration), **options}
        if preset is not None:
            body["preset"] = preset
        record = self._request("POST", "/v1/sessions", json=body).json()
        return LiveSession(self, record)


def calibration_of(camera: Any) -> dict[str, float]:
    """The session calibration of a `vslam.geometry.StereoCamera` (e.g. `sequence.camera`)."""
    left = camera.left
    return {
        "fx": float(left.fx),
        "fy": float(left.fy),
        "cx": float(left.cx),
        "cy": float(left.cy),
        "baseline": float(camera.baseline),
        "width": int(camera.width),
        "height": int(camera.height),
    }


class LiveSession:
    """A live session's frame stream: send stereo pairs, read poses and map events.

    Attributes:
        id: the session's id.
        hello: the stream's first message (image size, queue size, framing).
    """

    def __init__(self, client: VslamClient, record: Mapping[str, Any]) -> None:
        self.client = client
        self.id = str(record["id"])
        self._ws: ClientConnection | None = None
        try:
            self._ws = client._websocket(f"/v1/sessions/{self.id}/stream")
            self.hello: dict[str, Any] = json.loads(self._ws.recv())
        except BaseException:
            self.close()
            raise
        self._sent = 0

    def __enter__(self) -> LiveSession:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def send(
        self,
        left: np.ndarray | bytes,
        right: np.ndarray | bytes,
        timestamp: float,
        frame: int | None = None,
    ) -> list[dict[str, Any]]:
        """Send one rectified stereo pair and read until its reply.

        Args:
            left, right: (H, W) uint8 grey images, or PNG/JPEG bytes.
            timestamp: seconds, strictly increasing.
            frame: an id echoed in the reply (default: a running count).
        Returns:
            the messages the server sent for it: map events (`keyframe`, `map`, `lost`,
            `loop_closed`, ...) and last the frame's `pose`, `dropped` or `error` reply.
        """
        ws = self._stream()
        frame = self._sent if frame is None else frame
        ws.send(encode_frame(float(timestamp), encode_image(left), encode_image(right), frame))
        self._sent += 1
        replies: list[dict[str, Any]] = []
        while True:
            message = json.loads(ws.recv())
            replies.append(message)
            if message.get("type") in FRAME_REPLIES:
                return replies

    def run(
        self, frames: Iterable[StereoFrame | tuple[np.ndarray, np.ndarray, float]]
    ) -> Iterator[dict[str, Any]]:
        """Send every frame in turn (a `StereoSequence`, `StereoFrame`s or (left, right,
        timestamp) tuples) and yield every message the server sends for each."""
        for item in frames:
            if isinstance(item, StereoFrame):
                replies = self.send(item.left, item.right, item.timestamp, item.index)
            else:
                left, right, timestamp = item
                replies = self.send(left, right, timestamp)
            yield from replies

    def info(self) -> dict[str, Any]:
        """`GET /v1/sessions/{id}`: state and counters (received, processed, dropped, ...)."""
        return self.client._request("GET", f"/v1/sessions/{self.id}").json()

    def trajectory(self, fmt: TrajectoryFormat = "tum") -> str:
        """The trajectory so far, as text."""
        return self.client._request(
            "GET", f"/v1/sessions/{self.id}/trajectory", params={"format": fmt}
        ).text

    def map_ply(self) -> bytes:
        """The map so far, as binary PLY bytes."""
        return self.client._request("GET", f"/v1/sessions/{self.id}/map.ply").content

    def close(self) -> None:
        """Close the stream and end the session on the server (idempotent)."""
        if self._ws is not None:
            self._ws.close()
            self._ws = None
        try:
            self.client._request("DELETE", f"/v1/sessions/{self.id}")
        except ServiceError as exc:
            if exc.status != 404:  # ended already
                raise

    def _stream(self) -> ClientConnection:
        if self._ws is None:
            raise RuntimeError(f"session {self.id} is closed")
        return self._ws
