"""Log lines of a replica: plain text for a terminal or one JSON object per line for a log
pipeline (``server.log_format``), with the fields the code passes as ``extra=``.

    configure_logging("INFO", "json")   # once, at start-up (service.main.serve_main)

JSON lines carry ``time`` (RFC 3339, UTC), ``level``, ``logger``, ``message``, ``replica`` (the
host name), every ``extra=`` field (``session_id``, ``frame_index``, ``map_id``, ``status``,
``timings_ms``, …), ``trace_id`` / ``span_id`` inside a traced request (service.tracing) and
``exc`` with a traceback. Text lines are ``LEVEL logger: message key=value …``.

In JSON mode nothing else reaches the terminal unwrapped: the process's stdout and stderr file
descriptors are redirected into a pipe whose lines (gRPC's C core, a library's ``print``) are
written out as JSON records of logger ``stderr``; warnings and uncaught exceptions, also those
of threads, become records too.
"""

from __future__ import annotations

import atexit
import datetime
import json
import logging
import os
import re
import socket
import sys
import threading
from typing import Any, TextIO

import numpy as np
from opentelemetry import trace

ACCESS_LOGGER = "ride.access"  # one line per HTTP request and per gRPC call (service.tracing)
TEXT_FORMAT = "%(levelname)s %(name)s: %(message)s"
# the attributes every LogRecord has; anything else on a record came from ``extra=``
_RECORD_FIELDS = set(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {"message", "asctime", "taskName"}
_DROPPED_FIELDS = {"color_message"}  # uvicorn's ANSI-coloured copy of the message
# absl's prefix on gRPC C-core lines: "E0520 12:34:56.789012   1234 add_port.cc:83] message"
_ABSL_LINE = re.compile(r"^([IWEF])\d{4} \d\d:\d\d:\d\d\.\d+\s+\d+ ([^\]\s]+)\] (.*)$")
_ABSL_LEVELS = {"I": logging.INFO, "W": logging.WARNING, "E": logging.ERROR, "F": logging.CRITICAL}


def extra_fields(record: logging.LogRecord) -> dict[str, Any]:
    """The ``extra=`` fields of ``record``, in the order they were given."""
    return {
        k: v
        for k, v in record.__dict__.items()
        if k not in _RECORD_FIELDS and k not in _DROPPED_FIELDS and not k.startswith("_")
    }


def _json_value(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


class JsonFormatter(logging.Formatter):
    """One JSON object per record, on one line."""

    def __init__(self, replica: str | None = None):
        super().__init__()
        self.replica = replica or socket.gethostname()

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {
            "time": datetime.datetime.fromtimestamp(record.created, datetime.UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "replica": self.replica,
        }
        line.update(extra_fields(record))
        span = trace.get_current_span().get_span_context()
        if span.is_valid and "trace_id" not in line:
            line["trace_id"] = trace.format_trace_id(span.trace_id)
            line["span_id"] = trace.format_span_id(span.span_id)
        if record.exc_info:
            line["exc"] = self.formatException(record.exc_info)
        elif record.exc_text:
            line["exc"] = record.exc_text
        if record.stack_info:
            line["stack"] = self.formatStack(record.stack_info)
        return json.dumps(line, ensure_ascii=False, default=_json_value)


def _text_value(value: Any) -> str:
    if isinstance(value, (float, np.floating)):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return ",".join(f"{k}:{_text_value(v)}" for k, v in value.items())
    text = str(value)
    return repr(text) if not text or any(c.isspace() for c in text) else text


class TextFormatter(logging.Formatter):
    """``LEVEL logger: message key=value …``; a dict value reads ``k:v,k:v``, floats 4 digits."""

    def __init__(self):
        super().__init__(TEXT_FORMAT)

    def formatMessage(self, record: logging.LogRecord) -> str:
        fields = extra_fields(record)
        return super().formatMessage(record) + "".join(f" {k}={_text_value(v)}" for k, v in fields.items())


def configure_logging(level: str | int, fmt: str = "text") -> None:
    """The root logger at ``level`` writing ``fmt`` ("text" | "json") lines to stderr, replacing
    its handlers. JSON mode also wraps everything else written to stdout and stderr (see the
    module docstring); call it once per process for that."""
    if fmt not in ("text", "json"):
        raise ValueError(f"log format must be 'text' or 'json', got {fmt!r}")
    root = logging.getLogger()
    if fmt == "json":
        handler = logging.StreamHandler(_capture_std_streams())
        handler.setFormatter(JsonFormatter())
    else:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(TextFormatter())
    for old in root.handlers[:]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    logging.captureWarnings(True)  # warnings.warn → logger py.warnings
    if fmt == "json":
        sys.excepthook = _log_uncaught
        threading.excepthook = lambda args: _log_uncaught(args.exc_type, args.exc_value, args.exc_traceback, args)


def _log_uncaught(exc_type, exc_value, exc_traceback, thread_args=None) -> None:
    if issubclass(exc_type, KeyboardInterrupt) and thread_args is None:
        return sys.__excepthook__(exc_type, exc_value, exc_traceback)
    thread = getattr(thread_args, "thread", None)
    logging.getLogger("uncaught").critical(
        "uncaught exception" + (f" in thread {thread.name}" if thread is not None else ""),
        exc_info=(exc_type, exc_value, exc_traceback),
    )


_captured: TextIO | None = None


def _capture_std_streams() -> TextIO:
    """Point file descriptors 1 and 2 at a pipe whose lines a thread logs as JSON records, and
    return a stream on the real stderr for the log handler. Idempotent."""
    global _captured
    if _captured is not None:
        return _captured
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved_out, saved_err = os.dup(1), os.dup(2)
    read_fd, write_fd = os.pipe()
    os.dup2(write_fd, 1)
    os.dup2(write_fd, 2)
    os.close(write_fd)
    _captured = os.fdopen(os.dup(saved_err), "w", buffering=1, encoding="utf-8", errors="backslashreplace")
    reader = threading.Thread(target=_relay_lines, args=(read_fd,), name="ride-log-relay", daemon=True)
    reader.start()

    def restore() -> None:  # at exit: the pipe's last lines are written before the process ends
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        os.dup2(saved_out, 1)  # closes the pipe's write ends: the relay reads to the end and stops
        os.dup2(saved_err, 2)
        reader.join(timeout=2.0)

    atexit.register(restore)
    return _captured


def _relay_lines(read_fd: int) -> None:
    """Each line written to stdout/stderr as a record: gRPC C-core lines at their own level,
    anything else at WARNING."""
    log = logging.getLogger("stderr")
    with os.fdopen(read_fd, "rb") as pipe:
        for raw in pipe:
            text = raw.decode("utf-8", errors="backslashreplace").rstrip("\r\n")
            if not text.strip():
                continue
            m = _ABSL_LINE.match(text)
            if m:
                log.log(_ABSL_LEVELS[m.group(1)], m.group(3), extra={"source": m.group(2)})
            else:
                log.warning(text)
