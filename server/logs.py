"""Logging of the service: one configuration for the API process (root and uvicorn's loggers)
and a filter on every handler that masks API tokens given as `?token=` (browsers and
WebSocket clients put them in URLs, which uvicorn logs on `uvicorn.access` and, for
WebSocket handshakes, on `uvicorn.error`)."""

from __future__ import annotations

import copy
import logging
import re
from typing import Any

_TOKEN_VALUE = re.compile(r"(?i)([?&]token=)[^&\s\"']*")


def redact(text: str) -> str:
    """`text` with every `token=` query value replaced by `***`."""
    return _TOKEN_VALUE.sub(r"\1***", text)


class RedactTokens(logging.Filter):
    """Masks `token=` query values in a record's message.

    The message is formatted once, masked, and stored formatted (so handlers do not format it
    again). uvicorn's access formatter reads the arguments one by one, so there the string
    arguments are masked in place instead. Masking the format string before formatting would
    break a call such as `log.info("GET ?token=%s", value)`."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.name == "uvicorn.access":
            if isinstance(record.args, tuple):
                record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
            return True
        record.msg, record.args = redact(record.getMessage()), None
        return True


def log_config(level: str) -> dict[str, Any]:
    """`logging.config.dictConfig` configuration of the API process: uvicorn's own (its
    formatters on stderr and stdout) plus the root logger at `level` on stderr, every handler
    with `RedactTokens`. Give it to `uvicorn.run(log_config=...)`."""
    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config["filters"] = {"redact_tokens": {"()": RedactTokens}}
    config["formatters"]["plain"] = {"format": "%(levelname)s %(name)s: %(message)s"}
    config["handlers"]["plain"] = {
        "class": "logging.StreamHandler",
        "stream": "ext://sys.stderr",
        "formatter": "plain",
    }
    for handler in config["handlers"].values():
        handler["filters"] = ["redact_tokens"]
    known = isinstance(logging.getLevelName(level.upper()), int)
    config["root"] = {"handlers": ["plain"], "level": level.upper() if known else "INFO"}
    return config


def redact_root_handlers() -> None:
    """Add `RedactTokens` to the root logger's handlers (worker processes, set up by
    `logging.basicConfig`)."""
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, RedactTokens) for f in handler.filters):
            handler.addFilter(RedactTokens())
