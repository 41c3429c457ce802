"""vslam: stereo visual SLAM and structure from motion in Python.

Public API (imports are lazy so `import vslam` does no work)::

    from vslam import open_sequence, Pipeline, PipelineConfig, run_sequence
    seq = open_sequence("path/to/kitti_or_euroc_or_folder")
    result = run_sequence(seq, PipelineConfig.preset("kitti"))
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "PinholeCamera": "vslam.geometry",
    "StereoCamera": "vslam.geometry",
    "StereoFrame": "vslam.frames",
    "StereoSequence": "vslam.frames",
    "open_sequence": "vslam.io",
    "SequenceError": "vslam.io",
    "BackendConfig": "vslam.backend",
    "Isam2Backend": "vslam.backend",
    "UndeterminedPoseError": "vslam.backend",
    "FrontendConfig": "vslam.frontend",
    "StereoTracker": "vslam.frontend",
    "Pipeline": "vslam.pipeline",
    "PipelineConfig": "vslam.pipeline",
    "PipelineResult": "vslam.pipeline",
    "run_sequence": "vslam.pipeline",
    "write_outputs": "vslam.outputs",
    "ate": "vslam.eval",
    "evaluate": "vslam.eval",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'vslam' has no attribute {name!r}")
