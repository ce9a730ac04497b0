"""Structured logs: every record may carry ``fields`` (extra={"fields": {...}}), shown as JSON or key=value."""

from __future__ import annotations

import json
import logging
import time


class StructuredFormatter(logging.Formatter):
    def __init__(self, as_json: bool) -> None:
        super().__init__()
        self.as_json = as_json

    def format(self, record: logging.LogRecord) -> str:
        fields = getattr(record, "fields", {})
        if self.as_json:
            doc = {
                "time": round(record.created, 3),
                "level": record.levelname,
                "logger": record.name,
                "message": record.getMessage(),
                **fields,
            }
            if record.exc_info:
                doc["exception"] = self.formatException(record.exc_info)
            return json.dumps(doc, default=str)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(record.created))
        pairs = " ".join(f"{k}={v}" for k, v in fields.items())
        line = f"{stamp} {record.levelname} {record.name}: {record.getMessage()}" + (f" {pairs}" if pairs else "")
        return line + ("\n" + self.formatException(record.exc_info) if record.exc_info else "")


def configure(level: str = "info", as_json: bool = False) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(StructuredFormatter(as_json))
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)


def settings() -> tuple[str, bool]:
    """This process's (level, as_json), for a child process to log as it does."""
    root = logging.getLogger()
    as_json = any(isinstance(h.formatter, StructuredFormatter) and h.formatter.as_json for h in root.handlers)
    return logging.getLevelName(root.level).lower(), as_json
