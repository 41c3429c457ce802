"""The one-line figure format the back-end benchmarks print: `name = value unit`."""

from __future__ import annotations


def summary(name: str, value: float, unit: str = "") -> None:
    """Print `name = value unit` (4 significant digits), flushed."""
    print(f"{name} = {value:.4g}{(' ' + unit) if unit else ''}", flush=True)


class Figures:
    """`name = value unit` lines (4 significant digits), printed as they come; those marked
    `summary` are printed again by `print_summary` at the end of a long benchmark."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def report(self, name: str, value: float | str, unit: str = "", summary: bool = False) -> None:
        text = value if isinstance(value, str) else f"{value:.4g}"
        line = f"{name} = {text}{(' ' + unit) if unit else ''}"
        print(line, flush=True)
        if summary:
            self.lines.append(line)

    def print_summary(self) -> None:
        print("\n# summary")
        for line in self.lines:
            print(line)
