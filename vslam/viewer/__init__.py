"""Browser 3D viewer (viser): live or replayed cameras, trajectory, landmarks, ground truth.

from vslam.viewer import SlamViewer, ViewerConfig, replay_viewer, tap_images

# live: subscribe to a pipeline, pass it the frames through tap_images
viewer = SlamViewer(ViewerConfig(port=8080), camera=seq.camera)
result = run_sequence(tap_images(seq, viewer), config, subscribers=[viewer.on_event])
viewer.show_result(result)

# finished run folder
viewer = replay_viewer("out/run", host="127.0.0.1", port=0)
print(viewer.url); ...; viewer.close()
"""

from vslam.viewer.config import ViewerConfig
from vslam.viewer.hooks import live_viewer, tap_images
from vslam.viewer.model import MapModel, RunStatus
from vslam.viewer.replay import RunRecord, read_run, replay_viewer
from vslam.viewer.scene import keyframe_node_name
from vslam.viewer.viewer import SlamViewer, ViewerStats

__all__ = [
    "MapModel",
    "RunRecord",
    "RunStatus",
    "SlamViewer",
    "ViewerConfig",
    "ViewerStats",
    "keyframe_node_name",
    "live_viewer",
    "read_run",
    "replay_viewer",
    "tap_images",
]
