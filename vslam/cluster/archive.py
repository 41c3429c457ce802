"""Folders as bytes, to ship a sequence to a Ray task and its results back through the
object store (no folder shared between nodes)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path, PurePosixPath


class ArchiveError(ValueError):
    """The bytes are not an archive `pack_folder` wrote (damaged, or a member escapes)."""


def pack_folder(folder: Path) -> bytes:
    """Every file under `folder` (subfolders too) as a zip, stored uncompressed: images are
    compressed already, and the object store moves bytes faster than deflate makes them."""
    folder = Path(folder)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                zf.write(path, arcname=path.relative_to(folder).as_posix())
    return buffer.getvalue()


def unpack_folder(data: bytes, dest: Path) -> Path:
    """Extract bytes from `pack_folder` into `dest` (created); returns `dest`.

    Raises:
        ArchiveError: not a zip, or a member with an absolute path or `..`.
    """
    dest = Path(dest)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            for info in zf.infolist():
                name = PurePosixPath(info.filename)
                if name.is_absolute() or ".." in name.parts:
                    raise ArchiveError(f"archive member {info.filename!r} escapes its folder")
            dest.mkdir(parents=True, exist_ok=True)
            zf.extractall(dest)
    except (zipfile.BadZipFile, EOFError) as exc:
        raise ArchiveError(f"not a folder archive: {exc}") from None
    return dest
