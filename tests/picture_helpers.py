"""Looking at a report picture: decode the PNG and count the pixels of a colour."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from vslam.report.figures import COLORS


def decode_png(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a PNG file, after checking it is one."""
    assert path.is_file(), f"{path} was not written"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def colour_pixels(rgb: np.ndarray, colour: str, tol: int = 24) -> int:
    """How many pixels are within `tol` (per channel) of `colour` ("#rrggbb" or a COLORS key)."""
    hexa = COLORS.get(colour, colour).lstrip("#")
    target = np.array([int(hexa[i : i + 2], 16) for i in (0, 2, 4)], dtype=np.int16)
    return int(np.sum(np.all(np.abs(rgb.astype(np.int16) - target) <= tol, axis=2)))


def assert_picture(path: Path, *colours: str, min_pixels: int = 30) -> np.ndarray:
    """`path` decodes to a picture that is not blank and shows each of `colours`."""
    rgb = decode_png(path)
    assert rgb.shape[0] >= 150 and rgb.shape[1] >= 300, rgb.shape
    assert rgb.std() > 10, f"{path} is blank"
    for colour in colours:
        n = colour_pixels(rgb, colour)
        assert n >= min_pixels, f"{path}: {n} pixels of {colour}"
    return rgb
