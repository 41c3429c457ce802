"""Noise-free rasterisation of the textured room: image and exact inverse depth per pixel.

Every quad is mapped into the image with its plane-to-image homography (`cv2.warpPerspective`),
with trilinear mip-mapping chosen from the homography's Jacobian, and visibility is resolved with
a per-pixel inverse-depth z-buffer (inverse depth of a plane is affine in pixel coordinates, so
the depth is exact at every pixel centre).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.geometry.camera import PinholeCamera
from vslam.synthetic.room import Quad, TexturedScene
from vslam.types import FloatArray

__all__ = ["rasterise"]

_NEAR = 0.05  # metres: near clipping distance used for culling quads
_LOD_STEP = 8  # pixels: grid step of the level-of-detail map


def _clip_near(points_cam: FloatArray, near: float) -> FloatArray:
    """Sutherland-Hodgman clip of a convex polygon (K, 3) to z >= near."""
    out = []
    k = points_cam.shape[0]
    for i in range(k):
        p, q = points_cam[i], points_cam[(i + 1) % k]
        pin, qin = p[2] >= near, q[2] >= near
        if pin:
            out.append(p)
        if pin != qin:
            t = (near - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.array(out).reshape(-1, 3)


def rasterise(
    scene: TexturedScene,
    cam: PinholeCamera,
    world_from_cam: np.ndarray,
    with_image: bool = True,
    dynamic: Sequence[tuple[int, Quad]] = (),
    labels: NDArray[np.int32] | None = None,
) -> tuple[NDArray[np.float32] | None, NDArray[np.float32]]:
    """Noise-free render of the static scene and of this frame's `dynamic` quads on top of it.

    Args:
        dynamic: (label, quad) pairs in the world frame, e.g. the faces of moving objects
            (labels > 0); they occlude and are occluded like the static quads (label 0).
        labels: optional (H, W) int32 array, overwritten with the label of the surface seen at
            each pixel (0 for the static scene or nothing).

    Returns:
        image: (H, W) float32 grey levels (before blur and noise), or None.
        inv_depth: (H, W) float32 1 / z (z-depth along the optical axis, 1/m); 0 where no surface.
    """
    W, H = cam.width, cam.height
    K = cam.K
    T = np.asarray(world_from_cam, dtype=np.float64)
    R, c = T[:3, :3], T[:3, 3]
    best = np.zeros((H, W), np.float32)
    image = np.full((H, W), scene.background, np.float32) if with_image else None
    us = np.arange(W, dtype=np.float64)
    vs = np.arange(H, dtype=np.float64)
    if labels is not None:
        labels[...] = 0
    quads = [(0, q) for q in scene.quads]
    quads.extend(dynamic)
    for label, q in quads:
        n = q.normal
        d_c = float(n @ (q.origin - c))  # signed distance; > 0 when the camera sees the front
        if d_c <= 1e-9:
            continue  # back face or camera on the plane
        corners = np.array(
            [
                q.origin,
                q.origin + q.size_s * q.axis_s,
                q.origin + q.size_s * q.axis_s + q.size_t * q.axis_t,
                q.origin + q.size_t * q.axis_t,
            ]
        )
        poly = _clip_near((corners - c) @ R, _NEAR)
        if poly.shape[0] < 3:
            continue
        uv = poly[:, :2] / poly[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        u0 = max(0, math.floor(uv[:, 0].min()))
        u1 = min(W, math.ceil(uv[:, 0].max()) + 1)
        v0 = max(0, math.floor(uv[:, 1].min()))
        v1 = min(H, math.ceil(uv[:, 1].max()) + 1)
        if u1 <= u0 or v1 <= v0:
            continue
        w_roi, h_roi = u1 - u0, v1 - v0

        # inverse depth is affine in pixels: 1/z = n_c . ((u-cx)/fx, (v-cy)/fy, 1) / d_c
        n_c = R.T @ n
        A = n_c[0] / (cam.fx * d_c)
        B = n_c[1] / (cam.fy * d_c)
        C = (n_c[2] - n_c[0] * cam.cx / cam.fx - n_c[1] * cam.cy / cam.fy) / d_c
        idep = np.add.outer(
            (B * vs[v0:v1] + C).astype(np.float32), (A * us[u0:u1]).astype(np.float32)
        )
        best_roi = best[v0:v1, u0:u1]
        sel = idep > best_roi

        # homography: texture level-0 texel -> image pixel, then image ROI pixel -> texel
        # texel (level 0) -> plane metres, pixel-centre convention
        tau = scene.texel_size if q.texel_size is None else q.texel_size
        M = np.array([[tau, 0.0, 0.5 * tau], [0.0, tau, 0.5 * tau], [0.0, 0.0, 1.0]])
        H_tex_to_img = (
            K @ np.column_stack([R.T @ q.axis_s, R.T @ q.axis_t, R.T @ (q.origin - c)]) @ M
        )
        shift = np.array([[1.0, 0.0, u0], [0.0, 1.0, v0], [0.0, 0.0, 1.0]])
        H_roi_to_tex = np.linalg.inv(H_tex_to_img) @ shift
        H_roi_to_tex /= H_roi_to_tex[2, 2] if abs(H_roi_to_tex[2, 2]) > 1e-12 else 1.0

        if q.bounded:
            th, tw = q.pyramid[0].shape
            cover = np.full((th, tw), 255, np.uint8) if q.mask is None else q.mask
            inside = cv2.warpPerspective(
                cover,
                H_roi_to_tex,
                (w_roi, h_roi),
                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            sel &= inside > 0
        if not sel.any():
            continue
        np.copyto(best_roi, idep, where=sel)
        if labels is not None:
            labels[v0:v1, u0:u1][sel] = label
        if image is None:
            continue
        val = _sample_mipmapped(q.pyramid, H_roi_to_tex, w_roi, h_roi)
        np.copyto(image[v0:v1, u0:u1], val, where=sel)
    return image, best


def _lod_map(H_roi_to_tex: FloatArray, w_roi: int, h_roi: int) -> NDArray[np.float32]:
    """(h_roi, w_roi) float32 mip level from the homography's Jacobian (texels per pixel)."""
    gw = max(1, -(-w_roi // _LOD_STEP))
    gh = max(1, -(-h_roi // _LOD_STEP))
    gu = (np.arange(gw) + 0.5) * (w_roi / gw) - 0.5
    gv = (np.arange(gh) + 0.5) * (h_roi / gh) - 0.5
    u, v = np.meshgrid(gu, gv)
    h = H_roi_to_tex
    w = h[2, 0] * u + h[2, 1] * v + h[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (h[0, 0] * u + h[0, 1] * v + h[0, 2]) / w
        t = (h[1, 0] * u + h[1, 1] * v + h[1, 2]) / w
        dsdu, dsdv = (h[0, 0] - s * h[2, 0]) / w, (h[0, 1] - s * h[2, 1]) / w
        dtdu, dtdv = (h[1, 0] - t * h[2, 0]) / w, (h[1, 1] - t * h[2, 1]) / w
        # singular values of the 2x2 Jacobian: major/minor texel footprint of one pixel
        a2 = dsdu**2 + dtdu**2 + dsdv**2 + dtdv**2
        det = np.abs(dsdu * dtdv - dsdv * dtdu)
        disc = np.sqrt(np.maximum(a2 * a2 - 4 * det * det, 0.0))
        major = np.sqrt(np.maximum((a2 + disc) / 2, 1e-12))
        minor = np.sqrt(np.maximum((a2 - disc) / 2, 1e-12))
        # geometric-mean footprint, but never minify the major axis by more than 2x
        lod = np.maximum(np.log2(np.sqrt(major * minor)), np.log2(major) - 1.0)
    lod = np.nan_to_num(lod, nan=0.0, posinf=20.0, neginf=0.0).astype(np.float32)
    if lod.shape != (h_roi, w_roi):
        lod = cv2.resize(lod, (w_roi, h_roi), interpolation=cv2.INTER_LINEAR)
    return lod


def _sample_mipmapped(
    pyramid: tuple[NDArray[np.uint8], ...], H_roi_to_tex: FloatArray, w_roi: int, h_roi: int
) -> NDArray[np.float32]:
    """(h_roi, w_roi) float32 trilinear mip-mapped texture lookup through the homography.

    Each level is warped only over the bounding box of the pixels that give it a weight.
    """
    lod = np.clip(_lod_map(H_roi_to_tex, w_roi, h_roi), 0.0, len(pyramid) - 1.0)
    lo, hi = int(np.floor(lod.min())), int(np.ceil(lod.max()))
    if lo == hi:
        scale = np.diag([0.5**lo, 0.5**lo, 1.0])
        return cv2.warpPerspective(
            pyramid[lo],
            scale @ H_roi_to_tex,
            (w_roi, h_roi),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT_101,
        ).astype(np.float32)
    out = np.zeros((h_roi, w_roi), np.float32)
    for level in range(lo, hi + 1):
        weight = np.maximum(np.float32(0.0), 1.0 - np.abs(lod - np.float32(level)))
        rows = np.flatnonzero(weight.any(axis=1))
        cols = np.flatnonzero(weight.any(axis=0))
        if rows.size == 0:
            continue
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        shift = np.array([[1.0, 0.0, c0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])
        scale = np.diag([0.5**level, 0.5**level, 1.0])
        warped = cv2.warpPerspective(
            pyramid[level],
            scale @ H_roi_to_tex @ shift,
            (int(c1 - c0), int(r1 - r0)),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT_101,
        )
        out[r0:r1, c0:c1] += weight[r0:r1, c0:c1] * warped
    return out
