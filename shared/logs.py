"""Structured logging for services: one line per event, JSON or key=value text.

    log = logging.getLogger("bunny.pose-bridge")
    log.info("stream stale", extra=fields(age_ms=120.5))

Fields passed through :func:`fields` appear as JSON keys (``--log-format json``) or as
``key=value`` pairs (text). :class:`RateLimiter` keeps a hot path from flooding the log.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from typing import Any, Literal

_FIELDS = "bunny_fields"


def fields(**kv: Any) -> dict[str, Any]:
    """``extra=`` argument carrying structured fields of one log event."""
    return {_FIELDS: kv}


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        out.update(getattr(record, _FIELDS, {}))
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        stamp = time.strftime("%H:%M:%S", time.localtime(record.created))
        kv = " ".join(f"{k}={v}" for k, v in getattr(record, _FIELDS, {}).items())
        line = f"{stamp}.{int(record.msecs):03d} {record.levelname[0]} {record.name}: {record.getMessage()}"
        if kv:
            line += f"  {kv}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def setup_logging(level: str = "info", fmt: Literal["text", "json"] = "text") -> None:
    """Configure the root logger once per process (stderr)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonFormatter() if fmt == "json" else _TextFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


class RateLimiter:
    """Allows one event per ``period_s`` per key and counts the ones it suppressed."""

    def __init__(self, period_s: float = 1.0) -> None:
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: str) -> tuple[bool, int]:
        """(whether to log now, how many were suppressed since the last allowed one)."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self._period_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False, 0
            self._last[key] = now
            return True, self._suppressed.pop(key, 0)
