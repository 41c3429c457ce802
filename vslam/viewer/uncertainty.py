"""Keyframe pose uncertainty in the viewer: an ellipsoid per keyframe from the back end's
marginal covariance.

GTSAM's Pose3 covariance is in the tangent space at the pose, translation last and in the camera
frame (a perturbation d moves the centre by R d): the world-frame position covariance is
R S R^T, with S the lower-right 3x3 block. Its n-sigma ellipsoid (axes along the eigenvectors,
n sqrt(eigenvalue) long) is drawn around the keyframe's centre. Positions of a KITTI keyframe are
known to millimetres in a map tens of metres wide, so the ellipsoids are drawn magnified by a
factor the panel shows (and lets the user change); the panel also gives their true size.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from vslam.types import FloatArray
from vslam.viewer.viewer import SlamViewer

__all__ = [
    "UNCERTAINTY_NODE",
    "UncertaintyView",
    "ellipsoid_axes",
    "ellipsoid_mesh",
    "show_uncertainty",
]

UNCERTAINTY_NODE = "/uncertainty"
ELLIPSOID_RGB = (60, 90, 230)  # blue: apart from the trajectory, ground truth and keyframes
_RINGS, _SEGMENTS = 6, 12


def _unit_sphere() -> tuple[FloatArray, NDArray[np.int32]]:
    """(V, 3) vertices and (F, 3) triangles of a UV sphere of radius 1."""
    theta = np.linspace(0, np.pi, _RINGS + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, _SEGMENTS, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    vertices = np.vstack([[0, 0, 1], ring, [0, 0, -1]])
    faces = []
    north, south = 0, len(vertices) - 1
    for s in range(_SEGMENTS):
        n = (s + 1) % _SEGMENTS
        faces.append([north, 1 + s, 1 + n])
        last = 1 + (_RINGS - 2) * _SEGMENTS
        faces.append([south, last + n, last + s])
    for r in range(_RINGS - 2):
        for s in range(_SEGMENTS):
            n = (s + 1) % _SEGMENTS
            a, b = 1 + r * _SEGMENTS + s, 1 + r * _SEGMENTS + n
            c, d = a + _SEGMENTS, b + _SEGMENTS
            faces += [[a, c, b], [b, c, d]]
    return vertices.astype(np.float64), np.asarray(faces, dtype=np.int32)


def ellipsoid_axes(world_from_cam: FloatArray, covariance: FloatArray, sigma: float) -> FloatArray:
    """(3, 3) matrix A whose image of the unit sphere is the `sigma`-sigma position ellipsoid
    (metres, world frame) of a pose (4, 4) with marginal covariance (6, 6) in GTSAM's Pose3
    tangent (rotation first, translation in the camera frame)."""
    R = np.asarray(world_from_cam, dtype=np.float64)[:3, :3]
    cov = np.asarray(covariance, dtype=np.float64)[3:, 3:]
    world = R @ (0.5 * (cov + cov.T)) @ R.T
    values, vectors = np.linalg.eigh(world)
    return vectors * (sigma * np.sqrt(np.clip(values, 0.0, None)))


def ellipsoid_mesh(
    world_from_cam: FloatArray, covariances: FloatArray, sigma: float, magnify: float
) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """One mesh of K ellipsoids: (K V, 3) float32 vertices (world metres) and (K F, 3) int32
    triangles, for poses (K, 4, 4) with covariances (K, 6, 6), `sigma`-sigma, each axis
    `magnify` times its true length."""
    sphere, faces = _unit_sphere()
    parts, tris = [], []
    for k, (pose, cov) in enumerate(zip(world_from_cam, covariances, strict=True)):
        axes = magnify * ellipsoid_axes(pose, cov, sigma)
        parts.append(sphere @ axes.T + np.asarray(pose)[:3, 3])
        tris.append(faces + k * len(sphere))
    if not parts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    return np.vstack(parts).astype(np.float32), np.vstack(tris).astype(np.int32)


class UncertaintyView:
    """The keyframes' uncertainty ellipsoids in a viewer, with their panel ("Uncertainty":
    shown or not, the magnification, the true size).

    Args:
        viewer: the viewer (its keyframes drawn).
        world_from_cam: {frame index: (4, 4)} keyframe poses.
        covariances: {frame index: (6, 6)} their marginal covariances (keyframes without
            one are not drawn).
        sigma: ellipsoids at this many standard deviations.
    """

    def __init__(
        self,
        viewer: SlamViewer,
        world_from_cam: Mapping[int, FloatArray],
        covariances: Mapping[int, FloatArray],
        sigma: float = 3.0,
    ) -> None:
        frames = sorted(k for k in covariances if k in world_from_cam)
        if not frames:
            raise ValueError("no keyframe has both a pose and a covariance")
        self._viewer = viewer
        self.sigma = sigma
        self.frames = frames
        self._poses = np.stack([np.asarray(world_from_cam[k], dtype=np.float64) for k in frames])
        self._covs = np.stack([np.asarray(covariances[k], dtype=np.float64) for k in frames])
        major = np.array(
            [np.linalg.norm(ellipsoid_axes(p, c, sigma), axis=0).max() for p, c in self._zip()]
        )
        #: Median length of the ellipsoids' largest semi-axis, metres (true size).
        self.median_major_m = float(np.median(major))
        gui = viewer.server.gui
        with gui.add_folder("Uncertainty"):
            self.shown = gui.add_checkbox("Pose ellipsoids", initial_value=True)
            self.magnify = gui.add_number(
                "Magnified (x)", initial_value=self._auto_magnify(), min=1.0, step=1.0
            )
            gui.add_text(
                f"{sigma:g} sigma, true size",
                f"median {1e3 * self.median_major_m:.2f} mm",
                disabled=True,
            )
        self.handle = None
        self.draw()
        self.shown.on_update(lambda _: self.draw())
        self.magnify.on_update(lambda _: self.draw())

    def _zip(self) -> zip:
        return zip(self._poses, self._covs, strict=True)

    def _auto_magnify(self) -> float:
        """A power of ten that makes the median ellipsoid about a tenth of the trajectory's
        extent (at least 1: never shrunk)."""
        centres = self._poses[:, :3, 3]
        extent = float(np.ptp(centres, axis=0).max()) if len(centres) > 1 else 1.0
        if self.median_major_m <= 0:
            return 1.0
        return float(max(1.0, 10 ** np.floor(np.log10(0.1 * extent / self.median_major_m))))

    def draw(self) -> None:
        """(Re)draw the ellipsoids at the panel's magnification, or hide them."""
        vertices, faces = ellipsoid_mesh(
            self._poses, self._covs, self.sigma, float(self.magnify.value)
        )
        scene = self._viewer.server.scene
        self.handle = scene.add_mesh_simple(
            UNCERTAINTY_NODE,
            vertices,
            faces,
            color=ELLIPSOID_RGB,
            opacity=0.6,
            cast_shadow=False,
            receive_shadow=False,
            visible=bool(self.shown.value),
        )
        self._viewer.server.flush()


def show_uncertainty(
    viewer: SlamViewer,
    frame_indices: NDArray[np.int64],
    world_from_cam: FloatArray,
    keyframe_rows: NDArray[np.int64],
    covariances: Mapping[int, FloatArray],
) -> UncertaintyView | None:
    """Draw the ellipsoids of a run's keyframes (rows `keyframe_rows` (K,) of `frame_indices`
    (N,) and `world_from_cam` (N, 4, 4)) that have a covariance in `covariances` ({frame
    index: (6, 6)}); kept on `viewer.uncertainty`. None when no keyframe has one."""
    poses = {
        int(frame_indices[row]): world_from_cam[row] for row in np.asarray(keyframe_rows).tolist()
    }
    if not any(k in poses for k in covariances):
        return None
    viewer.uncertainty = UncertaintyView(viewer, poses, covariances)
    return viewer.uncertainty
