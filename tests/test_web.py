"""The jobs page at `/` in a real headless Chromium against a real `vslam serve`: the key is
asked for, an upload becomes a job whose state and progress bar follow it to the end, its
viewer opens and its results download; a running job is cancelled and deleted. And `/docs`
authorises through Swagger's Authorize button: the page and the OpenAPI document need no key,
the document declares the bearer scheme, the operations still want it."""

from __future__ import annotations

import base64
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from service_helpers import RENDER, ServiceProcess, ping_pong_sequence, zip_folder
from viewer_helpers import (  # noqa: F401 (fixture)
    DevTools,
    chromium_fixture,
    start_browser,
    stop_browser,
)

from vslam.synthetic.render import write_sequence

TOKEN = "web-page-token-31aa"
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


@pytest.fixture(scope="module")
def zips(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 12-frame sequence and a long one (120 frames back and forth), zipped on disk."""
    root = tmp_path_factory.mktemp("web")
    short = write_sequence(RENDER.with_(num_frames=12), root / "short")
    long = ping_pong_sequence(short, root / "long", 120)
    out = {}
    for name, folder in (("short", short), ("long", long)):
        out[name] = root / f"{name}.zip"
        out[name].write_bytes(zip_folder(folder))
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    root = tmp_path_factory.mktemp("web-server")
    svc = ServiceProcess(root / "data", token=TOKEN, workers=1).start()
    try:
        yield svc
    finally:
        svc.stop()


@pytest.fixture(scope="module")
def page(chromium: str, server: ServiceProcess, tmp_path_factory: pytest.TempPathFactory):
    proc, devtools = start_browser(chromium, tmp_path_factory.mktemp("chromium"))
    try:
        devtools.call("Page.enable")
        devtools.call("Page.navigate", url=server.url + "/")
        until(devtools, "document.readyState === 'complete' && !!document.getElementById('jobs')")
        yield devtools
    finally:
        stop_browser(proc, devtools)


def until(devtools: DevTools, expression: str, timeout: float = 60.0) -> object:
    """Poll a JavaScript expression until it is truthy; its value."""
    deadline = time.monotonic() + timeout
    while True:
        value = devtools.evaluate(expression)
        if value or time.monotonic() > deadline:
            assert value, f"{expression!r} never held; page says: " + str(
                devtools.evaluate("document.getElementById('message').textContent")
            )
            return value
        time.sleep(0.2)


def row(job_name: str) -> str:
    """JavaScript: the job table's row of the job uploaded as `job_name`."""
    return (
        "[...document.querySelectorAll('#jobs tr')]"
        f".find(r => r.cells[0].textContent === {job_name!r})"
    )


def upload(devtools: DevTools, path: Path) -> None:
    """Choose `path` in the file input (as a person would in the file dialog) and submit."""
    document = devtools.call("DOM.getDocument")
    node = devtools.call("DOM.querySelector", nodeId=document["root"]["nodeId"], selector="#file")
    devtools.call("DOM.setFileInputFiles", files=[str(path)], nodeId=node["nodeId"])
    devtools.evaluate("document.getElementById('submit').click()")
    message = "document.getElementById('message').textContent"
    until(devtools, f"{message}.includes('queued {path.name}')")


def click(devtools: DevTools, job_name: str, action: str) -> None:
    devtools.evaluate(f"{row(job_name)}.querySelector('button[data-action={action}]').click()")


def test_the_jobs_page(page: DevTools, server: ServiceProcess, zips: dict[str, Path]) -> None:
    # no key yet: the page says what it needs
    until(page, "document.getElementById('message').textContent.includes('valid API key')")
    assert "server" in page.evaluate("document.getElementById('server').textContent")
    page.evaluate(
        f"document.getElementById('key').value = {TOKEN!r};"
        "document.getElementById('use-key').click()"
    )
    until(page, "document.getElementById('message').textContent === ''")

    # an upload becomes a job that runs to the end, its bar full
    upload(page, zips["short"])
    until(page, f"{row('short.zip')}?.dataset.state === 'succeeded'")
    assert page.evaluate(f"{row('short.zip')}.querySelector('progress').value") == 1
    assert page.evaluate(f"{row('short.zip')}.cells[1].textContent") == "slam"

    # its results download, and its viewer opens
    click(page, "short.zip", "download")
    until(page, "document.getElementById('message').textContent.includes('bytes')")
    click(page, "short.zip", "viewer")
    href = until(page, f"{row('short.zip')}.querySelector('a.viewer')?.href")
    assert str(href).startswith("http://127.0.0.1:")
    assert httpx.get(str(href), timeout=30, trust_env=False).status_code == 200

    # a long job is cancelled while it runs, then deleted
    upload(page, zips["long"])
    until(page, f"{row('long.zip')}?.dataset.state === 'running'")
    shot = page.call("Page.captureScreenshot", format="png")["data"]
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "jobs_page.png").write_bytes(base64.b64decode(shot))
    click(page, "long.zip", "cancel")
    until(page, f"{row('long.zip')}?.dataset.state === 'canceled'")
    page.evaluate("window.confirm = () => true")
    click(page, "long.zip", "delete")
    until(page, f"!{row('long.zip')}")
    with server.client(trust_env=False) as api:
        names = [j["name"] for j in api.get("/v1/jobs").json()["items"]]
    assert names == ["short.zip"]


def test_docs_authorise_through_swaggers_button(server: ServiceProcess) -> None:
    with httpx.Client(base_url=server.url, trust_env=False, timeout=30) as anon:
        docs = anon.get("/docs")
        assert docs.status_code == 200 and "swagger" in docs.text.lower()
        assert '"persistAuthorization": true' in docs.text
        assert "token=" not in docs.text  # the key is never put in a URL
        spec = anon.get("/openapi.json").json()
        assert spec["components"]["securitySchemes"]["apiKey"] == {
            "type": "http",
            "scheme": "bearer",
            "description": spec["components"]["securitySchemes"]["apiKey"]["description"],
        }
        assert spec["paths"]["/v1/jobs"]["get"]["security"] == [{"apiKey": []}]
        assert anon.get("/v1/jobs").status_code == 401  # the operations still want the key
        assert anon.get("/").status_code == 200
