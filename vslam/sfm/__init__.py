"""Structure from motion for monocular image sets via pycolmap (`vslam sfm`).

from vslam.sfm import run_sfm
summary = run_sfm("photos/", "out/sfm", matching="exhaustive", mapper="global")
summary["complete"], summary["registered_images"], summary["camera"]
"""

from vslam.io.intrinsics import KNOWN_PARAM_MODELS
from vslam.sfm.cameras import CAMERA_MODELS, CAMERA_MODES, INTRINSICS
from vslam.sfm.mapping import MAPPERS
from vslam.sfm.matching import MATCHING_MODES
from vslam.sfm.outputs import SFM_OUTPUT_FILES
from vslam.sfm.pipeline import SfmError, list_images, run_sfm
from vslam.sfm.progress import STAGES

__all__ = [
    "CAMERA_MODELS",
    "CAMERA_MODES",
    "INTRINSICS",
    "KNOWN_PARAM_MODELS",
    "MAPPERS",
    "MATCHING_MODES",
    "SFM_OUTPUT_FILES",
    "STAGES",
    "SfmError",
    "list_images",
    "run_sfm",
]
