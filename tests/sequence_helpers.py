"""Real sequences made hostile for tests: kitti_seqA frames copied to a temporary KITTI-layout
folder with unusable first frames or an absurd calibration; `vslam run` on them."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from conftest import require_data


def write_kitti_with_bad_start(dest: Path, levels: tuple[int, ...], frames: int) -> Path:
    """kitti_seqA's first `frames` frames in KITTI layout (calib.txt, poses.txt, image_l/,
    image_r/), the first len(levels) replaced by uniform images of those grey levels (left and
    right alike: 0 is black, 255 over-exposed, 128 textureless)."""
    src = require_data("kitti_seqA")
    for side in ("image_l", "image_r"):
        (dest / side).mkdir(parents=True)
        for i in range(frames):
            name = f"{i:06d}.png"
            if i < len(levels):
                shape = cv2.imread(str(src / side / name), cv2.IMREAD_GRAYSCALE).shape
                cv2.imwrite(str(dest / side / name), np.full(shape, levels[i], np.uint8))
            else:
                shutil.copy(src / side / name, dest / side / name)
    shutil.copy(src / "calib.txt", dest / "calib.txt")
    poses = (src / "poses.txt").read_text().splitlines()[:frames]
    (dest / "poses.txt").write_text("\n".join(poses) + "\n")
    return dest


def write_kitti_with_fx(dest: Path, fx: float, frames: int = 3) -> Path:
    """kitti_seqA's first `frames` frames with fx of both projection matrices replaced (the
    baseline kept: P1[0,3] = -fx * baseline)."""
    write_kitti_with_bad_start(dest, (), frames)
    rows = [line.split() for line in (dest / "calib.txt").read_text().splitlines() if line.strip()]
    p0, p1 = [[float(v) for v in row] for row in rows[:2]]
    p1[3] = p1[3] / p1[0] * fx
    p0[0] = p1[0] = fx
    (dest / "calib.txt").write_text("\n".join(" ".join(f"{v:.17g}" for v in p) for p in (p0, p1)))
    return dest


def vslam_run(seq: Path, out: Path) -> subprocess.CompletedProcess[str]:
    """`vslam run SEQ --out OUT --no-progress` in a subprocess (the real console path)."""
    return subprocess.run(
        [sys.executable, "-m", "vslam.cli", "run", str(seq), "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=300,
    )
