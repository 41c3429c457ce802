"""Hostile inputs for tests/test_service_hostile.py and tests/test_hostile_files.py: malformed
and bomb map.npz files made from a real one, YAML alias bombs, malformed PLY files."""

from __future__ import annotations

import io
import json
import struct
import zipfile
from pathlib import Path

import numpy as np

#: Rows of the `landmarks` entry of the decompression bomb: 256 MiB of float64 zeros, which
#: deflate to about 260 KB (the issue's 1 GiB bomb is the same file with 4 times the rows).
BOMB_ROWS = 11_184_810


def _entries(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {info.filename: zf.read(info) for info in zf.infolist()}


def _npy(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=allow_pickle)
    return buf.getvalue()


def _write(dest: Path, entries: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return dest


def with_meta(src: Path, dest: Path, **changes: object) -> Path:
    """`src` with its metadata fields replaced by `changes` (raw JSON text for `_raw`)."""
    entries = _entries(src)
    meta = json.loads(np.lib.format.read_array(io.BytesIO(entries["meta.npy"])).tobytes())
    raw = changes.pop("_raw", None)
    meta.update(changes)
    text = raw if isinstance(raw, str) else json.dumps(meta)
    entries["meta.npy"] = _npy(np.frombuffer(text.encode(), dtype=np.uint8))
    return _write(dest, entries)


def with_entry(src: Path, dest: Path, name: str, data: bytes) -> Path:
    entries = _entries(src)
    entries[f"{name}.npy"] = data
    return _write(dest, entries)


def object_array_map(src: Path, dest: Path) -> Path:
    """`statuses` as a pickled object array."""
    statuses = np.asarray(["ok", 1, None], dtype=object)
    return with_entry(src, dest, "statuses", _npy(statuses, allow_pickle=True))


def lying_shape_map(src: Path, dest: Path) -> Path:
    """`landmarks` whose header declares 10**10 rows over the real data."""
    entries = _entries(src)
    real = np.lib.format.read_array(io.BytesIO(entries["landmarks.npy"]))
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": (10**10, 3)}
    )
    entries["landmarks.npy"] = buf.getvalue() + real.astype("<f8").tobytes()
    return _write(dest, entries)


def bomb_map(src: Path, dest: Path, rows: int = BOMB_ROWS) -> Path:
    """`src` whose `landmarks` entry is `rows` x 3 float64 zeros, deflated (streamed: the
    bomb is never held in memory here)."""
    entries = _entries(src)
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            if name != "landmarks.npy":
                zf.writestr(name, data)
        with zf.open("landmarks.npy", "w", force_zip64=True) as out:
            np.lib.format.write_array_header_1_0(
                out, {"descr": "<f8", "fortran_order": False, "shape": (rows, 3)}
            )
            chunk = bytes(1 << 22)
            left = rows * 24
            while left:
                n = min(left, len(chunk))
                out.write(chunk[:n])
                left -= n
    return dest


def _patch_member(data: bytearray, member: str, local_offset: int, central_offset: int, value):
    """Set a 2-byte field of `member`'s local header and central directory record."""
    with zipfile.ZipFile(io.BytesIO(bytes(data))) as zf:
        info = zf.getinfo(member)
    struct.pack_into("<H", data, info.header_offset + local_offset, value(info, "local"))
    name = member.encode()
    start = 0
    while (at := data.find(b"PK\x01\x02", start)) >= 0:
        n = struct.unpack_from("<H", data, at + 28)[0]
        if data[at + 46 : at + 46 + n] == name:
            struct.pack_into("<H", data, at + central_offset, value(info, "central"))
            return
        start = at + 4
    raise AssertionError(f"no central record for {member}")


def encrypted_map(src: Path, dest: Path) -> Path:
    """`src` whose `landmarks` entry is flagged encrypted (general purpose bit 0)."""
    data = bytearray(src.read_bytes())
    _patch_member(data, "landmarks.npy", 6, 8, lambda info, _: info.flag_bits | 0x1)
    dest.write_bytes(bytes(data))
    return dest


def unknown_method_map(src: Path, dest: Path) -> Path:
    """`src` whose `landmarks` entry claims compression method 99 (AE-x, not supported)."""
    data = bytearray(src.read_bytes())
    _patch_member(data, "landmarks.npy", 8, 10, lambda info, _: 99)
    dest.write_bytes(bytes(data))
    return dest


def hostile_maps(src: Path, folder: Path) -> dict[str, Path]:
    """Every malformed variant of the real map `src` (not the bomb), by name."""
    folder.mkdir(parents=True, exist_ok=True)
    deep = "[" * 100_000 + "]" * 100_000
    return {
        "encrypted": encrypted_map(src, folder / "encrypted.npz"),
        "unknown_method": unknown_method_map(src, folder / "unknown_method.npz"),
        "object_array": object_array_map(src, folder / "object_array.npz"),
        "declared_shape": lying_shape_map(src, folder / "declared_shape.npz"),
        "fps_string": with_meta(src, folder / "fps_string.npz", fps="fast"),
        "timings_list": with_meta(src, folder / "timings_list.npz", timings_ms=[1, 2]),
        "timings_strings": with_meta(src, folder / "timings_str.npz", timings_ms={"a": "1"}),
        "extra_string": with_meta(src, folder / "extra_string.npz", extra="str"),
        "meta_deep": with_meta(src, folder / "meta_deep.npz", _raw=deep),
        "meta_deep_valid": with_meta(
            src, folder / "meta_deep_valid.npz", extra={"x": json.loads("[" * 40 + "]" * 40)}
        ),
    }


# ---------------------------------------------------------------------------- YAML
def yaml_bomb(levels: int = 8, width: int = 9, key: str = "fx") -> str:
    """A billion-laughs YAML document whose `key` expands to width**levels strings."""
    lines = ["a0: &a0 [" + ", ".join(['"lol"'] * width) + "]"]
    for i in range(1, levels + 1):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * width) + "]")
    lines.append(f"{key}: *a{levels}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- PLY
def ply_text(count: str, rows: list[str]) -> str:
    return (
        "ply\nformat ascii 1.0\n"
        f"element vertex {count}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "end_header\n" + "".join(r + "\n" for r in rows)
    )
