"""Limits on a NumPy `.npz` archive checked from its zip directory and `.npy` headers, before
any entry is read.

A 1.4 MB `.npz` can hold a deflated entry that inflates to 1 GiB, and `numpy.load` reads an
entry whole; a header can also declare a shape of 10**10 elements. `check_npz` reads only the
zip's central directory and the first bytes of each entry (its `.npy` header), and refuses:

* more than `NpzLimits.max_entries` entries (other members than `<name>.npy` arrays are
  counted and sized too, but their content is not looked at);
* encrypted entries, and compression methods other than stored and deflated;
* a total uncompressed size above `NpzLimits.max_uncompressed_bytes`;
* an entry larger than `NpzLimits.ratio_floor_bytes` that inflates more than
  `NpzLimits.max_ratio` times (real arrays of floats compress a few times at most);
* object (pickled) arrays, and headers whose shape and dtype do not add up to the entry's
  declared size (so the declared sizes bound what reading allocates).

Reading then inflates at most what the directory declared: `zipfile` checks every entry's
size and CRC as it reads.
"""

from __future__ import annotations

import math
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MIB = 1 << 20


class NpzLimitError(ValueError):
    """The archive breaks a limit, or its directory or headers are malformed."""


@dataclass(frozen=True)
class NpzLimits:
    """Budgets of one `.npz` archive (sizes in bytes)."""

    max_entries: int = 256
    max_uncompressed_bytes: int = 2048 * MIB
    max_ratio: float = 200.0
    ratio_floor_bytes: int = 16 * MIB
    max_header_bytes: int = 64 * 1024

    def __post_init__(self) -> None:
        if self.max_entries < 1 or self.max_uncompressed_bytes < 1 or self.max_ratio < 1:
            raise ValueError(f"NpzLimits must be positive, got {self}")


@dataclass(frozen=True)
class NpyEntry:
    """One entry as its directory record and `.npy` header declare it."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    file_size: int
    compress_size: int


def _header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, limits: NpzLimits) -> NpyEntry:
    """The `.npy` header of `info`, read from the first bytes of the entry."""
    try:
        with zf.open(info) as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(
                    fh, max_header_size=limits.max_header_bytes
                )
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(
                    fh, max_header_size=limits.max_header_bytes
                )
            else:
                raise NpzLimitError(f"entry {info.filename!r}: unknown .npy version {version}")
            offset = fh.tell()
    except NpzLimitError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        # read_magic / read_array_header raise ValueError for a malformed header.
        raise NpzLimitError(f"entry {info.filename!r}: malformed .npy header ({exc})") from None
    del fortran
    if dtype.hasobject:
        raise NpzLimitError(f"entry {info.filename!r} holds Python objects (pickled), refused")
    count = math.prod(shape)
    need = offset + count * dtype.itemsize
    if need != info.file_size:
        raise NpzLimitError(
            f"entry {info.filename!r}: its header declares shape {shape} of {dtype} "
            f"({count * dtype.itemsize} bytes) but the entry holds "
            f"{info.file_size - offset} bytes of data"
        )
    return NpyEntry(info.filename[:-4], tuple(shape), dtype, info.file_size, info.compress_size)


def check_npz(path: str | Path, limits: NpzLimits | None = None) -> dict[str, NpyEntry]:
    """Check the archive at `path` against `limits`; returns its `.npy` entries by array name.

    Raises:
        NpzLimitError: a limit or a malformed directory or header, with a message naming the
            entry (not the file: the caller adds it).
        zipfile.BadZipFile, OSError, EOFError: not a zip archive, unreadable, truncated.
    """
    limits = limits or NpzLimits()
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        if len(infos) > limits.max_entries:
            raise NpzLimitError(
                f"the archive holds {len(infos)} entries; the limit is {limits.max_entries}"
            )
        total = 0
        for info in infos:
            name = info.filename
            if len(name) > 256:
                raise NpzLimitError(f"entry {name[:80]!r}... has a name over 256 characters")
            if info.flag_bits & 0x1:
                raise NpzLimitError(f"entry {name!r} is encrypted")
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise NpzLimitError(
                    f"entry {name!r} uses compression method {info.compress_type} "
                    "(only stored and deflated are read)"
                )
            total += info.file_size
            if total > limits.max_uncompressed_bytes:
                raise NpzLimitError(
                    f"the entries inflate to more than {limits.max_uncompressed_bytes // MIB} "
                    "MiB; that is the limit"
                )
            ratio = info.file_size / max(1, info.compress_size)
            if info.file_size > limits.ratio_floor_bytes and ratio > limits.max_ratio:
                raise NpzLimitError(
                    f"entry {name!r} inflates {ratio:.0f} times ({info.compress_size} to "
                    f"{info.file_size} bytes; the limit is {limits.max_ratio:.0f} times): "
                    "a decompression bomb?"
                )
        names = [i.filename for i in infos]
        if len(set(names)) != len(names):
            raise NpzLimitError("the archive holds an entry twice")
        arrays = (i for i in infos if i.filename.endswith(".npy"))
        return {e.name: e for e in (_header(zf, info, limits) for info in arrays)}
