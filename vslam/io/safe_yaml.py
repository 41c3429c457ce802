"""YAML calibration files read with limits that hold before any work is done.

A YAML file can name a node once (`&a`) and repeat it by reference (`*a`): nine references
per level over eight levels is a 700-byte file that expands to 10**8 values (a "billion
laughs" bomb). The composed document shares the repeated nodes, so reading it is cheap, but
anything that walks the values -- a message quoting one, a conversion to a list -- expands
it. `load_yaml` refuses such a file from the composed node graph, before any value is built:

* at most `MAX_ALIASES` references (`*name`) in the document;
* at most `MAX_EXPANDED_NODES` values once every reference is expanded (a recursive
  reference is refused too);
* at most `MAX_YAML_BYTES` of text.

Every refusal is a `SequenceError` naming the file, quoting at most `MAX_QUOTED` characters of
it (`quote`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node, SequenceNode

from vslam.io.errors import SequenceError

#: References (`*name`) a calibration file may hold.
MAX_ALIASES = 100
#: Values (scalars, lists, mappings) of the document with every reference expanded.
MAX_EXPANDED_NODES = 100_000
#: Largest calibration file read (real ones are a few KiB).
MAX_YAML_BYTES = 1 << 20
#: Characters of an input value an error message quotes at most.
MAX_QUOTED = 200


def quote(value: Any, limit: int = MAX_QUOTED) -> str:
    """`repr(value)` cut to `limit` characters (messages never echo a large input)."""
    try:
        text = repr(value)
    except (RecursionError, ValueError):  # a self-referencing or huge value
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _BudgetLoader(yaml.SafeLoader):
    """SafeLoader that counts references while composing the document."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self.aliases = 0

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        if self.check_event(yaml.AliasEvent):
            self.aliases += 1
            if self.aliases > MAX_ALIASES:
                raise _Refused(f"more than {MAX_ALIASES} YAML aliases (*name references)")
        return super().compose_node(parent, index)


class _Refused(Exception):
    """A document over a budget (turned into SequenceError by `load_yaml`)."""


def _expanded_size(root: Node) -> int:
    """Values in the document under `root` with every reference expanded; `_Refused` beyond
    `MAX_EXPANDED_NODES` or for a recursive reference. Shared nodes are sized once (memo)."""
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node: Node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise _Refused("a recursive YAML alias")
        active.add(key)
        total = 1
        if isinstance(node, SequenceNode):
            total += sum(size(child) for child in node.value)
        elif isinstance(node, MappingNode):
            total += sum(size(k) + size(v) for k, v in node.value)
        active.discard(key)
        if total > MAX_EXPANDED_NODES:
            raise _Refused(
                f"the YAML expands to more than {MAX_EXPANDED_NODES} values (an alias bomb?)"
            )
        sizes[key] = total
        return total

    return size(root)


def load_yaml(text: str, source: Path | str) -> Any:
    """Parse `text` (the content of the file `source`) as YAML within the budgets above.

    Raises:
        SequenceError: malformed YAML or a budget exceeded, naming `source`.
    """
    if len(text) > MAX_YAML_BYTES:
        raise SequenceError(
            f"{source}: calibration file of {len(text)} characters; the limit is {MAX_YAML_BYTES}"
        )
    loader = _BudgetLoader(text)
    try:
        root = loader.get_single_node()
        if root is None:
            return None
        _expanded_size(root)
        return loader.construct_document(root)
    except _Refused as exc:
        raise SequenceError(f"{source}: refused: {exc}") from None
    except yaml.YAMLError as exc:
        raise SequenceError(f"{source}: cannot parse calibration YAML ({str(exc)[:400]})") from None
    except RecursionError:
        raise SequenceError(f"{source}: cannot parse calibration YAML (nested too deep)") from None
    finally:
        loader.dispose()


def _read_text(path: Path) -> str:
    """The UTF-8 text of `path` (at most `MAX_YAML_BYTES`), or SequenceError."""
    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_YAML_BYTES + 1)
    except OSError as exc:
        raise SequenceError(f"{path}: cannot read calibration file ({exc})") from None
    if len(raw) > MAX_YAML_BYTES:
        raise SequenceError(f"{path}: calibration file over the {MAX_YAML_BYTES}-byte limit")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SequenceError(f"{path}: cannot read calibration file ({exc})") from None


def read_yaml_file(path: Path) -> Any:
    """`load_yaml` of the UTF-8 file `path` (read at most `MAX_YAML_BYTES` + 1 bytes).

    Raises:
        SequenceError: missing, unreadable, not UTF-8, too large, malformed or over a budget.
    """
    return load_yaml(_read_text(path), path)


def read_opencv_yaml(path: Path) -> dict[str, Any]:
    """The YAML mapping of a file OpenCV wrote (EuRoC's sensor.yaml, ORB-SLAM3 settings):
    its `%YAML:1.0` header and `!!opencv-matrix` tags dropped, then `load_yaml`.

    Raises:
        SequenceError: missing, unreadable, not UTF-8, too large, malformed, over a budget,
            or not a mapping.
    """
    if not path.is_file():
        raise SequenceError(f"{path}: the camera calibration file is missing")
    lines = _read_text(path).splitlines()
    text = "\n".join(line for line in lines if not line.lstrip().startswith("%YAML"))
    data = load_yaml(text.replace("!!opencv-matrix", ""), path)
    if not isinstance(data, dict):
        raise SequenceError(f"{path}: expected a YAML mapping")
    return data
