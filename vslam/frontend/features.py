"""Corner detection with grid binning (k strongest per cell) and radius non-maximum suppression.

FAST is run once over the whole image at a low threshold; the corners are then thinned with a
fine occupancy grid (no two kept corners closer than about ``min_distance`` px, and none near an
already tracked feature) and bucketed on a coarse ``rows x cols`` grid keeping the top-k by
response per cell. Cells already holding tracked features get a smaller quota. Everything after
the FAST call is vectorised numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frontend.config import FrontendConfig
from vslam.types import FloatArray

#: Pixels around a mask's bounding box that FAST reads: 3 px of its circle and 1 of the 3x3
#: suppression are needed; twice that is kept.
_FAST_MARGIN = 8

_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


@dataclass(frozen=True)
class Features:
    """Detected corners.

    Attributes:
        keypoints: (N, 2) float32 pixel positions (u, v).
        responses: (N,) float32 detector responses (FAST score), larger is stronger.
        cells: (N,) int64 index of the coarse grid cell (row * cols + col) of each corner.
    """

    keypoints: NDArray[np.float32]
    responses: NDArray[np.float32]
    cells: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def _empty() -> Features:
    return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))


def fast_corners(
    image: NDArray[np.uint8], threshold: int, mask: NDArray[np.uint8] | None = None
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """FAST-9 corners with 3x3 non-maximum suppression.

    Args:
        image: (H, W) uint8.
        threshold: FAST intensity threshold.
        mask: optional (H, W) uint8, non-zero where corners are allowed.
    Returns:
        (N, 2) float32 positions and (N,) float32 scores.
    """
    detector = cv2.FastFeatureDetector_create(int(threshold), True)
    x0 = y0 = 0
    if mask is not None:
        # OpenCV runs FAST over the whole image and filters by the mask after: detect in the
        # mask's bounding box only. A corner's score reads 3 px around it and the 3x3
        # suppression its neighbours' scores, so a margin of _FAST_MARGIN px (clipped at the
        # image border, as the whole image is) finds exactly the same corners.
        x, y, w, h = cv2.boundingRect(mask)
        if w == 0 or h == 0:
            return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
        x0, y0 = max(x - _FAST_MARGIN, 0), max(y - _FAST_MARGIN, 0)
        x1 = min(x + w + _FAST_MARGIN, image.shape[1])
        y1 = min(y + h + _FAST_MARGIN, image.shape[0])
        image, mask = image[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    kps = detector.detect(image, mask)
    if not kps:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    pts = cv2.KeyPoint_convert(kps).astype(np.float32).reshape(-1, 2)
    if x0 or y0:
        pts += np.array([x0, y0], np.float32)
    resp = np.fromiter((k.response for k in kps), np.float32, len(kps))
    return pts, resp


def cell_index(
    points: np.ndarray, width: int, height: int, rows: int, cols: int
) -> NDArray[np.int64]:
    """(N,) int64 coarse grid cell (row * cols + col) of (N, 2) pixel positions (clipped)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    c = np.clip((pts[:, 0] * (cols / width)).astype(np.int64), 0, cols - 1)
    r = np.clip((pts[:, 1] * (rows / height)).astype(np.int64), 0, rows - 1)
    return r * cols + c


def _radius_nms(
    pts: NDArray[np.float32],
    resp: NDArray[np.float32],
    radius: float,
    width: int,
    height: int,
    existing: FloatArray | None,
) -> NDArray[np.bool_]:
    """(N,) keep-mask: strongest corner per fine cell, no stronger kept neighbour within radius,
    and no existing feature within about ``radius``."""
    n = pts.shape[0]
    if n == 0 or radius <= 0:
        return np.ones(n, bool)
    cs = float(radius)
    gw = int(np.ceil(width / cs)) + 2
    gh = int(np.ceil(height / cs)) + 2
    gx = np.clip((pts[:, 0] / cs).astype(np.int64) + 1, 1, gw - 2)
    gy = np.clip((pts[:, 1] / cs).astype(np.int64) + 1, 1, gh - 2)
    flat = gy * gw + gx
    # Strongest candidate per fine cell.
    order = np.lexsort((-resp, flat))
    first = np.ones(n, bool)
    first[1:] = flat[order][1:] != flat[order][:-1]
    winners = order[first]
    keep = np.zeros(n, bool)
    keep[winners] = True
    # Neighbour test among winners: suppressed if a stronger winner within radius.
    # Strength rank (0 = strongest; ties broken by index) so that equal FAST scores, which are
    # integers and tie often, still suppress one another.
    rank = np.empty(n, np.int64)
    rank[np.lexsort((np.arange(n), -resp))] = np.arange(n)
    best_rank = np.full(gh * gw, n, np.int64)
    best_x = np.zeros(gh * gw, np.float32)
    best_y = np.zeros(gh * gw, np.float32)
    best_rank[flat[winners]] = rank[winners]
    best_x[flat[winners]] = pts[winners, 0]
    best_y[flat[winners]] = pts[winners, 1]
    w = winners
    wx, wy, wr = pts[w, 0], pts[w, 1], rank[w]
    suppressed = np.zeros(w.shape[0], bool)
    r2 = radius * radius
    for dy, dx in _NEIGHBOURS:
        nb = flat[w] + dy * gw + dx
        d2 = (best_x[nb] - wx) ** 2 + (best_y[nb] - wy) ** 2
        suppressed |= (best_rank[nb] < wr) & (d2 < r2)
    keep[w[suppressed]] = False
    if existing is not None and len(existing) > 0:
        ex = np.asarray(existing, dtype=np.float64).reshape(-1, 2)
        ok = np.isfinite(ex).all(axis=1)
        ex = ex[ok]
        occ = np.zeros((gh, gw), bool)
        ex_x = np.clip((ex[:, 0] / cs).astype(np.int64) + 1, 0, gw - 1)
        ex_y = np.clip((ex[:, 1] / cs).astype(np.int64) + 1, 0, gh - 1)
        occ[ex_y, ex_x] = True
        # Occupied cell or any 8-neighbour: covers every point within `radius` (and some beyond).
        dil = occ.copy()
        dil[1:, :] |= occ[:-1, :]
        dil[:-1, :] |= occ[1:, :]
        dil2 = dil.copy()
        dil2[:, 1:] |= dil[:, :-1]
        dil2[:, :-1] |= dil[:, 1:]
        keep &= ~dil2.reshape(-1)[flat]
    return keep


def detect_features(
    image: NDArray[np.uint8],
    config: FrontendConfig,
    existing: np.ndarray | None = None,
    mask: NDArray[np.uint8] | None = None,
) -> Features:
    """Grid-binned corners: at most ``per_cell`` per cell, fewer where features already exist.

    Args:
        image: (H, W) uint8 grayscale.
        config: uses ``grid_rows/grid_cols/cell_size``, ``per_cell``, ``fast_threshold``,
            ``min_fast_threshold``, ``max_features``, ``min_distance``, ``border``.
        existing: optional (M, 2) pixel positions of already tracked features; each occupies a
            slot of its cell's quota and blocks new corners within about ``min_distance`` px.
        mask: optional (H, W) uint8, non-zero where corners are allowed.
    Returns:
        :class:`Features`, sorted by cell then by decreasing response.
    """
    if image.ndim != 2 or image.size == 0:
        return _empty()
    height, width = image.shape
    rows, cols = config.grid_shape(width, height)
    ex = None
    if existing is not None:
        ex = np.asarray(existing, dtype=np.float64).reshape(-1, 2)
        ex = ex[np.isfinite(ex).all(axis=1)]
    quota = np.full(rows * cols, config.per_cell, np.int64)
    if ex is not None and len(ex) > 0:
        counts = np.bincount(cell_index(ex, width, height, rows, cols), minlength=rows * cols)
        quota = np.maximum(quota - counts, 0)
    if not quota.any():
        return _empty()

    if not quota.all():
        # Skip full cells already in FAST (fewer keypoints to convert and thin out).
        cell_mask = np.where(quota > 0, 255, 0).astype(np.uint8).reshape(rows, cols)
        full = cv2.resize(cell_mask, (width, height), interpolation=cv2.INTER_NEAREST)
        mask = full if mask is None else cv2.bitwise_and(full, mask)
    pts, resp = fast_corners(image, config.fast_threshold, mask)
    if config.min_fast_threshold > 0 and pts.shape[0] < int(quota.sum()):
        # Low-contrast image: retry with a lower threshold (top-k per cell still prefers strong).
        pts, resp = fast_corners(image, config.min_fast_threshold, mask)
    if pts.shape[0] == 0:
        return _empty()
    b = config.border
    inside = (
        (pts[:, 0] >= b) & (pts[:, 0] < width - b) & (pts[:, 1] >= b) & (pts[:, 1] < height - b)
    )
    pts, resp = pts[inside], resp[inside]
    keep = _radius_nms(pts, resp, config.min_distance, width, height, ex)
    pts, resp = pts[keep], resp[keep]
    if pts.shape[0] == 0:
        return _empty()

    cells = cell_index(pts, width, height, rows, cols)
    order = np.lexsort((-resp, cells))
    cs = cells[order]
    starts = np.ones(cs.shape[0], bool)
    starts[1:] = cs[1:] != cs[:-1]
    group_start = np.maximum.accumulate(np.where(starts, np.arange(cs.shape[0]), 0))
    rank = np.arange(cs.shape[0]) - group_start
    sel = order[rank < quota[cs]]
    if sel.shape[0] > config.max_features:
        # Keep the globally strongest, then restore cell order.
        strongest = sel[np.argsort(-resp[sel], kind="stable")[: config.max_features]]
        sel = strongest[np.lexsort((-resp[strongest], cells[strongest]))]
    return Features(pts[sel], resp[sel], cells[sel])
