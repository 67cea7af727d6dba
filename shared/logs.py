"""Structured logs: one record a line, as logfmt (default, readable) or JSON (for collectors).

Fields travel in `extra`: `log.info("chunk rejected", extra={"reason": "stale", "seq": 7})`.
"""

from __future__ import annotations

import json
import logging
import sys
import time

_STANDARD = set(vars(logging.makeLogRecord({}))) | {"message", "asctime", "taskName"}


def _fields(record: logging.LogRecord) -> dict:
    return {k: v for k, v in vars(record).items() if k not in _STANDARD}


def _stamp(record: logging.LogRecord) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z"


class JsonFormatter(logging.Formatter):
    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": _stamp(record),
            "level": record.levelname.lower(),
            "service": self.service,
            "logger": record.name,
            "msg": record.getMessage(),
            **_fields(record),
        }
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class LogfmtFormatter(logging.Formatter):
    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    @staticmethod
    def _quote(v: object) -> str:
        s = str(v)
        return json.dumps(s) if (not s or any(c in s for c in ' ="\n')) else s

    def format(self, record: logging.LogRecord) -> str:
        parts = {
            "ts": _stamp(record),
            "level": record.levelname.lower(),
            "service": self.service,
            "msg": record.getMessage(),
            **_fields(record),
        }
        line = " ".join(f"{k}={self._quote(v)}" for k, v in parts.items())
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def setup_logging(service: str, level: str = "info", fmt: str = "logfmt") -> logging.Logger:
    """Route every `compvla.*` logger (and warnings of libraries) to stderr in one format."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter(service) if fmt == "json" else LogfmtFormatter(service))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.WARNING)
    logging.getLogger("compvla").setLevel(level.upper())
    return logging.getLogger(f"compvla.{service}")


def refuse(prog: str, reason: object, log: logging.Logger | None = None, event: str = "cannot start") -> int:
    """A command that cannot do what it was asked: ``prog: reason`` on stderr (and one structured log line
    where the command logs), and exit status 2, argparse's for bad usage."""
    if log is not None:
        log.error(event, extra={"error": str(reason)})
    print(f"{prog}: {reason}", file=sys.stderr)
    return 2


def add_logging_arguments(parser) -> None:
    g = parser.add_argument_group("logging")
    g.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    g.add_argument("--log-format", default="logfmt", choices=["logfmt", "json"])
