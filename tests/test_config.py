"""The configurations share one error type, one copy method and one preset lookup (vslam.config)."""

from __future__ import annotations

import pytest

from vslam.backend import BackendConfig
from vslam.config import Config, ConfigError, layout_preset, lookup_preset
from vslam.frontend import FrontendConfig
from vslam.pipeline import PipelineConfig
from vslam.synthetic.render import RenderConfig
from vslam.viewer import ViewerConfig

CONFIGS: list[tuple[type[Config], dict[str, object]]] = [
    (FrontendConfig, {"klt_win": 8}),
    (BackendConfig, {"fixed_lag": 1}),
    (ViewerConfig, {"port": 70000}),
    (RenderConfig, {"width": 0}),
    (PipelineConfig, {"revise_window": 0}),
]


@pytest.mark.parametrize(("cls", "bad"), CONFIGS, ids=[c.__name__ for c, _ in CONFIGS])
def test_invalid_value_raises_config_error(cls: type[Config], bad: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        cls(**bad)
    with pytest.raises(ConfigError):  # the copy is validated again
        cls().with_(**bad)


@pytest.mark.parametrize(("cls", "bad"), CONFIGS, ids=[c.__name__ for c, _ in CONFIGS])
def test_with_copies_and_leaves_the_original(cls: type[Config], bad: dict[str, object]) -> None:
    base = cls()
    name = next(iter(bad))
    default = getattr(base, name)
    changed = {"klt_win": 11, "fixed_lag": 5, "port": 9000, "width": 320, "revise_window": 4}[name]
    copy = base.with_(**{name: changed})
    assert type(copy) is cls
    assert getattr(copy, name) == changed
    assert getattr(base, name) == default


@pytest.mark.parametrize("cls", [FrontendConfig, BackendConfig, PipelineConfig])
def test_presets_are_case_insensitive_and_unknown_ones_list_the_names(
    cls: type[FrontendConfig] | type[BackendConfig] | type[PipelineConfig],
) -> None:
    assert cls.preset("KITTI") == cls.preset("kitti")
    with pytest.raises(ConfigError, match=r"unknown .* preset 'nope'; choose one of \[.*'kitti'"):
        cls.preset("nope")


def test_lookup_preset_returns_a_fresh_config() -> None:
    calls: list[str] = []

    def make() -> ViewerConfig:
        calls.append("made")
        return ViewerConfig(port=1234)

    assert lookup_preset({"mine": make}, "Mine", "viewer").port == 1234
    assert calls == ["made"]
    with pytest.raises(ConfigError, match="unknown viewer preset 'other'; choose one of"):
        lookup_preset({"mine": make}, "other", "viewer")


def test_layout_preset() -> None:
    assert layout_preset("kitti") == "kitti"
    assert layout_preset("folder") == "synthetic"
    assert layout_preset("something else") == "default"
