"""A tiny KITTI raw (synced + rectified) drive for the reader's tests: real PNGs, timestamps,
a real calib_cam_to_cam.txt, and the helpers that damage one part of it."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.io import SequenceError

W, H = 64, 48
FX, CX, CY, BASELINE = 60.0, 32.0, 24.0, 0.5
T0 = np.datetime64("2011-09-26T13:02:25.967790592", "ns")
PERIOD_NS = 103_000_000  # about 10 Hz, as KITTI raw


def projection(tx: float = 0.0, fx: float = FX, cx: float = CX) -> list[float]:
    """A row-major rectified 3x4 projection matrix with P[0,3] = tx (pixels * metres)."""
    return [fx, 0.0, cx, tx, 0.0, fx, CY, 0.0, 0.0, 0.0, 1.0, 0.0]


def stamp_line(t: np.datetime64) -> str:
    """`t` as KITTI raw writes it: `YYYY-MM-DD hh:mm:ss.nnnnnnnnn`."""
    return str(t).replace("T", " ")


def calib_text(entries: dict[str, list[float] | str]) -> str:
    lines = []
    for key, value in entries.items():
        body = value if isinstance(value, str) else " ".join(f"{v:e}" for v in value)
        lines.append(f"{key}: {body}")
    return "\n".join(lines) + "\n"


def default_calib() -> dict[str, list[float] | str]:
    """calib_cam_to_cam.txt entries as KITTI has them (raw K_/D_ entries are not read)."""
    return {
        "calib_time": "09-Jan-2012 13:57:47",
        "corner_dist": [0.0995],
        "S_00": [1392.0, 512.0],
        "K_00": [984.0, 0, 690.0, 0, 980.0, 233.0, 0, 0, 1],
        "S_rect_00": [float(W), float(H)],
        "P_rect_00": projection(),
        "S_rect_01": [float(W), float(H)],
        "P_rect_01": projection(-BASELINE * FX),
    }


def make_raw(root: Path, n: int = 4, seed: int = 0) -> Path:
    """A tiny KITTI raw drive: n textured 64x48 stereo pairs, timestamps, calib_cam_to_cam.txt."""
    rng = np.random.default_rng(seed)
    stamps = T0 + np.arange(n) * np.timedelta64(PERIOD_NS, "ns")
    for cam, lag_ns in (("image_00", 0), ("image_01", 1_280)):
        data = root / cam / "data"
        data.mkdir(parents=True)
        for i in range(n):
            img = rng.integers(0, 256, (H, W), dtype=np.uint8)
            assert cv2.imwrite(str(data / f"{i:010d}.png"), img)
        lines = [stamp_line(t + np.timedelta64(lag_ns, "ns")) for t in stamps]
        (root / cam / "timestamps.txt").write_text("\n".join(lines) + "\n")
    (root / "calib_cam_to_cam.txt").write_text(calib_text(default_calib()))
    return root


def set_calib(root: Path, **changes: list[float] | str | None) -> None:
    """Rewrite calib_cam_to_cam.txt with entries changed (None removes one)."""
    entries = default_calib()
    for key, value in changes.items():
        if value is None:
            entries.pop(key)
        else:
            entries[key] = value
    (root / "calib_cam_to_cam.txt").write_text(calib_text(entries))


def set_stamp(root: Path, cam: str, line: int, text: str) -> Path:
    """Replace line `line` (0-based) of `cam`/timestamps.txt; returns the file."""
    path = root / cam / "timestamps.txt"
    lines = path.read_text().splitlines()
    lines[line] = text
    path.write_text("\n".join(lines) + "\n")
    return path


def raises_naming(path: Path | str, *fragments: str) -> pytest.RaisesExc[SequenceError]:
    """pytest.raises(SequenceError) whose message starts with `path` and holds every fragment."""
    lookaheads = "".join(f"(?=.*{re.escape(f)})" for f in fragments)
    return pytest.raises(SequenceError, match=f"^{re.escape(str(path))}{lookaheads}")
