"""Binary PLY point clouds (float32 x, y, z and optional uchar red, green, blue)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vslam.io.errors import SequenceError
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

_PLY_TYPES: dict[str, str] = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def write_ply(
    path: str | Path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    double: bool = False,
) -> None:
    """Write a binary little-endian PLY point cloud.

    Args:
        path: output file (parent folders are created).
        points: (N, 3) float64 x, y, z, metres; must be finite (NaN/inf rows raise).
        colors: optional (N, 3) uint8 red, green, blue.
        double: store coordinates as float64 ('double') instead of float32 ('float');
            float32 keeps ~7 significant digits (about 0.1 mm at 1 km).
    Raises:
        ValueError: bad shapes/dtypes or non-finite points.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"points has {bad.size} non-finite row(s) (first: row {int(bad[0])}); "
            "filter them before writing, e.g. points[np.isfinite(points).all(axis=1)]"
        )
    ftype, fname = ("<f8", "double") if double else ("<f4", "float")
    fields: list[tuple[str, str]] = [("x", ftype), ("y", ftype), ("z", ftype)]
    props = [f"property {fname} {axis}" for axis in "xyz"]
    cols = None
    if colors is not None:
        cols = np.asarray(colors)
        if cols.shape != pts.shape:
            raise ValueError(f"colors must have shape {pts.shape}, got {cols.shape}")
        if cols.dtype != np.uint8:
            raise ValueError(f"colors must be uint8, got {cols.dtype}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += [f"property uchar {c}" for c in ("red", "green", "blue")]
    data = np.empty(pts.shape[0], dtype=np.dtype(fields))
    data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if cols is not None:
        data["red"], data["green"], data["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    header = "\n".join(
        [
            "ply",
            "format binary_little_endian 1.0",
            "comment written by vslam",
            f"element vertex {pts.shape[0]}",
            *props,
            "end_header",
        ]
    )
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("wb") as fh:
        fh.write(header.encode("ascii") + b"\n")
        fh.write(data.tobytes())
    logger.debug("wrote %d points to %s", pts.shape[0], p)


#: Most vertices a PLY file may declare (a billion: far beyond any map, and a header that
#: claims more is refused before any allocation).
MAX_PLY_VERTICES = 1_000_000_000


def _count(text: str, p: Path) -> int:
    """The vertex count of an `element vertex N` line: a whole number in [0, MAX]."""
    try:
        n = int(text)
    except ValueError:
        raise SequenceError(f"{p}: vertex count {text[:40]!r} is not a whole number") from None
    if not 0 <= n <= MAX_PLY_VERTICES:
        raise SequenceError(f"{p}: vertex count {n} is out of range [0, {MAX_PLY_VERTICES}]")
    return n


def _ascii_table(body: bytes, n: int, width: int, p: Path) -> FloatArray:
    """(n, width) values of an ascii PLY body; SequenceError naming the file and the line."""
    try:
        lines = body.decode("ascii").split("\n")
    except UnicodeDecodeError as exc:
        raise SequenceError(f"{p}: ascii PLY data holds a non-ascii byte at {exc.start}") from None
    rows = [r for r in lines if r.strip()][:n]
    if len(rows) < n:
        raise SequenceError(f"{p}: expected {n} vertices, found {len(rows)}")
    table = np.empty((n, width), dtype=np.float64)
    for i, row in enumerate(rows):
        values = row.split()
        if len(values) < width:
            raise SequenceError(
                f"{p}: vertex {i} has {len(values)} values, the header declares {width}"
            )
        try:
            table[i] = [float(v) for v in values[:width]]
        except ValueError:
            raise SequenceError(f"{p}: vertex {i} is not numbers: {row.strip()[:80]!r}") from None
    return table


def read_ply(path: str | Path) -> tuple[FloatArray, NDArray[np.uint8] | None]:
    """Read the vertex element of a PLY file (binary little/big endian or ascii).

    Returns:
        (points (N, 3) float64, colors (N, 3) uint8 or None when there is no red/green/blue).
    Raises:
        SequenceError: missing file, malformed header or truncated data.
    """
    p = Path(path)
    if not p.is_file():
        raise SequenceError(f"{p}: PLY file is missing")
    raw = p.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise SequenceError(f"{p}: not a PLY file (no 'ply' magic or 'end_header')")
    newline = raw.find(b"\n", end)
    if newline < 0:
        raise SequenceError(f"{p}: malformed PLY header (nothing after 'end_header')")
    body_start = newline + 1
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    n_vertices = None
    props: list[tuple[str, str]] = []
    current = None
    for line in header[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1] if len(tok) > 1 else None
        elif tok[0] == "element":
            if len(tok) != 3:
                raise SequenceError(f"{p}: malformed header line {line!r}")
            current = tok[1]
            if current == "vertex":
                if n_vertices is not None or props:
                    raise SequenceError(f"{p}: duplicate vertex element")
                n_vertices = _count(tok[2], p)
            elif n_vertices is None:
                raise SequenceError(f"{p}: the vertex element must come first")
        elif tok[0] == "property" and current == "vertex":
            if len(tok) != 3 or tok[1] == "list" or tok[1] not in _PLY_TYPES:
                raise SequenceError(f"{p}: unsupported vertex property {line!r}")
            props.append((tok[2], _PLY_TYPES[tok[1]]))
    if n_vertices is None:
        raise SequenceError(f"{p}: no vertex element")
    names = [name for name, _ in props]
    for axis in "xyz":
        if axis not in names:
            raise SequenceError(f"{p}: vertex element has no {axis!r} property")
    if fmt == "ascii":
        table = _ascii_table(raw[body_start:], n_vertices, len(props), p)
        columns = {name: table[:, i] for i, name in enumerate(names)}
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(name, order + t) for name, t in props])
        nbytes = dtype.itemsize * n_vertices
        if len(raw) - body_start < nbytes:
            raise SequenceError(
                f"{p}: truncated: {len(raw) - body_start} data bytes, expected {nbytes}"
            )
        data = np.frombuffer(raw, dtype=dtype, count=n_vertices, offset=body_start)
        columns = {name: data[name] for name in names}
    else:
        raise SequenceError(f"{p}: unsupported PLY format {fmt!r}")
    points = np.stack([columns[a].astype(np.float64) for a in "xyz"], axis=1)
    colors = None
    if all(c in columns for c in ("red", "green", "blue")):
        colors = np.stack([columns[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8)
    return points, colors
