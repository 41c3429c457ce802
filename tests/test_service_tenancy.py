"""Tenancy of the service: several API keys, each seeing only its own jobs and sessions.

A real `vslam serve` on 127.0.0.1 with a keys file made by `vslam keys add` (tenants alice and
bob, an admin ops), a `VSLAM_API_KEYS` entry (carol) and the legacy `VSLAM_API_TOKEN` (an
admin key of tenant `admin`). Its data folder starts with a schema-2 job store (jobs had no
owner then), so the server migrates it on start. Every route that names a job or a session is
tried with another tenant's key (404, the same answer as for a job that does not exist),
WebSockets included; listings are filtered; admin keys see everything; a wrong key is 401.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import yaml
from service_helpers import (
    ServiceProcess,
    get_job,
    ping_pong_sequence,
    submit,
    submit_long,
    wait_for,
    wait_running,
    wait_state,
    ws_connect,
    ws_messages,
    zip_folder,
)
from typer.testing import CliRunner
from websockets.exceptions import InvalidStatus

from server.db import TERMINAL
from server.keys import ApiKeyError, Keyring, hash_key, load_keyring, parse_env, parse_lines
from server.settings import Settings
from vslam.cli import app
from vslam.synthetic.render import RenderConfig, write_sequence

RENDER = RenderConfig(num_frames=30, turns=0.25, seed=3).resized(320, 240)
LEGACY_TOKEN = "legacy-shared-token-5c1e"
CAROL_KEY = "carol-env-key-0b7d"
OLD_JOB = "00000000000000000000000000000001"
UNKNOWN_JOB = "0123456789abcdef0123456789abcdef"
UNKNOWN_SESSION = "fedcba9876543210fedcba9876543210"

runner = CliRunner()

#: The schema-2 `jobs` table (before jobs had an owner), as an older server created it.
SCHEMA_2 = """
CREATE TABLE jobs (
    id TEXT PRIMARY KEY, state TEXT NOT NULL, created_at REAL NOT NULL, updated_at REAL NOT NULL,
    started_at REAL, finished_at REAL, name TEXT, layout TEXT, preset TEXT,
    options TEXT NOT NULL DEFAULT '{}', sequence_path TEXT, input_bytes INTEGER,
    input_files INTEGER, ignored_files INTEGER, frames_total INTEGER NOT NULL DEFAULT 0,
    frames_done INTEGER NOT NULL DEFAULT 0, fps REAL, keyframes INTEGER, landmarks INTEGER,
    lost_frames INTEGER, error TEXT, cancel_requested INTEGER NOT NULL DEFAULT 0,
    attempt INTEGER NOT NULL DEFAULT 0, summary TEXT, mode TEXT NOT NULL DEFAULT 'slam',
    fraction REAL, stage TEXT, partial_results INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX jobs_by_state ON jobs (state, created_at);
CREATE INDEX jobs_by_created ON jobs (created_at);
PRAGMA user_version = 2;
"""


def write_schema_2_store(path: Path) -> None:
    """A schema-2 job store holding one failed job, OLD_JOB."""
    path.parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(path)
    conn.executescript(SCHEMA_2)
    now = time.time()
    conn.execute(
        "INSERT INTO jobs (id, state, created_at, updated_at, finished_at, name, error) "
        "VALUES (?, 'failed', ?, ?, ?, 'old.zip', 'from before tenancy')",
        (OLD_JOB, now - 60, now - 60, now - 50),
    )
    conn.commit()
    conn.close()


def keys_cli(*args: str | Path):
    return runner.invoke(app, ["keys", *(str(a) for a in args)], catch_exceptions=False)


def add_key(keys_file: Path, name: str, *extra: str) -> str:
    """`vslam keys add NAME --file KEYS_FILE [extra]`: the key it prints on stdout."""
    result = keys_cli("add", name, "--file", keys_file, *extra)
    assert result.exit_code == 0, result.output
    key = result.stdout.strip()
    assert key.startswith("vsk_") and len(key) > 40, result.stdout
    assert key not in keys_file.read_text()  # only the hash is stored
    return key


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """30 rendered frames (a short job) and, in `long/`, 240 of them back and forth (a job of
    a few seconds); `seq.zip` and `long.zip` are their zips."""
    root = tmp_path_factory.mktemp("tenancy")
    seq = write_sequence(RENDER, root / "seq")
    (root / "seq.zip").write_bytes(zip_folder(seq))
    (root / "long.zip").write_bytes(zip_folder(ping_pong_sequence(seq, root / "long", 240)))
    return seq


@pytest.fixture(scope="module")
def seq_zip(seq_dir: Path) -> bytes:
    return (seq_dir.parent / "seq.zip").read_bytes()


@pytest.fixture(scope="module")
def long_zip(seq_dir: Path) -> bytes:
    return (seq_dir.parent / "long.zip").read_bytes()


class Tenants:
    """The server and one key per tenant: alice, bob (users), ops (admin, keys file), carol
    (user, VSLAM_API_KEYS) and the legacy token (admin, tenant `admin`)."""

    def __init__(self, svc: ServiceProcess, keys: dict[str, str], keys_file: Path) -> None:
        self.svc, self.keys, self.keys_file = svc, keys, keys_file
        self.clients = {
            name: httpx.Client(base_url=svc.url, headers=bearer(key), timeout=120, trust_env=False)
            for name, key in keys.items()
        }

    def __getitem__(self, name: str) -> httpx.Client:
        return self.clients[name]

    def ws(self, path: str, name: str):
        return ws_connect(self.svc.ws_url + path, token=self.keys[name])


@pytest.fixture(scope="module")
def tenants(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Tenants]:
    root = tmp_path_factory.mktemp("tenancy-server")
    data = root / "data"
    write_schema_2_store(data / "vslam.db")
    keys_file = root / "keys.jsonl"
    keys = {
        "alice": add_key(keys_file, "alice"),
        "bob": add_key(keys_file, "bob"),
        "ops": add_key(keys_file, "ops", "--admin"),
        "carol": CAROL_KEY,
        "legacy": LEGACY_TOKEN,
    }
    env = {
        "VSLAM_API_KEYS_FILE": str(keys_file),
        "VSLAM_API_KEYS": f"carol:{hash_key(CAROL_KEY)}:user",
        "VSLAM_MAX_SESSIONS": "2",
    }
    svc = ServiceProcess(data, token=LEGACY_TOKEN, workers=1, env=env).start()
    t = Tenants(svc, keys, keys_file)
    yield t
    for c in t.clients.values():
        c.close()
    svc.stop()


def not_found_body(kind: str, resource_id: str) -> dict:
    return {"detail": f"no {kind} {resource_id!r}", "code": "not_found"}


# ----------------------------------------------------------------------------- keys
def test_keys_cli_add_list_remove(tmp_path: Path) -> None:
    keys_file = tmp_path / "k.jsonl"
    alice = add_key(keys_file, "alice")
    add_key(keys_file, "alice")  # a second key of the same tenant (rotation)
    ops = add_key(keys_file, "ops", "--admin")
    assert keys_file.stat().st_mode & 0o777 == 0o600
    listed = keys_cli("list", "--file", keys_file)
    assert listed.exit_code == 0
    rows = [line.split("\t") for line in listed.stdout.splitlines()]
    assert [(r[0], r[1]) for r in rows] == [("alice", "user"), ("alice", "user"), ("ops", "admin")]
    assert alice not in listed.stdout and ops not in listed.stdout
    ring = Keyring(keys_file, [])
    assert ring.authenticate(alice).name == "alice" and not ring.authenticate(alice).admin
    assert ring.authenticate(ops).admin

    # Remove one of alice's keys by its hash prefix, then the tenant.
    first = rows[0][2]
    assert keys_cli("remove", "alice", "--sha256", first, "--file", keys_file).exit_code == 0
    assert ring.authenticate(alice) is None  # the file is read again: the key is gone
    assert keys_cli("list", "--file", keys_file).stdout.count("alice") == 1
    assert keys_cli("remove", "alice", "--file", keys_file).exit_code == 0
    gone = keys_cli("remove", "alice", "--file", keys_file)
    assert gone.exit_code == 2 and "no key of 'alice'" in gone.stderr
    # Removing the last key locks everyone out; it does not turn authentication off.
    assert keys_cli("remove", "ops", "--file", keys_file).exit_code == 0
    assert keys_cli("list", "--file", keys_file).stdout == ""
    assert ring.keys == [] and ring.enabled
    assert ring.authenticate(None) is None and ring.authenticate(ops) is None

    bad = keys_cli("add", "no spaces", "--file", keys_file)
    assert bad.exit_code == 2 and "bad key name" in bad.stderr and "Traceback" not in bad.output
    env = keys_cli("add", "dave", "--env")
    assert env.exit_code == 0
    entry = env.stderr.split("comma-separated): ")[1].split()[0]
    assert Keyring(None, parse_env(entry)).authenticate(env.stdout.strip()).name == "dave"


def test_keyring_refuses_malformed_keys() -> None:
    good = hash_key("k")
    for text, fragment in [
        ("not json", "f:1: not JSON"),
        ('{"name": "a"}', "sha256 must be 64"),
        (f'{{"name": "a b", "sha256": "{good}"}}', "bad key name"),
        (f'{{"name": "a", "sha256": "{good}", "role": "root"}}', "role must be one of"),
        (f'{{"name": "a", "sha256": "{good}", "extra": 1}}', "expected an object"),
    ]:
        with pytest.raises(ApiKeyError, match=fragment):
            parse_lines(text, "f")
    with pytest.raises(ApiKeyError, match="NAME:SHA256"):
        parse_env("just-a-key")
    assert parse_lines(f'# c\n\n{{"name": "a", "sha256": "{good}"}}\n', "f")[0].role == "user"
    # No key configured: authentication is off and the caller is the admin tenant.
    assert Keyring(None, []).authenticate(None).admin


def test_a_bad_keys_setting_stops_serve(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("VSLAM_API_TOKEN", "VSLAM_API_KEYS", "VSLAM_API_KEYS_FILE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("VSLAM_API_KEYS_FILE", str(tmp_path / "missing.jsonl"))
    result = runner.invoke(app, ["serve", "--data-dir", str(tmp_path), "--port", "1"])
    assert result.exit_code == 2 and "missing.jsonl is not a file" in result.stderr
    monkeypatch.setenv("VSLAM_API_KEYS", "alice:not-a-hash")
    monkeypatch.delenv("VSLAM_API_KEYS_FILE")
    result = runner.invoke(app, ["serve", "--data-dir", str(tmp_path), "--port", "1"])
    assert result.exit_code == 2 and "sha256 must be 64" in result.stderr
    # No key: a public interface is refused; a key in the data folder's keys file turns
    # authentication on.
    monkeypatch.delenv("VSLAM_API_KEYS")
    result = runner.invoke(app, ["serve", "--host", "0.0.0.0", "--data-dir", str(tmp_path)])
    assert result.exit_code == 2 and "without an API token or key" in result.stderr
    assert not load_keyring(Settings(data_dir=tmp_path)).enabled
    add_key(tmp_path / "api_keys.jsonl", "alice")
    assert load_keyring(Settings(data_dir=tmp_path)).enabled


# ----------------------------------------------------------------------------- routes
#: Every route naming a job: (method, path template, query parameters).
JOB_ROUTES = [
    ("GET", "/v1/jobs/{job_id}", {}),
    ("GET", "/v1/jobs/{job_id}/trajectory", {}),
    ("GET", "/v1/jobs/{job_id}/trajectory", {"format": "kitti"}),
    ("GET", "/v1/jobs/{job_id}/trajectory", {"format": "euroc"}),
    ("GET", "/v1/jobs/{job_id}/trajectory", {"keyframes": "true"}),
    ("GET", "/v1/jobs/{job_id}/map.ply", {}),
    ("GET", "/v1/jobs/{job_id}/summary", {}),
    ("GET", "/v1/jobs/{job_id}/moving_objects.json", {}),
    ("GET", "/v1/jobs/{job_id}/results.zip", {}),
    ("GET", "/v1/jobs/{job_id}/viewer", {}),
    ("POST", "/v1/jobs/{job_id}/cancel", {}),
    ("DELETE", "/v1/jobs/{job_id}", {}),
]
#: Every route naming a session.
SESSION_ROUTES = [
    ("GET", "/v1/sessions/{session_id}", {}),
    ("GET", "/v1/sessions/{session_id}/trajectory", {}),
    ("GET", "/v1/sessions/{session_id}/trajectory", {"format": "euroc"}),
    ("GET", "/v1/sessions/{session_id}/map.ply", {}),
    ("DELETE", "/v1/sessions/{session_id}", {}),
]
#: The routes that do not name a resource.
COLLECTION_ROUTES = [
    ("GET", "/v1/jobs"),
    ("POST", "/v1/jobs"),
    ("GET", "/v1/sessions"),
    ("POST", "/v1/sessions"),
]
JOB_EVENTS = "/v1/jobs/{job_id}/events"
SESSION_STREAM = "/v1/sessions/{session_id}/stream"


def ws_refusal(t: Tenants, path: str, name: str | None) -> tuple[int, dict | None]:
    """(HTTP status, JSON body) of a refused WebSocket handshake; (101, None) if accepted."""
    try:
        if name is None:
            ws = ws_connect(t.svc.ws_url + path)
        else:
            ws = t.ws(path, name)
    except InvalidStatus as exc:
        return exc.response.status_code, json.loads(exc.response.body or b"null")
    ws.close()
    return 101, None


def test_every_route_naming_a_resource_is_tested(tenants: Tenants) -> None:
    """The tables above list every route of the API (a new route must join them)."""
    spec = tenants["ops"].get("/openapi.json").json()
    served = {(m.upper(), p) for p, item in spec["paths"].items() for m in item}
    served.remove(("GET", "/healthz"))  # open to all, names nothing
    tested = {(m, p) for m, p, _ in JOB_ROUTES + SESSION_ROUTES} | set(COLLECTION_ROUTES)
    assert served == tested


@pytest.fixture(scope="module")
def alice_job(tenants: Tenants, seq_zip: bytes) -> dict:
    """A succeeded SLAM job of alice."""
    r = submit(tenants["alice"], seq_zip, name="alice.zip")
    assert r.status_code == 202, r.text
    assert r.json()["owner"] == "alice"
    return wait_state(tenants["alice"], r.json()["id"], {"succeeded"})


def test_a_wrong_or_missing_key_is_401_everywhere(tenants: Tenants, alice_job: dict) -> None:
    ids = {"job_id": alice_job["id"], "session_id": UNKNOWN_SESSION}
    with httpx.Client(base_url=tenants.svc.url, timeout=30, trust_env=False) as anon:
        routes = [(m, p, {}) for m, p in COLLECTION_ROUTES] + JOB_ROUTES + SESSION_ROUTES
        for headers in ({}, bearer("vsk_wrong"), bearer(hash_key(tenants.keys["alice"]))):
            for method, path, params in routes:
                r = anon.request(method, path.format(**ids), params=params, headers=headers)
                assert r.status_code == 401, (method, path, headers, r.text)
                assert r.json()["code"] == "unauthorized"
        basic = {"Authorization": f"Basic {tenants.keys['alice']}"}
        assert anon.get("/v1/jobs", headers=basic).status_code == 401
        assert anon.get("/v1/jobs", params={"token": "nope"}).status_code == 401
        assert anon.get("/healthz").status_code == 200
    for path in (JOB_EVENTS, SESSION_STREAM):
        status, body = ws_refusal(tenants, path.format(**ids), None)
        assert status == 401 and body["code"] == "unauthorized"
        try:
            ws_connect(tenants.svc.ws_url + path.format(**ids), token="vsk_wrong")
        except InvalidStatus as exc:
            assert exc.response.status_code == 401
        else:
            raise AssertionError("a wrong key opened a WebSocket")


def test_another_tenants_job_is_404_on_every_route(tenants: Tenants, alice_job: dict) -> None:
    job_id = alice_job["id"]
    for name in ("bob", "carol"):
        for method, path, params in JOB_ROUTES:
            r = tenants[name].request(method, path.format(job_id=job_id), params=params)
            assert r.status_code == 404, (name, method, path, r.text)
            assert r.json() == not_found_body("job", job_id), (name, path)
            # ... exactly what a job that does not exist gets: existence does not leak.
            unknown = tenants[name].request(method, path.format(job_id=UNKNOWN_JOB), params=params)
            assert unknown.status_code == 404 and unknown.json() == not_found_body(
                "job", UNKNOWN_JOB
            )
        status, body = ws_refusal(tenants, JOB_EVENTS.format(job_id=job_id), name)
        assert (status, body) == (404, not_found_body("job", job_id))
    # Nothing bob did touched the job: alice still has it, with every result.
    assert get_job(tenants["alice"], job_id)["state"] == "succeeded"
    for name in ("alice", "ops", "legacy"):  # the owner and the admins
        for method, path, params in JOB_ROUTES:
            if method != "GET":
                continue
            r = tenants[name].get(path.format(job_id=job_id), params=params)
            assert r.status_code == 200, (name, path, params, r.text)
        with tenants.ws(JOB_EVENTS.format(job_id=job_id), name) as ws:
            first = next(ws_messages(ws, timeout=30))
            assert first["type"] == "state" and first["job"]["owner"] == "alice"


def test_listings_are_filtered_and_admins_see_all(
    tenants: Tenants, alice_job: dict, seq_zip: bytes
) -> None:
    small = {"max_frames": 5}
    bob_id = submit(tenants["bob"], seq_zip, small, name="bob.zip").json()["id"]
    legacy_id = submit(tenants["legacy"], seq_zip, small, name="legacy.zip").json()["id"]
    for client, job_id in ((tenants["bob"], bob_id), (tenants["legacy"], legacy_id)):
        wait_state(client, job_id, TERMINAL)

    def listed(name: str, **params: str) -> dict[str, str]:
        body = tenants[name].get("/v1/jobs", params={"limit": 500, **params}).json()
        assert body["total"] == len(body["items"])
        return {j["id"]: j["owner"] for j in body["items"]}

    assert listed("alice") == {alice_job["id"]: "alice"}
    assert listed("bob") == {bob_id: "bob"}
    assert listed("carol") == {}
    everything = {alice_job["id"]: "alice", bob_id: "bob", legacy_id: "admin", OLD_JOB: "admin"}
    assert listed("ops") == everything
    assert listed("legacy") == everything
    assert listed("alice", state="succeeded") == {alice_job["id"]: "alice"}
    assert listed("bob", state="failed") == {}
    # An admin may act on any tenant's job: ops deletes bob's.
    assert tenants["ops"].delete(f"/v1/jobs/{bob_id}").status_code == 204
    assert tenants["bob"].get(f"/v1/jobs/{bob_id}").status_code == 404
    assert listed("bob") == {}


def test_jobs_of_an_old_store_belong_to_the_admin_tenant(tenants: Tenants) -> None:
    """The schema-2 store the server started on was migrated: its job is tenant admin's."""
    for name in ("ops", "legacy"):
        job = get_job(tenants[name], OLD_JOB)
        assert job["owner"] == "admin" and job["error"] == "from before tenancy"
    for name in ("alice", "bob", "carol"):
        assert tenants[name].get(f"/v1/jobs/{OLD_JOB}").status_code == 404
    conn = sqlite3.connect(tenants.svc.data_dir / "vslam.db")
    try:
        from server.db import SCHEMA_VERSION

        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        indexes = {r[1] for r in conn.execute("PRAGMA index_list(jobs)")}
        assert "jobs_by_owner" in indexes
    finally:
        conn.close()


def test_a_running_job_and_its_live_viewer_stay_private(
    tenants: Tenants, long_zip: bytes, alice_job: dict
) -> None:
    alice = tenants["alice"]
    job_id = submit_long(alice, long_zip, name="long.zip").json()["id"]
    wait_running(alice, job_id)

    def live_url() -> str | None:
        r = alice.get(f"/v1/jobs/{job_id}/viewer")
        if r.status_code == 409 and r.json()["code"] == "viewer_starting":
            return None
        assert r.status_code == 200, r.text
        assert r.json()["live"] is True
        return r.json()["url"]

    url = wait_for(live_url, 60, "the live viewer of alice's job")
    result_viewer = alice.get(f"/v1/jobs/{alice_job['id']}/viewer").json()["url"]
    for method, path, params in JOB_ROUTES:
        r = tenants["bob"].request(method, path.format(job_id=job_id), params=params)
        assert r.status_code == 404, (method, path, r.text)
        assert url not in r.text and result_viewer not in r.text and "http" not in r.text
    status, _ = ws_refusal(tenants, JOB_EVENTS.format(job_id=job_id), "bob")
    assert status == 404
    job = get_job(alice, job_id)
    assert job["state"] == "running" and not job["cancel_requested"]  # bob's cancel did nothing

    with tenants.ws(JOB_EVENTS.format(job_id=job_id), "alice") as ws:
        first = next(ws_messages(ws, timeout=30))
        assert first["type"] == "state" and first["job"]["state"] == "running"
    assert tenants["ops"].get(f"/v1/jobs/{job_id}/viewer").json()["url"] == url  # admin
    assert tenants["ops"].post(f"/v1/jobs/{job_id}/cancel").status_code in (200, 202)
    assert wait_state(alice, job_id, TERMINAL, timeout=60)["state"] == "canceled"


def test_another_tenants_session_is_404_on_every_route(tenants: Tenants, seq_dir: Path) -> None:
    cal = yaml.safe_load((seq_dir / "calib.yaml").read_text())
    body = {
        "calibration": {k: cal[k] for k in ("fx", "fy", "cx", "cy", "baseline", "width", "height")}
    }
    r = tenants["alice"].post("/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert r.json()["owner"] == "alice"
    for name in ("bob", "carol"):
        for method, path, params in SESSION_ROUTES:
            r = tenants[name].request(method, path.format(session_id=sid), params=params)
            assert r.status_code == 404, (name, method, path, r.text)
            assert r.json() == not_found_body("session", sid)
            unknown = path.format(session_id=UNKNOWN_SESSION)
            r = tenants[name].request(method, unknown, params=params)
            assert r.json() == not_found_body("session", UNKNOWN_SESSION)
        status, refusal = ws_refusal(tenants, SESSION_STREAM.format(session_id=sid), name)
        assert (status, refusal) == (404, not_found_body("session", sid))
        assert tenants[name].get("/v1/sessions").json() == []
    # The owner streams to it; an admin sees, lists and ends it.
    with tenants.ws(SESSION_STREAM.format(session_id=sid), "alice") as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"
    for method, path, params in SESSION_ROUTES:
        if method == "GET":
            r = tenants["alice"].get(path.format(session_id=sid), params=params)
            assert r.status_code == 200, (path, r.text)
    assert [s["id"] for s in tenants["alice"].get("/v1/sessions").json()] == [sid]
    assert [(s["id"], s["owner"]) for s in tenants["ops"].get("/v1/sessions").json()] == [
        (sid, "alice")
    ]
    assert tenants["ops"].get(f"/v1/sessions/{sid}").status_code == 200
    assert tenants["legacy"].delete(f"/v1/sessions/{sid}").status_code == 204
    assert tenants["alice"].get(f"/v1/sessions/{sid}").status_code == 404


def test_keys_added_or_removed_apply_without_a_restart(tenants: Tenants) -> None:
    with httpx.Client(base_url=tenants.svc.url, timeout=30, trust_env=False) as anon:
        erin = add_key(tenants.keys_file, "erin")
        r = anon.get("/v1/jobs", headers=bearer(erin))
        assert r.status_code == 200 and r.json()["total"] == 0
        assert keys_cli("remove", "erin", "--file", tenants.keys_file).exit_code == 0
        assert anon.get("/v1/jobs", headers=bearer(erin)).status_code == 401
        # A keys file broken while the server runs: the keys read before stay active.
        text = tenants.keys_file.read_text()
        tenants.keys_file.write_text(text + "{broken\n")
        try:
            assert tenants["alice"].get("/v1/jobs").status_code == 200
        finally:
            tenants.keys_file.write_text(text)
        assert "keeping the previous API keys" in tenants.svc.log()
