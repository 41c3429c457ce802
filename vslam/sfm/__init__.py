"""Structure from motion for monocular image sets via pycolmap (`vslam sfm`).

from vslam.sfm import run_sfm
summary = run_sfm("photos/", "out/sfm", matching="exhaustive")
summary["complete"], summary["registered_images"], summary["mean_reprojection_error_px"]
"""

from vslam.sfm.pipeline import (
    CAMERA_MODELS,
    CAMERA_MODES,
    MATCHING_MODES,
    SFM_OUTPUT_FILES,
    STAGES,
    SfmError,
    list_images,
    run_sfm,
)

__all__ = [
    "CAMERA_MODELS",
    "CAMERA_MODES",
    "MATCHING_MODES",
    "SFM_OUTPUT_FILES",
    "STAGES",
    "SfmError",
    "list_images",
    "run_sfm",
]
