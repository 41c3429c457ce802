"""Exports other tools read: COLMAP models (via pycolmap), PLY point clouds, TUM / KITTI files.

    from vslam.export import export_run
    export_run("out/kitti", "colmap", "out/kitti_colmap")      # out/kitti_colmap/sparse/0/*.bin

`vslam.export.colmap_adapter` is the only module converting between vslam's arrays and
pycolmap's types (cam_from_world vs world_from_cam, pixel-centre conventions).
"""

from vslam.export.colmap import (
    DEFAULT_MAX_REPROJECTION_ERROR,
    ColmapExport,
    build_colmap_model,
    default_image_name,
    export_colmap,
)
from vslam.export.colmap_adapter import ColmapCamera, ColmapModel, read_model, write_model
from vslam.export.formats import (
    EXPORT_FORMATS,
    ExportError,
    export_kitti,
    export_ply,
    export_run,
    export_tum,
)

__all__ = [
    "DEFAULT_MAX_REPROJECTION_ERROR",
    "EXPORT_FORMATS",
    "ColmapCamera",
    "ColmapExport",
    "ColmapModel",
    "ExportError",
    "build_colmap_model",
    "default_image_name",
    "export_colmap",
    "export_kitti",
    "export_ply",
    "export_run",
    "export_tum",
    "read_model",
    "write_model",
]
