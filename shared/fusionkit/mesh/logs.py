"""Structured logs for the services: one line per event, text for people or JSON for machines.

Every line carries the time (UTC, ms), the level, ``service/instance`` and the message; fields
passed as ``log.info("msg", extra={"fields": {...}})`` follow as ``key=value`` (text) or as
members of the JSON object. ``fusionkit up`` prefixes each child's lines with its service name.
"""

from __future__ import annotations

import logging
import sys
import time

import orjson

__all__ = ["LOG_FORMATS", "configure_logging"]

LOG_FORMATS = ("text", "json")


def _utc(record: logging.LogRecord) -> str:
    t = time.gmtime(record.created)
    return time.strftime("%Y-%m-%dT%H:%M:%S", t) + f".{int(record.msecs):03d}Z"


class _TextFormatter(logging.Formatter):
    def __init__(self, origin: str):
        super().__init__()
        self._origin = origin

    def format(self, record: logging.LogRecord) -> str:
        fields = getattr(record, "fields", None) or {}
        tail = "".join(f" {k}={v}" for k, v in fields.items())
        line = f"{_utc(record)} {record.levelname:<7} {self._origin} {record.getMessage()}{tail}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


class _JsonFormatter(logging.Formatter):
    def __init__(self, service: str, instance: str):
        super().__init__()
        self._service, self._instance = service, instance

    def format(self, record: logging.LogRecord) -> str:
        obj = {
            "ts": _utc(record),
            "level": record.levelname,
            "service": self._service,
            "instance": self._instance,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        obj.update(getattr(record, "fields", None) or {})
        if record.exc_info:
            obj["exc"] = self.formatException(record.exc_info)
        return orjson.dumps(obj, default=str).decode()


def configure_logging(
    service: str, instance: str, level: str = "INFO", fmt: str = "text"
) -> logging.Logger:
    """Configure the root logger of a service process (call once, in ``__main__``)."""
    if fmt not in LOG_FORMATS:
        raise ValueError(f"log format must be one of {', '.join(LOG_FORMATS)}, got {fmt!r}")
    lvl = logging.getLevelName(str(level).upper())
    if not isinstance(lvl, int):
        raise ValueError(f"log level must be DEBUG, INFO, WARNING or ERROR, got {level!r}")
    handler = logging.StreamHandler(sys.stderr)
    origin = f"{service}/{instance}"
    handler.setFormatter(
        _TextFormatter(origin) if fmt == "text" else _JsonFormatter(service, instance)
    )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(lvl)
    # Zenoh logs exceptions raised inside its callbacks here and swallows them: keep them visible.
    logging.getLogger("zenoh.handlers").setLevel(logging.WARNING)
    return logging.getLogger(service)
