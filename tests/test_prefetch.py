"""Frames decoded ahead in a thread (vslam.pipeline.prefetch) and the pipeline's use of it."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from conftest import SAMPLE

from vslam.config import ConfigError
from vslam.frames import StereoFrame
from vslam.io import FolderSequence, SequenceError
from vslam.pipeline.pipeline import Pipeline, PipelineConfig
from vslam.pipeline.prefetch import Prefetcher


class Source:
    """Counts what was read, optionally fails at one item, optionally slow."""

    def __init__(self, n: int, fail_at: int | None = None, delay_s: float = 0.0) -> None:
        self.n, self.fail_at, self.delay_s = n, fail_at, delay_s
        self.read = 0
        self.threads: set[str] = set()

    def __iter__(self) -> Iterator[int]:
        for i in range(self.n):
            self.threads.add(threading.current_thread().name)
            if i == self.fail_at:
                raise SequenceError(f"frame {i}: corrupt image")
            time.sleep(self.delay_s)
            self.read += 1
            yield i


def test_items_come_in_order_from_another_thread() -> None:
    src = Source(50)
    with Prefetcher(src, depth=3) as items:
        assert list(items) == list(range(50))
    assert src.threads == {"vslam-prefetch"}


def test_the_reader_stays_a_bounded_few_items_ahead() -> None:
    src = Source(100)
    with Prefetcher(src, depth=3) as items:
        assert next(items) == 0
        deadline = time.monotonic() + 30
        while src.read < 1 + 3 and time.monotonic() < deadline:  # the reader fills the queue
            time.sleep(0.01)
        assert src.read >= 1 + 3
        # ... then waits: give it time to overrun the bound, if it would (reads are instant).
        time.sleep(0.1)
        assert src.read <= 1 + 3 + 1  # the one taken, the queue, the one in hand


def test_a_source_error_is_raised_in_the_caller_after_the_frames_before_it() -> None:
    got = []
    with pytest.raises(SequenceError, match="frame 7: corrupt image"):
        with Prefetcher(Source(20, fail_at=7), depth=2) as items:
            for i in items:
                got.append(i)
    assert got == list(range(7))


def test_closing_early_stops_the_reader() -> None:
    src = Source(1000, delay_s=0.001)
    reader = Prefetcher(src, depth=2)
    assert next(reader) == 0
    reader.close()
    assert not reader.alive and src.read < 10
    with pytest.raises(StopIteration):
        next(reader)
    with pytest.raises(ValueError, match="depth"):
        Prefetcher(src, depth=0)


@pytest.fixture(scope="module")
def sample() -> FolderSequence:
    return FolderSequence(SAMPLE)


def test_pipeline_results_are_the_same_with_and_without_prefetch(sample: FolderSequence) -> None:
    config = PipelineConfig.preset("synthetic")
    ahead = Pipeline(sample.camera, config).run(sample)
    inline = Pipeline(sample.camera, config.with_(prefetch_frames=0)).run(sample)
    np.testing.assert_array_equal(ahead.world_from_cam, inline.world_from_cam)
    assert ahead.timings_ms["decode"] >= 0
    with pytest.raises(ConfigError, match="prefetch_frames"):
        config.with_(prefetch_frames=-1)


class BrokenSequence:
    """The sample with frame 12 unreadable, as a corrupt PNG would be."""

    def __init__(self, inner: FolderSequence) -> None:
        self.inner = inner

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self.inner)):
            if i == 12:
                raise SequenceError("frame 12: image_l/000012.png is not a PNG")
            yield self.inner.frame(i)


def test_a_bad_frame_stops_the_run_with_its_error_and_no_reader_left(
    sample: FolderSequence,
) -> None:
    pipeline = Pipeline(sample.camera, PipelineConfig.preset("synthetic"))
    before = {t.name for t in threading.enumerate()}
    with pytest.raises(SequenceError, match="frame 12"):
        pipeline.run(BrokenSequence(sample))
    assert len(pipeline.tracker.landmark_ids) > 0  # frames 0-11 were tracked
    assert "vslam-prefetch" not in {t.name for t in threading.enumerate()} - before


def test_stopping_a_run_stops_its_reader(sample: FolderSequence) -> None:
    pipeline = Pipeline(sample.camera, PipelineConfig.preset("synthetic"))
    seen = []
    result = pipeline.run(
        sample, should_stop=lambda: len(seen) >= 5, on_frame=lambda d, t: seen.append(d)
    )
    assert not result.complete and len(result.timestamps) == 5
    assert not any(t.name == "vslam-prefetch" for t in threading.enumerate())
