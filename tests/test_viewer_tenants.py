"""Job viewers per tenant (issue 28 row 7): a tenant that opens many viewers closes only its
own; at the server's limit a tenant with none open is refused, never served by closing
another tenant's.

Real viser servers on 127.0.0.1 (`ViewerRegistry`), showing a real run of the sample sequence.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.viewers import ViewerLimit, ViewerRegistry

SAMPLE = Path(__file__).resolve().parents[1] / "sample_sequences" / "synthetic_circle"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("viewer_tenants") / "run"
    r = subprocess.run(
        [sys.executable, "-m", "vslam.cli", "run", str(SAMPLE), "--out", str(out),
         "--max-frames", "8", "--no-progress"],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture
def registry() -> Iterator[ViewerRegistry]:
    reg = ViewerRegistry("127.0.0.1", limit=3, per_tenant=2)
    yield reg
    reg.close_all()


def open_ids(reg: ViewerRegistry) -> dict[str, str]:
    return {job: owner for job, (owner, _) in reg._viewers.items()}


def test_a_tenant_closes_only_its_own_viewers(registry: ViewerRegistry, run_dir: Path) -> None:
    registry.url_for("a1", run_dir, "alice")
    for job in ("b1", "b2", "b3"):
        registry.url_for(job, run_dir, "bob")
    # bob's third viewer replaced his first; alice's stays open.
    assert open_ids(registry) == {"a1": "alice", "b2": "bob", "b3": "bob"}
    # At the server's limit, carol (no viewer open) is refused, not served by closing others'.
    with pytest.raises(ViewerLimit) as info:
        registry.url_for("c1", run_dir, "carol")
    assert not any(ch.isdigit() for ch in str(info.value))
    # alice may still open a second one: the server's limit makes her give up her own.
    registry.url_for("a2", run_dir, "alice")
    assert open_ids(registry) == {"b2": "bob", "b3": "bob", "a2": "alice"}
