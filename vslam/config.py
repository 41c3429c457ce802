"""What every configuration of vslam shares: one error type, one copy method, one preset lookup.

Each configuration (`FrontendConfig`, `BackendConfig`, `PipelineConfig`, `ViewerConfig`,
`RenderConfig`) is a frozen dataclass validated on construction. An invalid value or an unknown
preset name raises `ConfigError` (a `ValueError`, so callers that validate user input can catch
either). `Config.with_(**changes)` is the one way to copy one with some fields changed (the copy is
validated again), and `lookup_preset` the one way to resolve a preset name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, Self, TypeVar

C = TypeVar("C")

#: The pipeline preset chosen for a sequence layout (`vslam.io.detect_layout`) when none is named,
#: by `vslam run` and by the service.
LAYOUT_PRESETS: Mapping[str, str] = {
    "kitti": "kitti",
    "kitti_raw": "kitti",
    "euroc": "euroc",
    "folder": "synthetic",
}


class ConfigError(ValueError):
    """A configuration value is invalid, or a preset name is unknown."""


class Config:
    """Base of the frozen configuration dataclasses (adds no fields)."""

    def with_(self, **changes: Any) -> Self:
        """A copy with some fields changed, validated again (raises `ConfigError`)."""
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


def lookup_preset(presets: Mapping[str, Callable[[], C]], name: str, kind: str) -> C:
    """A fresh config from the factory `presets[name]`; names are case-insensitive.

    Args:
        presets: lower-case preset name -> factory returning the config.
        name: the preset asked for.
        kind: what the presets configure ("front-end", "back-end", ...), for the message.
    Raises:
        ConfigError: `name` is not a preset; the message lists the known ones.
    """
    try:
        factory = presets[name.lower()]
    except KeyError:
        raise ConfigError(
            f"unknown {kind} preset {name!r}; choose one of {sorted(presets)}"
        ) from None
    return factory()


def layout_preset(layout: str) -> str:
    """The pipeline preset for a sequence layout (a key of LAYOUT_PRESETS); else "default"."""
    return LAYOUT_PRESETS.get(layout, "default")
