"""Image regions of the moving objects: the convex hulls of each object's points in the left
image, drawn in the box that holds them (not over the whole image).

The tracker makes no landmark inside the region of the confirmed objects (`hull_region`), and
the mover detector looks for new corners of an object inside its hull (`hull_labels`).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["Box", "hull_labels", "hull_region", "pixels_box", "pixels_in"]

#: (x0, y0, x1, y1) pixel box, x1 and y1 exclusive.
Box = tuple[int, int, int, int]


def pixels_box(px: np.ndarray, shape: tuple[int, ...], pad: int = 0) -> Box | None:
    """The box of (N, 2) pixels (rounded outwards), `pad` px around them, clipped to an image
    of `shape` (H, W); None for no pixels or a box outside the image."""
    pts = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return None
    lo = np.floor(pts.min(axis=0)).astype(int) - pad
    hi = np.ceil(pts.max(axis=0)).astype(int) + pad + 1
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]), shape[1]), min(int(hi[1]), shape[0])
    return None if x1 <= x0 or y1 <= y0 else (x0, y0, x1, y1)


def _fill_hull(image: NDArray, px: np.ndarray, box: Box, value: int) -> None:
    """Fill the convex hull of (N, 2) image pixels into `image`, which covers `box`."""
    hull = cv2.convexHull(np.rint(px).astype(np.int32) - np.array(box[:2], np.int32))
    cv2.fillConvexPoly(image, hull, value)


def hull_labels(px: np.ndarray, obj: NDArray[np.int64], box: Box) -> NDArray[np.int32]:
    """(y1 - y0, x1 - x0) int32 over `box`: 1 + object id inside the hull of each object's
    pixels (objects in increasing id, a later hull over an earlier one), 0 elsewhere.

    Args:
        px: (N, 2) left-image pixels. obj: (N,) object id of each. box: the area drawn.
    """
    x0, y0, x1, y1 = box
    labels = np.zeros((y1 - y0, x1 - x0), np.int32)
    for oid in np.unique(obj).tolist():
        _fill_hull(labels, px[obj == oid], box, oid + 1)
    return labels


def hull_region(
    px: np.ndarray,
    obj: NDArray[np.int64],
    objects: list[int],
    shape: tuple[int, ...],
    margin: float,
) -> NDArray[np.uint8] | None:
    """(H, W) uint8, 255 inside the hulls of `objects`' pixels dilated by `margin` px (an
    elliptic kernel); None when there is none. Drawn and dilated in the box of those pixels
    padded by the kernel, the same image as over the whole one.

    Args:
        px: (N, 2) left-image pixels. obj: (N,) object id of each.
        objects: the ids to draw. shape: (H, W) of the image. margin: px, 0 for none.
    """
    k = 2 * int(np.ceil(margin)) + 1 if margin > 0 else 0
    box = pixels_box(px[np.isin(obj, objects)], shape, k) if objects else None
    if box is None:
        return None
    x0, y0, x1, y1 = box
    local = np.zeros((y1 - y0, x1 - x0), np.uint8)
    for oid in objects:
        _fill_hull(local, px[obj == oid], box, 255)
    if k:
        local = cv2.dilate(local, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    region = np.zeros(shape[:2], np.uint8)
    region[y0:y1, x0:x1] = local
    return region


def pixels_in(region: NDArray[np.uint8] | None, px: np.ndarray) -> NDArray[np.bool_]:
    """(N,) bool: (N, 2) pixels (rounded, clipped to the image) inside a (H, W) region."""
    pts = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    if region is None or len(pts) == 0:
        return np.zeros(len(pts), bool)
    h, w = region.shape
    u = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1)
    return region[v, u] > 0
