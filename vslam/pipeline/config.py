"""The pipeline's configuration: front end, back end, loops, and how they are glued (sync or
parallel back end, prefetch), with its named presets."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from vslam.backend import BackendConfig
from vslam.config import Config, ConfigError, lookup_preset
from vslam.frontend import FrontendConfig
from vslam.pipeline.loops import LoopConfig

__all__ = ["PRESETS", "PipelineConfig"]


@dataclass(frozen=True)
class PipelineConfig(Config):
    """Front end, back end and how they are glued.

    Attributes:
        frontend: front-end parameters.
        backend: iSAM2 parameters.
        use_backend: run iSAM2 on keyframes (False = visual odometry only).
        revise_window: after each back-end update, this many most recent keyframes are read back
            and pushed to the front end and the event subscribers (bounded cost per update).
        final_iterations: extra iSAM2 iterations when the run finishes.
        loops: place recognition, loop closure and relocalisation.
        prefetch_frames: frames `run` decodes ahead in a reader thread (0: decode in the
            calling thread); the time tracking still waits for a frame is the "decode" timing.
        localize_only: track in a reused map (`Pipeline(start_map=...)`) without adding
            keyframes to it.
        parallel: run the back end in its own process beside tracking (real time: tracking
            never waits for an update, and applies each correction when it arrives). False is
            sync mode: every keyframe is mapped before the next frame, deterministically.
            Visual odometry and localise-only runs are always sync (no back-end updates).
        backend_nice: parallel mode: the back-end process's niceness increment (0-19). 0 by
            default: a niced back end starves on a busy machine (it fell minutes behind beside
            two CPU-bound processes); `max_backend_lag` bounds the lag instead.
        max_backend_lag: parallel mode: with this many keyframes sent and not yet mapped, the
            back end is busy and tracking applies back-pressure: keyframes the motion alone
            asks for wait (up to twice their thresholds; `KeyframePolicy.busy_factor`), those
            tracking needs are made at once and mapped together in the next update.
            `realtime.keyframes_deferred` counts the waits. 0 (the default) turns it off:
            with today's map (landmarks seen by 1.6 keyframes) every keyframe counts, and
            on kitti_seqA there-and-back beside two CPU-bound processes a bound of 3 put the
            end 0.048-0.059 m off against 0.002-0.018 m without.
    """

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    use_backend: bool = True
    revise_window: int = 10
    final_iterations: int = 3
    loops: LoopConfig = field(default_factory=LoopConfig)
    localize_only: bool = False
    prefetch_frames: int = 3
    parallel: bool = False
    backend_nice: int = 0
    max_backend_lag: int = 0

    def __post_init__(self) -> None:
        if self.revise_window < 1:
            raise ConfigError(f"revise_window must be >= 1 keyframe, got {self.revise_window}")
        if self.prefetch_frames < 0:
            raise ConfigError(f"prefetch_frames must be >= 0, got {self.prefetch_frames}")
        if self.max_backend_lag < 0:
            raise ConfigError(f"max_backend_lag must be >= 0 keyframes, got {self.max_backend_lag}")
        if not 0 <= self.backend_nice <= 19:
            raise ConfigError(f"backend_nice must be in 0..19, got {self.backend_nice}")
        if self.final_iterations < 0:
            raise ConfigError(f"final_iterations must be >= 0, got {self.final_iterations}")

    @classmethod
    def preset(cls, name: str) -> PipelineConfig:
        """The named preset: a key of :data:`PRESETS` ('kitti', 'kitti_accurate', 'euroc', ...).

        'kitti' is tuned for real time on KITTI; 'kitti_accurate' detects more features and
        keyframes at a higher cost per frame (README's benchmarks compare the two).

        Raises:
            ConfigError: `name` is not a preset.
        """
        return lookup_preset(PRESETS, name, "pipeline")


def _preset(frontend: str, backend: str) -> Callable[[], PipelineConfig]:
    """A factory for the pipeline preset made of those front-end and back-end presets."""
    return lambda: PipelineConfig(
        frontend=FrontendConfig.preset(frontend), backend=BackendConfig.preset(backend)
    )


PRESETS: dict[str, Callable[[], PipelineConfig]] = {
    "kitti": _preset("kitti_fast", "kitti"),
    "kitti_accurate": _preset("kitti", "default"),
    "euroc": _preset("euroc", "euroc"),
    "synthetic": _preset("synthetic", "default"),
    "default": _preset("default", "default"),
}
"""Preset name -> factory returning the :class:`PipelineConfig`."""
