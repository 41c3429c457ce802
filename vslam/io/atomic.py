"""Atomic file writes: a reader never sees a half-written output file.

Every output of vslam (trajectories, point clouds, map files, summaries, exports) is written
through `atomic_write`, to a temporary name in the target's folder and renamed into place.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: Path, writer: Callable[[Path], None]) -> None:
    """Call `writer(tmp_path)` then rename tmp_path to `path` (same folder, atomic on POSIX).

    The folder is created when missing; the temporary file is removed when `writer` raises.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        writer(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
