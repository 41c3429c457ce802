"""Server-side resource failures: a full disk and a job store that cannot be written.

They are the server's fault, never the client's: an upload that meets a full disk is a 507
(not a 400 that blames the archive), a job that meets one fails with "disk full: ...", and a
store write that fails is a 507 or 503 (`server.api.errors`).
"""

from __future__ import annotations

import errno
import sqlite3

#: errno values of a full disk (or an exhausted quota).
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


def disk_full_message(exc: BaseException) -> str | None:
    """`"disk full: ..."` when `exc`, or an exception it was raised from, is the OSError of a
    full disk (or SQLite's "database or disk is full"); None otherwise."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in DISK_FULL_ERRNOS:
            return f"disk full: {seen.strerror or seen}"
        if isinstance(seen, sqlite3.OperationalError) and "full" in str(seen).lower():
            return f"disk full: {seen}"
        seen = seen.__cause__ or seen.__context__
    return None
