"""Hostile-input handling for job uploads: streaming multipart receive, safe zip extraction,
layout detection and full validation (of a stereo sequence, or of an SfM image set).

Every rejection raises `UploadError(status, code, message)`; the API turns it into a 4xx JSON
body `{"detail": message, "code": code}`. Nothing is ever written outside the job's folder:

* the upload is streamed to disk and cut off at `max_upload_bytes` (413 `upload_too_large`);
* the zip's central directory is checked before anything is extracted: member count
  (`too_many_files`) and total uncompressed size (`zip_bomb`) limits (413); absolute names,
  drive letters, `..` components, backslashes, NUL bytes (`unsafe_path`), symlinks and other
  special files (`symlink` / `special_file`), encrypted members (`encrypted`) are refused (400);
* while extracting, the bytes actually inflated are counted against the same limits (a lying
  header cannot exceed them), each target path is checked to resolve inside the folder, and
  files are created exclusively (duplicates are refused);
* only image, calibration and text files are extracted (see `ALLOWED_SUFFIXES`); anything else
  (and hidden files, `__MACOSX/`) is skipped and counted.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import stat
import zipfile
import zlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from python_multipart.multipart import MultipartParser, parse_options_header

from server.resources import disk_full_message
from vslam.io.base import IMAGE_EXTENSIONS
from vslam.io.errors import SequenceError

log = logging.getLogger(__name__)

#: Member suffixes extracted from an upload (images, calibration and text files).
ALLOWED_SUFFIXES: frozenset[str] = frozenset(IMAGE_EXTENSIONS) | {".txt", ".yaml", ".yml", ".csv"}
_DRIVE = re.compile(r"^[A-Za-z]:")
_CHUNK = 1 << 20


class UploadError(Exception):
    """A rejected upload: HTTP status, a stable machine-readable code and a message."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message


@dataclass(frozen=True)
class Limits:
    max_upload_bytes: int
    max_uncompressed_bytes: int
    max_files: int
    max_field_bytes: int = 64 * 1024


@dataclass(frozen=True)
class ReceivedUpload:
    """What the multipart body held: the zip's file name and size, the options text, and the
    file name and size of the optional `map` file (None / 0 without one)."""

    filename: str
    size: int
    options: str | None
    map_filename: str | None = None
    map_size: int = 0


@dataclass(frozen=True)
class Extracted:
    files: int
    bytes: int
    ignored: int


def server_disk_error(exc: OSError) -> UploadError:
    """The 507 of a full disk (`exc` is its OSError), or a 503 for another I/O failure of
    the server's own disk while it stores an upload."""
    if disk_full_message(exc):
        return UploadError(
            507, "disk_full", "the server's disk is full; the upload was not stored (try later)"
        )
    log.error("cannot store an upload: %s", exc)
    return UploadError(503, "storage_error", "the server cannot store the upload now")


def _mb(n: int) -> str:
    return f"{n / (1024 * 1024):.4g} MiB"


# ---------------------------------------------------------------------------- multipart
class _Sink:
    """python-multipart callbacks: the `file` part (and the `map` part, when `map_path` is
    given) go to disk, `options` to memory. Both files count against `max_upload_bytes`."""

    def __init__(self, file_path: Path, limits: Limits, map_path: Path | None = None) -> None:
        self.file_path = file_path
        self.map_path = map_path
        self.map_filename: str | None = None
        self.map_size = 0
        self.limits = limits
        self.header_field = bytearray()
        self.header_value = bytearray()
        self.headers: dict[str, str] = {}
        self.part: str | None = None
        self.out: BinaryIO | None = None
        self.size = 0
        self.filename: str | None = None
        self.got_file = False
        self.options: bytearray | None = None

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self.on_part_begin,
            "on_header_field": lambda d, s, e: self.header_field.extend(d[s:e]),
            "on_header_value": lambda d, s, e: self.header_value.extend(d[s:e]),
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
        }

    def on_part_begin(self) -> None:
        self.headers = {}
        self.part = None

    def on_header_end(self) -> None:
        self.headers[self.header_field.decode("latin-1").lower()] = self.header_value.decode(
            "latin-1"
        )
        self.header_field.clear()
        self.header_value.clear()

    def on_headers_finished(self) -> None:
        _, params = parse_options_header(self.headers.get("content-disposition", ""))
        name = params.get(b"name", b"").decode("utf-8", "replace")
        if name == "file":
            if self.got_file:
                raise UploadError(400, "bad_form", "the form has more than one `file` field")
            self.got_file = True
            self.filename = params.get(b"filename", b"upload.zip").decode("utf-8", "replace")
            self.out = self.file_path.open("wb")
            self.part = "file"
        elif name == "map" and self.map_path is not None:
            if self.map_filename is not None:
                raise UploadError(400, "bad_form", "the form has more than one `map` field")
            self.map_filename = params.get(b"filename", b"map.npz").decode("utf-8", "replace")
            self.out = self.map_path.open("wb")
            self.part = "map"
        elif name == "options":
            self.options = bytearray()
            self.part = "options"
        else:
            self.part = None  # unknown fields are ignored

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        n = end - start
        if self.part in ("file", "map"):
            assert self.out is not None
            if self.part == "file":
                self.size += n
            else:
                self.map_size += n
            if self.size + self.map_size > self.limits.max_upload_bytes:
                raise UploadError(
                    413,
                    "upload_too_large",
                    f"the upload exceeds the {_mb(self.limits.max_upload_bytes)} limit",
                )
            self.out.write(data[start:end])
        elif self.part == "options":
            assert self.options is not None
            self.options.extend(data[start:end])
            if len(self.options) > self.limits.max_field_bytes:
                raise UploadError(
                    413, "options_too_large", "the `options` field exceeds the size limit"
                )

    def on_part_end(self) -> None:
        if self.part in ("file", "map") and self.out is not None:
            self.out.close()
            self.out = None
        self.part = None

    def close(self) -> None:
        if self.out is not None:
            self.out.close()
            self.out = None


async def receive_upload(
    content_type: str | None,
    content_length: str | None,
    stream: AsyncIterator[bytes],
    file_path: Path,
    limits: Limits,
    map_path: Path | None = None,
) -> ReceivedUpload:
    """Stream a multipart/form-data body (`file` = the zip, optional `options` = JSON text,
    optional `map` = a saved map.npz, written to `map_path`; ignored without it) to
    `file_path`, enforcing the size limit as bytes arrive.

    An over-size body is still read (and discarded) up to twice the limit so the client gets
    the 413 rather than a reset connection; beyond that the connection is dropped.
    """
    ctype, params = parse_options_header(content_type or "")
    if ctype != b"multipart/form-data" or b"boundary" not in params:
        raise UploadError(
            415,
            "not_multipart",
            "expected a multipart/form-data body with the zip in the `file` field",
        )
    drain_cap = 2 * limits.max_upload_bytes + (16 << 20)
    declared = int(content_length) if content_length and content_length.isdigit() else None
    if declared is not None and declared > drain_cap:
        raise UploadError(
            413, "upload_too_large", f"the upload exceeds the {_mb(limits.max_upload_bytes)} limit"
        )
    sink = _Sink(file_path, limits, map_path)
    parser = MultipartParser(params[b"boundary"], sink.callbacks())
    error: UploadError | None = None
    received = 0
    try:
        async for chunk in stream:
            received += len(chunk)
            if error is not None:  # draining after a rejection
                if received > drain_cap:
                    break
                continue
            try:
                parser.write(chunk)
            except UploadError as exc:
                error = exc
                sink.close()
            except OSError as exc:  # writing the parts: the server's disk, not the client
                error = server_disk_error(exc)
                sink.close()
            except Exception as exc:  # python-multipart parse errors
                error = UploadError(400, "bad_form", f"malformed multipart body ({exc})")
                sink.close()
        if error is None:
            try:
                parser.finalize()
            except Exception as exc:
                error = UploadError(400, "bad_form", f"malformed multipart body ({exc})")
    finally:
        sink.close()
    if error is not None:
        file_path.unlink(missing_ok=True)
        if map_path is not None:
            map_path.unlink(missing_ok=True)
        raise error
    if not sink.got_file:
        raise UploadError(400, "missing_file", "the form has no `file` field (the zip)")
    options = None
    if sink.options is not None:
        try:
            options = sink.options.decode("utf-8")
        except UnicodeDecodeError:
            raise UploadError(400, "bad_options", "the `options` field is not UTF-8") from None
    return ReceivedUpload(
        filename=_base_name(sink.filename, "upload.zip"),
        size=sink.size,
        options=options,
        map_filename=None
        if sink.map_filename is None
        else _base_name(sink.map_filename, "map.npz"),
        map_size=sink.map_size,
    )


def _base_name(name: str | None, default: str) -> str:
    """The last component of a client-given file name (at most 200 characters), or `default`."""
    return PurePosixPath((name or default).replace("\\", "/")).name[:200] or default


# ---------------------------------------------------------------------------- zip
def _member_parts(info: zipfile.ZipInfo) -> tuple[str, ...]:
    """The member's path components, or UploadError when the name is unsafe."""
    name = info.filename
    if "\x00" in name or "\\" in name:
        raise UploadError(400, "unsafe_path", f"unsafe member name {name!r} in the zip")
    if name.startswith("/") or _DRIVE.match(name):
        raise UploadError(400, "unsafe_path", f"absolute member name {name!r} in the zip")
    parts = tuple(p for p in name.split("/") if p not in ("", "."))
    if ".." in parts:
        raise UploadError(
            400, "unsafe_path", f"member {name!r} points outside the archive (`..` component)"
        )
    return parts


def _check_type(info: zipfile.ZipInfo) -> None:
    mode = (info.external_attr >> 16) & 0xFFFF
    kind = stat.S_IFMT(mode)
    if kind == stat.S_IFLNK:
        raise UploadError(400, "symlink", f"member {info.filename!r} is a symbolic link")
    if kind not in (0, stat.S_IFREG, stat.S_IFDIR):
        raise UploadError(400, "special_file", f"member {info.filename!r} is not a regular file")
    if info.flag_bits & 0x1:
        raise UploadError(400, "encrypted", f"member {info.filename!r} is encrypted")


def _ignored(parts: tuple[str, ...]) -> bool:
    if not parts or parts[0] == "__MACOSX" or any(p.startswith(".") for p in parts):
        return True
    return PurePosixPath(parts[-1]).suffix.lower() not in ALLOWED_SUFFIXES


def extract_zip(archive: Path, dest: Path, limits: Limits) -> Extracted:
    """Check `archive` and extract its image/calibration/text members into `dest` (created).

    Raises:
        UploadError: 400 not a zip / corrupt / unsafe member, 413 over a limit, 422 when no
            member could hold a sequence.
    """
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError):
        raise UploadError(400, "not_a_zip", "the upload is not a zip archive") from None
    with zf:
        infos = zf.infolist()
        if not infos:
            raise UploadError(400, "empty_archive", "the zip archive is empty")
        if len(infos) > limits.max_files:
            raise UploadError(
                413,
                "too_many_files",
                f"the zip holds {len(infos)} members; the limit is {limits.max_files}",
            )
        declared = sum(i.file_size for i in infos)
        if declared > limits.max_uncompressed_bytes:
            raise UploadError(
                413,
                "zip_bomb",
                f"the zip's members total {_mb(declared)} uncompressed; the limit is "
                f"{_mb(limits.max_uncompressed_bytes)}",
            )
        plan: list[tuple[zipfile.ZipInfo, tuple[str, ...]]] = []
        ignored = 0
        for info in infos:
            parts = _member_parts(info)
            _check_type(info)
            if info.is_dir():
                continue
            if _ignored(parts):
                ignored += 1
                continue
            plan.append((info, parts))
        if not plan:
            raise UploadError(
                422,
                "no_sequence",
                "the zip holds no image or calibration file (accepted: "
                + ", ".join(sorted(ALLOWED_SUFFIXES))
                + ")",
            )
        dest.mkdir(parents=True, exist_ok=True)
        root = dest.resolve()
        total = 0
        for info, parts in plan:
            target = root.joinpath(*parts)
            if not target.resolve().is_relative_to(root):  # belt and braces after the checks
                raise UploadError(400, "unsafe_path", f"member {info.filename!r} escapes the job")
            target.parent.mkdir(parents=True, exist_ok=True)
            written = 0
            try:
                with zf.open(info) as src, open(target, "xb") as out:
                    while chunk := src.read(_CHUNK):
                        written += len(chunk)
                        total += len(chunk)
                        if written > info.file_size or total > limits.max_uncompressed_bytes:
                            raise UploadError(
                                413,
                                "zip_bomb",
                                f"member {info.filename!r} inflates beyond its declared size "
                                "or the archive's uncompressed limit",
                            )
                        out.write(chunk)
            except FileExistsError:
                raise UploadError(
                    400, "duplicate_member", f"member {info.filename!r} appears twice in the zip"
                ) from None
            except (IsADirectoryError, NotADirectoryError):
                raise UploadError(
                    400,
                    "duplicate_member",
                    f"member {info.filename!r} clashes with a folder of the same name",
                ) from None
            except OSError as exc:
                if disk_full_message(exc):
                    raise server_disk_error(exc) from None
                raise UploadError(
                    400, "corrupt_archive", f"cannot extract member {info.filename!r}: {exc}"
                ) from None
            except (zipfile.BadZipFile, zlib.error, EOFError) as exc:
                raise UploadError(
                    400, "corrupt_archive", f"cannot extract member {info.filename!r}: {exc}"
                ) from None
            except (NotImplementedError, RuntimeError) as exc:
                raise UploadError(
                    400, "unsupported_member", f"cannot extract member {info.filename!r}: {exc}"
                ) from None
        return Extracted(files=len(plan), bytes=total, ignored=ignored)


# ---------------------------------------------------------------------------- sequence
def relative_message(message: str, root: Path) -> str:
    """`message` with the server-side extraction folder removed from file names."""
    out = message
    for base in {str(root.resolve()), str(root)}:
        out = out.replace(base + os.sep, "").replace(base, "the archive root")
    return out


def locate_sequence(dest: Path) -> tuple[Path, str]:
    """(sequence folder, layout): the zip's root, or its single top-level folder.

    Raises:
        SequenceError: neither holds a recognised layout.
    """
    from vslam.io import detect_layout

    try:
        return dest, detect_layout(dest)
    except SequenceError as first:
        entries = [p for p in dest.iterdir() if not p.name.startswith(".")]
        if len(entries) == 1 and entries[0].is_dir():
            try:
                return entries[0], detect_layout(entries[0])
            except SequenceError:
                pass
        raise first from None


def open_and_validate(root: Path, max_frames: int | None) -> tuple[int, bool]:
    """Open the sequence and read every frame; returns (frames, has ground truth).

    Raises:
        SequenceError: the first problem (bad calibration, count or size mismatch, unreadable
            image...), naming the file.
    """
    from vslam.io import open_sequence, validate

    seq = open_sequence(root, max_frames=max_frames)
    frames = validate(seq)
    return frames, seq.groundtruth is not None


def locate_images(dest: Path) -> Path:
    """The folder of an SfM upload's images: the zip's root, or its single top-level folder
    (images may be nested below either)."""
    entries = [p for p in dest.iterdir() if not p.name.startswith(".")]
    if len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return dest


def list_sfm_images(root: Path) -> list[str]:
    """Image files under `root` in the order SfM uses (`vslam.io.base.find_images`; importing
    `vslam.sfm` would load pycolmap into the API process)."""
    from vslam.io.base import find_images

    return find_images(root)


def validate_images(root: Path, minimum: int = 2) -> list[str]:
    """Decode every image under `root` (see `list_sfm_images`); returns their names.

    Raises:
        SequenceError: fewer than `minimum` images, or an image that cannot be decoded (corrupt,
            unsupported or over the pixel limit), naming the file.
    """
    from vslam.io.base import read_gray

    names = list_sfm_images(root)
    if len(names) < minimum:
        found = f" ({', '.join(names)})" if names else ""
        raise SequenceError(
            f"SfM needs at least {minimum} images, the zip holds {len(names)}{found} (accepted: "
            + ", ".join(IMAGE_EXTENSIONS)
            + ")"
        )
    for name in names:
        read_gray(root / name)
    return names


def remove_tree(path: Path) -> None:
    """rmtree that tolerates a missing folder and logs (rather than raises) other failures."""
    try:
        shutil.rmtree(path)
    except FileNotFoundError:
        pass
    except OSError:
        log.exception("cannot remove %s", path)
