"""The one-line figure format the back-end benchmarks print: `name = value unit`."""

from __future__ import annotations


def summary(name: str, value: float, unit: str = "") -> None:
    """Print `name = value unit` (4 significant digits), flushed."""
    print(f"{name} = {value:.4g}{(' ' + unit) if unit else ''}", flush=True)
