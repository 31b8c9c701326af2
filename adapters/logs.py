"""One log format for every `cuas` command: logfmt (default) or JSON lines.

Every line carries ``ts`` (RFC 3339 UTC with milliseconds and a Z, from the record's
creation time), ``level`` (debug/info/warning/error/critical), ``logger`` and then
either the event and its fields or, for a plain message, ``msg``:

    ts=2026-12-17T11:26:07.026Z level=info logger=cuas.cues event=track array=rig1 \
track_id=1 status=confirmed t=1.2 flaps=0
    ts=2026-12-17T11:26:07.101Z level=warning logger=cuas.publish msg="no zenoh peer ..."

logfmt values: a value that is empty or holds a space, ``=``, ``"``, a backslash or a
control character is double-quoted, with ``\\`` ``\\"`` ``\\n`` ``\\r`` ``\\t`` escapes;
booleans are true/false, None is null, lists and dicts are compact JSON. Keys are
[A-Za-z0-9_.-]. With ``--log-format json`` each line is one JSON object with the same
keys (numbers stay numbers).

Structured events: ``log_event(logger, "track", array="rig1", track_id=1)`` (the event
name is the record's message, the fields travel in the record's ``extra``); anything
logged the classic way (third-party libraries, a traceback) becomes ``msg=...`` (and
``exc=...`` for an exception), still one valid line.

`add_log_arguments(parser)` adds ``--log-level`` and ``--log-format``;
`setup_logging(level, fmt)` installs the formatter on the root logger (stderr).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import sys
from collections.abc import Mapping
from typing import Any, TextIO

from adapters.clock import Utc

__all__ = ["LOG_FORMATS", "LOG_LEVELS", "JsonFormatter", "LogfmtFormatter",
           "add_log_arguments", "log_event", "logfmt_value", "setup_logging"]

LOG_FORMATS = ("logfmt", "json")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
_FIELDS_ATTR = "cuas_fields"
_OURS_ATTR = "cuas_handler"
_RESERVED = frozenset({"ts", "level", "logger", "event", "msg", "exc"})
_KEY_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
_NEEDS_QUOTES = re.compile(r'[\s="\\]|[\x00-\x1f\x7f]')
_ESCAPES = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\r": "\\r", "\t": "\\t"}


def log_event(logger: logging.Logger, event: str, level: int = logging.INFO,
              **fields: Any) -> None:
    """Log one structured event: ``event=EVENT`` followed by ``key=value`` per field.

    Raises:
        ValueError: a field name that is reserved (ts, level, logger, event, msg, exc) or
            not [A-Za-z0-9_.-] (named).
    """
    for key in fields:
        if key in _RESERVED or not _KEY_RE.match(key):
            raise ValueError(f"log field {key!r}: reserved or not [A-Za-z0-9_.-] "
                             f"(reserved: {sorted(_RESERVED)})")
    if logger.isEnabledFor(level):
        logger.log(level, event, extra={_FIELDS_ATTR: fields}, stacklevel=2)


def _plain(value: Any) -> Any:
    """A JSON-able form of a field value (numpy scalars and arrays, paths, enums)."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_plain(v) for v in value]
    tolist = getattr(value, "tolist", None)  # numpy scalar or array
    if callable(tolist):
        return _plain(tolist())
    enum_value = getattr(value, "value", None)
    if isinstance(enum_value, (str, int)):
        return enum_value
    return str(value)


def logfmt_value(value: Any) -> str:
    """One value as logfmt: bare when it can be, else double-quoted and escaped."""
    v = _plain(value)
    if v is None:
        text = "null"
    elif isinstance(v, bool):
        text = "true" if v else "false"
    elif isinstance(v, (list, dict)):
        text = json.dumps(v, separators=(",", ":"))
    else:
        text = str(v)
    if text and not _NEEDS_QUOTES.search(text):
        return text
    return '"' + "".join(_ESCAPES.get(c, c if c >= " " and c != "\x7f" else f"\\u{ord(c):04x}")
                         for c in text) + '"'


def _record_fields(record: logging.LogRecord, formatter: logging.Formatter) -> dict[str, Any]:
    """The ordered keys of one line: ts, level, logger, then event + fields or msg, exc."""
    out: dict[str, Any] = {
        "ts": Utc.from_s(record.created).isoformat(3),
        "level": record.levelname.lower(),
        "logger": record.name,
    }
    fields = getattr(record, _FIELDS_ATTR, None)
    if isinstance(fields, dict):
        out["event"] = record.getMessage()
        out.update({k: _plain(v) for k, v in fields.items()})
    else:
        out["msg"] = record.getMessage()
    if record.exc_info:
        out["exc"] = formatter.formatException(record.exc_info)
    return out


class LogfmtFormatter(logging.Formatter):
    """logfmt lines (see the module docstring)."""

    def format(self, record: logging.LogRecord) -> str:
        return " ".join(f"{k}={logfmt_value(v)}" for k, v in _record_fields(record, self).items())


class JsonFormatter(logging.Formatter):
    """One JSON object per line with the logfmt line's keys."""

    def format(self, record: logging.LogRecord) -> str:
        return json.dumps(_record_fields(record, self), separators=(",", ":"))


def add_log_arguments(parser: argparse.ArgumentParser) -> None:
    """``--log-level`` and ``--log-format`` (the same for every command)."""
    parser.add_argument("--log-level", default="INFO", choices=LOG_LEVELS,
                        help="least severe messages written to stderr (default INFO)")
    parser.add_argument("--log-format", default="logfmt", choices=LOG_FORMATS,
                        help="logfmt lines (default) or JSON lines, with RFC 3339 UTC ts")


def setup_logging(level: str = "INFO", fmt: str = "logfmt",
                  stream: TextIO | None = None) -> logging.Handler:
    """Send the root logger to `stream` (default stderr) in format `fmt` at `level`,
    replacing the handler of an earlier call (other handlers are left alone). Returns
    the handler.

    Raises:
        ValueError: an unknown level or format (the choices named).
    """
    if level.upper() not in LOG_LEVELS:
        raise ValueError(f"log level {level!r}: expected one of {', '.join(LOG_LEVELS)}")
    if fmt not in LOG_FORMATS:
        raise ValueError(f"log format {fmt!r}: expected one of {', '.join(LOG_FORMATS)}")
    handler = logging.StreamHandler(sys.stderr if stream is None else stream)
    handler.setFormatter(LogfmtFormatter() if fmt == "logfmt" else JsonFormatter())
    setattr(handler, _OURS_ATTR, True)
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, _OURS_ATTR, False):
            root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper()))
    return handler
