"""Draws the moving objects of a `MapModel`: their points in one colour per object id, and per
object a translucent box (its world extent, at its centroid) labelled with its id and speed.

Nodes live under MOVERS_NODE; an object's box and label are created when its id first shows,
moved in place while it stays and removed when the model no longer shows it. Not thread-safe:
`SceneDrawer` calls it under the viewer's publish lock.
"""

from __future__ import annotations

import numpy as np
import viser

from vslam.frontend.mover_tracks import MovingObject
from vslam.viewer.model import MapModel
from vslam.viewer.points import mover_color

__all__ = ["MOVERS_NODE", "MoverDrawer", "mover_label", "mover_node_name"]

MOVERS_NODE = "/moving_objects"
#: Smallest box side drawn, metres (a flat or single-point object still shows a box).
MIN_BOX_M = 0.05
BOX_OPACITY = 0.35


def mover_node_name(object_id: int) -> str:
    """Scene-node name of moving object `object_id`'s box (its label is `<name>/label`)."""
    return f"{MOVERS_NODE}/object_{int(object_id):06d}"


def mover_label(obj: MovingObject) -> str:
    """The label text of an object: its id and speed (m/s)."""
    speed = float(np.linalg.norm(np.asarray(obj.velocity, dtype=np.float64)))
    return f"object {int(obj.object_id)}: {speed:.1f} m/s"


class MoverDrawer:
    """The moving-object nodes of one viewer.

    Args:
        server: the viser server to draw in.
        model: the map state whose `moving_objects()` are drawn.
        point_size: size of the objects' points, metres.
    """

    def __init__(self, server: viser.ViserServer, model: MapModel, point_size: float) -> None:
        self.server = server
        self._model = model
        self.point_size = point_size
        self.points: viser.PointCloudHandle | None = None
        self.boxes: dict[int, viser.BoxHandle] = {}
        self.labels: dict[int, viser.LabelHandle] = {}
        self._seen = -1

    def draw(self, up: np.ndarray) -> None:
        """Bring the nodes up to date with the model's moving objects (when they changed).

        Args:
            up: (3,) unit up direction of the world (labels sit above their box).
        """
        if self._seen == self._model.movers_version:
            return
        self._seen = self._model.movers_version
        objects = {int(o.object_id): o for o in self._model.moving_objects()}
        for oid in [k for k in self.boxes if k not in objects]:
            self.labels.pop(oid).remove()
            self.boxes.pop(oid).remove()
        for oid, obj in sorted(objects.items()):
            self._draw_box(oid, obj, np.asarray(up, dtype=np.float64))
        self._draw_points(list(objects.values()))

    def _draw_box(self, oid: int, obj: MovingObject, up: np.ndarray) -> None:
        dims = np.maximum(np.asarray(obj.extent, dtype=np.float64), MIN_BOX_M)
        centroid = np.asarray(obj.centroid, dtype=np.float64)
        above = up * (0.5 * float(np.abs(dims @ up)) + MIN_BOX_M)  # in the box's (world) axes
        box = self.boxes.get(oid)
        if box is None:
            name = mover_node_name(oid)
            self.boxes[oid] = self.server.scene.add_box(
                name,
                color=mover_color(oid),
                dimensions=tuple(dims.tolist()),
                opacity=BOX_OPACITY,
                position=centroid,
                cast_shadow=False,
                receive_shadow=False,
            )
            self.labels[oid] = self.server.scene.add_label(
                f"{name}/label", mover_label(obj), position=above
            )
            return
        box.position = centroid
        box.dimensions = tuple(dims.tolist())
        label = self.labels[oid]
        label.text = mover_label(obj)
        label.position = above

    def _draw_points(self, objects: list[MovingObject]) -> None:
        clouds = [np.asarray(o.points, dtype=np.float64).reshape(-1, 3) for o in objects]
        colors = [
            np.tile(np.array(mover_color(int(o.object_id)), np.uint8), (len(c), 1))
            for o, c in zip(objects, clouds, strict=True)
        ]
        pts = np.concatenate([np.zeros((0, 3)), *clouds]).astype(np.float32)
        rgb = np.concatenate([np.zeros((0, 3), np.uint8), *colors])
        finite = np.isfinite(pts).all(axis=1)
        pts, rgb = pts[finite], rgb[finite]
        if self.points is None:
            if not len(pts):
                return
            self.points = self.server.scene.add_point_cloud(
                f"{MOVERS_NODE}/points",
                pts,
                rgb,
                point_size=self.point_size,
                point_shape="circle",
                precision="float32",
                point_shading="flat",
            )
            return
        self.points.visible = bool(len(pts))
        if len(pts):
            self.points.points = pts
            self.points.colors = rgb
