"""Structured logging: one line per event, ``key=value`` fields after the message.

``log.info("frame rejected", extra={"fields": {"key": k, "reason": r}})`` prints
``2026-12-13T19:40:00.123 INFO detector frame rejected key=mopp/camera/stereo reason="..."``.
Set ``MOPP_LOG_JSON=1`` for one JSON object per line instead (for log collectors).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time


class _Formatter(logging.Formatter):
    def __init__(self, service: str, as_json: bool) -> None:
        super().__init__()
        self.service, self.as_json = service, as_json

    def format(self, record: logging.LogRecord) -> str:
        fields = dict(getattr(record, "fields", {}) or {})
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(record.created))
        stamp += f".{int(record.msecs):03d}"
        message = record.getMessage()
        if record.exc_info:
            fields["exception"] = self.formatException(record.exc_info).splitlines()[-1]
        if self.as_json:
            return json.dumps({"time": stamp, "level": record.levelname, "service": self.service,
                               "logger": record.name, "message": message, **fields}, default=str)
        tail = " ".join(f"{k}={_quote(v)}" for k, v in fields.items())
        return f"{stamp} {record.levelname:<7} {self.service} {message}" + (f" {tail}" if tail else "")


def _quote(value: object) -> str:
    text = str(value)
    return json.dumps(text) if (" " in text or "=" in text or not text) else text


def setup_logging(service: str, level: str | int | None = None) -> logging.Logger:
    """Configure the root logger for one MOPP process and return the service's logger."""
    level = level or os.environ.get("MOPP_LOG_LEVEL", "INFO")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(service, os.environ.get("MOPP_LOG_JSON") == "1"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    return logging.getLogger(f"mopp.{service}")


def fields(**values: object) -> dict:
    """``extra=`` argument carrying structured fields: ``log.info("x", extra=fields(a=1))``."""
    return {"fields": values}
