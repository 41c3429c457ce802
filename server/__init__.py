"""The vslam HTTP service: batch jobs over REST, live stereo sessions over WebSocket.

Run it with `vslam serve` (see the README's "Service" section) or build the ASGI app yourself::

    from server import Settings, create_app
    app = create_app(Settings(data_dir="/var/lib/vslam", workers=2))

Imports are lazy: the worker processes import `server.workers` without loading FastAPI.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

# Decompression-bomb guard for every image the service and its worker processes decode (a tiny
# PNG can declare gigapixels). OpenCV reads it when cv2 is first imported, so it is set here,
# before anything of the service imports cv2; workers inherit it. 2**26 px = 67 megapixels.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(1 << 26))

_EXPORTS = {
    "Settings": "server.settings",
    "create_app": "server.app",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'server' has no attribute {name!r}")
