"""The one place converting vslam conventions to viser's.

vslam poses are `world_from_cam` (4, 4) with OpenCV camera axes (x right, y down, z forward).
viser scene nodes take the same transform split into a unit quaternion `wxyz` (rotation to the
parent from the local frame) and a `position`, and its camera frustums follow the OpenCV axes
too, so a pose maps over without any axis flip. Images go to viser as (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math

import cv2
import numpy as np
import viser
from numpy.typing import NDArray
from viser import transforms as vtf

from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.types import FloatArray

log = logging.getLogger(__name__)


DEFAULT_FOV_RAD = math.radians(60.0)
DEFAULT_ASPECT = 4.0 / 3.0


def viser_pose(world_from_cam: np.ndarray) -> tuple[FloatArray, FloatArray]:
    """(wxyz (4,), position (3,) metres) of a world_from_cam (4, 4) pose for a viser node."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    wxyz = np.asarray(vtf.SO3.from_matrix(T[:3, :3]).wxyz, dtype=np.float64)
    return wxyz / np.linalg.norm(wxyz), T[:3, 3].copy()


def pose_from_viser(wxyz: np.ndarray, position: np.ndarray) -> FloatArray:
    """world_from_cam (4, 4) of a viser node's (wxyz, position); inverse of `viser_pose`."""
    T = np.eye(4)
    T[:3, :3] = vtf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    T[:3, 3] = np.asarray(position, dtype=np.float64)
    return T


def frustum_fov_aspect(camera: PinholeCamera | StereoCamera | None) -> tuple[float, float]:
    """(vertical field of view, radians; aspect width / height) of a viser camera frustum."""
    if camera is None:
        return DEFAULT_FOV_RAD, DEFAULT_ASPECT
    left = camera.left if isinstance(camera, StereoCamera) else camera
    if left.width <= 0 or left.height <= 0:
        return DEFAULT_FOV_RAD, DEFAULT_ASPECT
    return 2.0 * math.atan2(left.height / 2.0, left.fy), left.width / left.height


def camera_up(world_from_cam: np.ndarray) -> FloatArray:
    """Unit "up" direction (3,) in the world: the mean of the cameras' -y axes.

    Args:
        world_from_cam: (4, 4) or (N, 4, 4) poses.
    """
    T = np.asarray(world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
    up = -T[:, :3, 1].sum(axis=0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])


def chase_view(
    world_from_cam: np.ndarray, up: np.ndarray, distance: float
) -> tuple[FloatArray, FloatArray]:
    """(eye, look_at) (3,) metres of a browser camera behind and above a camera pose."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    forward = T[:3, 2] - np.dot(T[:3, 2], up) * up
    norm = np.linalg.norm(forward)
    forward = forward / norm if norm > 1e-9 else T[:3, 2]
    centre = T[:3, 3]
    return centre - distance * forward + 0.5 * distance * up, centre + 0.5 * distance * forward


def overview_view(
    positions: np.ndarray, forwards: np.ndarray, up: np.ndarray, min_radius: float
) -> tuple[FloatArray, FloatArray]:
    """(eye, look_at) (3,) metres of a browser camera that sees a whole trajectory.

    Args:
        positions: (N, 3) camera centres, metres. forwards: (N, 3) camera z axes.
        up: (3,) unit up direction. min_radius: smallest framing radius, metres.
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    up = np.asarray(up, dtype=np.float64)
    centre = p.mean(axis=0)
    radius = max(float(np.linalg.norm(p - centre, axis=1).max()), min_radius)
    fwd = np.asarray(forwards, dtype=np.float64).reshape(-1, 3).mean(axis=0)
    fwd = fwd - np.dot(fwd, up) * up
    if np.linalg.norm(fwd) < 1e-6:
        fwd = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    fwd = fwd / np.linalg.norm(fwd)
    look_at = centre + 0.5 * radius * fwd
    return look_at - 2.2 * radius * fwd + 1.6 * radius * up, look_at


def polyline_segments(points: np.ndarray, max_points: int) -> NDArray[np.float32]:
    """(M - 1, 2, 3) float32 segments joining consecutive points, decimated to <= max_points.

    The first and last points are always kept.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) > max_points:
        keep = np.unique(np.linspace(0, len(p) - 1, max_points).round().astype(np.int64))
        p = p[keep]
    return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)


def thumbnail_rgb(gray: np.ndarray, width: int) -> NDArray[np.uint8]:
    """(h, width, 3) uint8 RGB thumbnail of a (H, W) uint8 grey image (no upscaling)."""
    img = np.asarray(gray)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    h, w = img.shape[:2]
    if 0 < width < w:
        img = cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    return np.repeat(img[:, :, None], 3, axis=2).astype(np.uint8)


def start_server(host: str, port: int, label: str) -> viser.ViserServer:
    """A ViserServer bound to host:port, its banner kept off stdout, share tunnel disabled.

    viser prints its banner and "Server stopped" on stdout unconditionally; stdout belongs to
    the command line's results, so both are captured here and logged instead. A browser can ask
    the server to open a public share tunnel (a relay outside this machine); the viewer never
    wants that, so the handler of that request is removed.
    """
    banner = io.StringIO()
    with contextlib.redirect_stdout(banner):
        server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
    log.debug("viser: %s", banner.getvalue().strip())
    try:
        from viser import _messages

        server._websock_server.unregister_handler(_messages.ShareUrlRequest)
    except (AttributeError, AssertionError, ImportError):  # viser internals changed
        log.debug("could not disable viser's share-tunnel request handler")
    server.gui.configure_theme(show_share_button=False, control_width="medium")
    return server


def stop_server(server: viser.ViserServer) -> None:
    """Stop a server from `start_server` (its "Server stopped" line goes to the log)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        server.stop()
    log.debug("viser: %s", out.getvalue().strip())


def server_url(server: viser.ViserServer) -> str:
    """http://host:port/ of a running server (0.0.0.0 / :: shown as 127.0.0.1)."""
    host = server.get_host()
    if host in ("0.0.0.0", "", "::"):
        host = "127.0.0.1"
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{server.get_port()}/"
