"""Log output of the ftc processes: one format for every logger, with the records' context fields.

Library code logs with the standard :mod:`logging` and binds context with ``extra=`` (``plant_id``,
``adaptation_id``, ``policy_id``); the formatters here write those fields into every line, so that an
operator can follow one plant or one adaptation through the log. Two formats:

* ``text`` (the default): ``2026-12-15 12:00:00,000 INFO service.control.plant: message [plant_id=p1]``;
* ``json``: one JSON object per line (``ts``, ``level``, ``logger``, ``message``, the context fields, and
  ``exc_info`` as text), for log shippers in production (``FTC_LOG_FORMAT=json``).
"""

from __future__ import annotations

import json
import logging
from enum import StrEnum
from typing import Any

#: The context a record may carry (``logger.info(..., extra={"plant_id": ...})``), in output order.
CONTEXT_FIELDS = ("plant_id", "adaptation_id", "policy_id")


class LogFormat(StrEnum):
    """How log lines are written."""

    TEXT = "text"
    JSON = "json"


def _context(record: logging.LogRecord) -> dict[str, Any]:
    return {name: getattr(record, name) for name in CONTEXT_FIELDS if getattr(record, name, None) is not None}


class ContextFormatter(logging.Formatter):
    """The usual text line, followed by the record's context fields in brackets when it has any."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        line = super().format(record)
        context = _context(record)
        if not context:
            return line
        first, newline, rest = line.partition("\n")  # keep a traceback below the bracket
        fields = " ".join(f"{name}={value}" for name, value in context.items())
        return f"{first} [{fields}]{newline}{rest}"


class JsonFormatter(logging.Formatter):
    """One JSON object per record: ``ts`` (ISO 8601), ``level``, ``logger``, ``message``, context fields."""

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}",
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            **_context(record),
        }
        if record.exc_info:
            entry["exc_info"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def formatter(log_format: LogFormat | str) -> logging.Formatter:
    """The formatter of a format name (``text`` or ``json``); raises ValueError for another name."""
    chosen = LogFormat(log_format)
    return JsonFormatter() if chosen is LogFormat.JSON else ContextFormatter()


def configure_logging(
    level: str | int = logging.WARNING, log_format: LogFormat | str = LogFormat.TEXT
) -> None:
    """Send every logger's records to standard error in ``log_format``, from ``level`` up.

    Replaces the root logger's handlers (so it can be called again, e.g. by ``ftc serve`` after the CLI's
    default); uvicorn's loggers propagate to the root when it is started with ``log_config=None``.
    """
    handler = logging.StreamHandler()
    handler.setFormatter(formatter(log_format))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level if isinstance(level, int) else level.upper())
