"""iSAM2 bundle-adjustment back end.

The parts, in the order data flows through them:
- `graph`: variable keys, noise models, factors, iSAM2 parameters (the GTSAM building blocks);
- `keyframes`, `landmarks`: keyframe and landmark book-keeping, gating and creation;
- `solver`: iSAM2 / fixed-lag / batch LM behind one interface, numerical failures as SolverError;
- `culling`: chi-square outlier removal that keeps every variable determined;
- `recovery`: the one rebuild fallback when GTSAM meets an indeterminate system;
- `fusion`, `loops`, `pose_graph`: loop closure (landmark fusion, loop factors, and the Pose3
  graph route for large corrections);
- `isam2`: `Isam2Backend`, the facade the pipeline uses.
"""

from vslam.backend.config import BackendConfig
from vslam.backend.isam2 import Isam2Backend
from vslam.backend.pose_graph import PoseEdge, PoseGraphReport, optimize_pose_graph
from vslam.backend.reports import BackendStats, UndeterminedPoseError, UpdateReport
from vslam.backend.solver import SolverError, batch_optimize

__all__ = [
    "BackendConfig",
    "BackendStats",
    "Isam2Backend",
    "PoseEdge",
    "PoseGraphReport",
    "SolverError",
    "UndeterminedPoseError",
    "UpdateReport",
    "batch_optimize",
    "optimize_pose_graph",
]
