"""Feeding a viewer from a run: left images from the frame iterator, events from the pipeline."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam.frames import StereoFrame, StereoSequence

ImageSink = Callable[[int, NDArray[np.uint8]], None]


class _SequenceTap:
    """A StereoSequence that hands each left image to `sink` as its frame is read."""

    def __init__(self, sequence: StereoSequence, sink: ImageSink) -> None:
        self._sequence = sequence
        self._sink = sink

    def __len__(self) -> int:
        return len(self._sequence)

    def __iter__(self) -> Iterator[StereoFrame]:
        for frame in self._sequence:
            self._sink(frame.index, frame.left)
            yield frame

    def __getattr__(self, name: str) -> Any:  # name, camera, timestamps, groundtruth, frame
        return getattr(self._sequence, name)


def _tap_iterable(frames: Iterable[StereoFrame], sink: ImageSink) -> Iterator[StereoFrame]:
    for frame in frames:
        sink(frame.index, frame.left)
        yield frame


def tap_images(
    frames: StereoSequence | Iterable[StereoFrame], viewer: Any
) -> StereoSequence | Iterator[StereoFrame]:
    """Wrap a sequence (or any frame iterable) so each left image also reaches the viewer.

    `viewer.on_frame_image(index, left)` is called just before the frame is yielded to the
    pipeline (it only stores a reference). A StereoSequence stays a StereoSequence (length,
    camera, ground truth), so the result can go to `run_sequence` / `Pipeline.run` directly.

    Args:
        frames: StereoSequence or iterable of StereoFrame.
        viewer: anything with `on_frame_image(index: int, left: (H, W) uint8)`.
    """
    sink: ImageSink = viewer.on_frame_image
    if isinstance(frames, StereoSequence):
        return _SequenceTap(frames, sink)  # type: ignore[return-value]
    return _tap_iterable(frames, sink)


def live_viewer(
    pipeline: Any,
    frames: StereoSequence | Iterable[StereoFrame],
    config: Any = None,
) -> tuple[Any, StereoSequence | Iterator[StereoFrame]]:
    """Start a viewer watching `pipeline` run over `frames`.

    Creates a `SlamViewer` for `pipeline.camera`, gives it the sequence's ground truth (when
    `frames` has one), subscribes it to the pipeline's events and wraps `frames` with
    `tap_images`. Run the pipeline on the returned frames, then (optionally)
    `viewer.show_result(result)`; `viewer.close()` when done.

    Args:
        pipeline: a `vslam.pipeline.Pipeline`.
        frames: StereoSequence or iterable of StereoFrame.
        config: ViewerConfig (default: 127.0.0.1:8080).
    Returns:
        (viewer, frames to feed the pipeline).
    """
    from vslam.viewer.viewer import SlamViewer

    viewer = SlamViewer(config, camera=pipeline.camera)
    groundtruth = getattr(frames, "groundtruth", None)
    if groundtruth is not None:
        viewer.set_ground_truth(groundtruth)
    viewer.attach(pipeline)
    return viewer, tap_images(frames, viewer)
