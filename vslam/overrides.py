"""`vslam run --config FILE.yaml`: a preset, a camera and parameter overrides in one file.

    preset: kitti                 # optional; --preset wins over it
    camera:                       # optional: the rectified camera, replacing the sequence's
      fx: 718.856                 #   fx, fy, cx, cy (px), baseline (m)[, width, height]
      fy: 718.856
      cx: 607.19
      cy: 185.22
      baseline: 0.5372
    # or:  camera: orbslam3_kitti.yaml   (an ORB-SLAM3 / stella_vslam settings file or a KITTI
    #                                     calib.txt, relative to this file)
    pipeline:                     # optional: PipelineConfig fields, nested as the dataclasses
      use_backend: true
      frontend: {max_features: 1500, fast_threshold: 15}
      backend: {...}

A whole ORB-SLAM3 or stella_vslam settings file is accepted as it is (only its camera is read,
`vslam.io.settings`). Every key is checked: an unknown one, or a value of the wrong type, is a
`ConfigError` naming its dotted path and, for an unknown key, the valid ones.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vslam.config import Config, ConfigError

__all__ = ["RunConfigFile", "apply_overrides", "read_config_file"]

_TOP_KEYS = ("preset", "camera", "pipeline")


@dataclass(frozen=True)
class RunConfigFile:
    """What a `--config` file holds.

    Attributes:
        path: the file.
        preset: pipeline preset name, or None.
        camera: a camera mapping (fx, fy, cx, cy, baseline[, width, height]), a camera file
            path (`vslam.io.settings.read_camera_file`), or None.
        pipeline: nested PipelineConfig overrides ({} for none).
    """

    path: Path
    preset: str | None = None
    camera: dict[str, Any] | Path | None = None
    pipeline: dict[str, Any] = field(default_factory=dict)

    def read_camera(self, size: tuple[int, int]):  # noqa: ANN201 (StereoCamera | None)
        """The file's camera for images of `size` (width, height) px, or None; raises
        SequenceError naming the file and key."""
        from vslam.io.settings import camera_from_mapping, read_camera_file

        if self.camera is None:
            return None
        if isinstance(self.camera, Path):
            return read_camera_file(self.camera, size)
        return camera_from_mapping(self.camera, self.path, size)


def read_config_file(path: str | Path) -> RunConfigFile:
    """Parse a `--config` file (see the module docstring).

    Raises:
        SequenceError: the file is missing or not YAML (from `vslam.io.settings`).
        ConfigError: a key is unknown or a value has the wrong type.
    """
    from vslam.io.settings import read_settings_yaml

    p = Path(path)
    data = read_settings_yaml(p)
    if isinstance(data.get("Camera"), dict) or any(
        str(k).startswith(("Camera.", "Camera1.")) for k in data
    ):
        return RunConfigFile(p, camera=data)  # an ORB-SLAM3 / stella_vslam settings file
    unknown = [k for k in data if k not in _TOP_KEYS]
    if unknown:
        raise ConfigError(
            f"{p}: unknown key(s) {', '.join(map(str, unknown))}; a config file has "
            f"{', '.join(_TOP_KEYS)} (or is an ORB-SLAM3 / stella_vslam settings file)"
        )
    preset = data.get("preset")
    if preset is not None and not isinstance(preset, str):
        raise ConfigError(f"{p}: preset must be a name, got {preset!r}")
    camera = data.get("camera")
    if isinstance(camera, str):
        camera = (p.parent / camera) if not Path(camera).is_absolute() else Path(camera)
    elif camera is not None and not isinstance(camera, dict):
        raise ConfigError(f"{p}: camera must be a mapping or a camera file, got {camera!r}")
    pipeline = data.get("pipeline") or {}
    if not isinstance(pipeline, dict):
        raise ConfigError(f"{p}: pipeline must be a mapping of PipelineConfig fields")
    return RunConfigFile(p, preset, camera, pipeline)


def _coerce(value: Any, current: Any, where: str) -> Any:
    """`value` as the type of the field's `current` value (int -> float and list -> tuple
    allowed); ConfigError otherwise."""
    if isinstance(current, bool) or isinstance(value, bool):
        if isinstance(current, bool) and isinstance(value, bool):
            return value
    elif isinstance(current, float) and isinstance(value, int | float):
        return float(value)
    elif isinstance(current, int) and isinstance(value, int):
        return value
    elif isinstance(current, str) and isinstance(value, str):
        return value
    elif isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    elif current is None:
        return value
    raise ConfigError(f"{where} must be {type(current).__name__}, got {value!r}")


def apply_overrides(config: Config, overrides: dict[str, Any], where: str = "pipeline") -> Config:
    """A copy of the frozen dataclass `config` with `overrides` applied, nested dataclasses
    recursively; ConfigError naming `where.key` for an unknown key or a wrong type (and
    whatever the config's own validation refuses)."""
    fields = {f.name for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        name = f"{where}.{key}"
        if key not in fields:
            raise ConfigError(f"unknown setting {name}; valid: {', '.join(sorted(fields))}")
        current = getattr(config, key)
        if dataclasses.is_dataclass(current) and isinstance(current, Config):
            if not isinstance(value, dict):
                raise ConfigError(f"{name} must be a mapping of its fields, got {value!r}")
            changes[key] = apply_overrides(current, value, name)
        else:
            changes[key] = _coerce(value, current, name)
    try:
        return config.with_(**changes)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
