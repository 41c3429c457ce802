"""Type checks of a map file's metadata (the `meta` JSON entry of `vslam.mapio`): a map
written by hand or by an attacker gets a `MapFormatError` naming the field, never a
TypeError or AttributeError from the code that reads it."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from vslam.map.codec import MapFormatError

#: Types of the metadata fields `load_map` uses (absent or null is allowed for every one).
_META_TYPES: dict[str, tuple[type, ...]] = {
    "camera": (dict,),
    "config": (dict,),
    "config_source": (str,),
    "vslam_version": (str,),
    "created_utc": (str,),
    "complete": (bool,),
    "fps": (int, float),
    "tracking_fps": (int, float),
    "timings_ms": (dict,),
    "descriptors": (dict,),
    "counts": (dict,),
    "slam_map": (dict,),
    "extra": (dict,),
}
#: Nesting of the metadata JSON allowed at most (a real one has 4 levels).
MAX_META_DEPTH = 32


def _depth(value: Any) -> int:
    """Nesting depth of a JSON value, without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, level = stack.pop()
        deepest = max(deepest, level)
        if level > MAX_META_DEPTH:
            return level
        if isinstance(item, dict):
            stack.extend((v, level + 1) for v in item.values())
        elif isinstance(item, list):
            stack.extend((v, level + 1) for v in item)
    return deepest


def check_meta(meta: dict[str, Any], p: Path) -> None:
    """MapFormatError naming the field unless the metadata fields have the types `save_map`
    writes (numbers finite, timings a mapping of names to numbers) and nest at most
    `MAX_META_DEPTH` deep."""
    if _depth(meta) > MAX_META_DEPTH:
        raise MapFormatError(f"{p}: metadata nests more than {MAX_META_DEPTH} levels deep")
    for key, types in _META_TYPES.items():
        value = meta.get(key)
        if value is None:
            continue
        bad = not isinstance(value, types) or (isinstance(value, bool) and bool not in types)
        if bad:
            wanted = " or ".join(t.__name__ for t in types)
            raise MapFormatError(
                f"{p}: metadata field {key!r} must be {wanted}, got {type(value).__name__}"
            )
    for key in ("fps", "tracking_fps"):
        rate = meta.get(key)
        if rate is not None and not math.isfinite(rate):
            raise MapFormatError(f"{p}: metadata field {key!r} must be finite")
    for name, value in (meta.get("timings_ms") or {}).items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise MapFormatError(
                f"{p}: metadata timings_ms[{name[:40]!r}] must be a number, "
                f"got {type(value).__name__}"
            )
