"""A small tmpfs for the full-disk tests (mounting needs root; the tests skip without it)."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


@contextmanager
def mounted_tmpfs(mount: Path, size_mb: float) -> Iterator[Path]:
    """A tmpfs of `size_mb` MiB mounted at the new folder `mount`, unmounted afterwards;
    skips the test (with the reason) when it cannot be mounted."""
    mount.mkdir()
    size = f"{int(size_mb * 1024)}k"
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)
