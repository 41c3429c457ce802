"""iSAM2 bundle-adjustment back end."""

from vslam.backend.batch import batch_optimize
from vslam.backend.config import BackendConfig
from vslam.backend.isam2 import Isam2Backend, UndeterminedPoseError, UpdateReport

__all__ = [
    "BackendConfig",
    "Isam2Backend",
    "UndeterminedPoseError",
    "UpdateReport",
    "batch_optimize",
]
