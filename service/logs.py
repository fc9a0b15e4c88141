"""Logs without secrets: ``RedactingFilter`` rewrites every record it sees so that no log line
carries a credential or a pseudonym, and ``install_redaction`` puts it on the loggers (and their
handlers) of ``python -m service``: root, ``uvicorn``, ``uvicorn.access``, ``uvicorn.error``.

Redacted to ``***``: the values of ``ticket``, ``invite``, ``key`` (and ``token``, ``subject``)
query parameters; API keys and invite tokens (``jak_...``, ``jai_...``) anywhere; URL passwords
(``rtsp://user:***@host``, as ``service.urls.redact_url``); the pseudonym segment of
``/api/subjects/<p>/...`` paths. uvicorn's access log passes the path in ``record.args``, so the
arguments are redacted as well as the message; a formatted traceback is redacted too.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable
from typing import Any

__all__ = ["LOGGERS", "RedactingFilter", "install_redaction", "redact_text"]

#: The loggers ``python -m service serve`` writes through (the root catches the app's own).
LOGGERS = ("", "uvicorn", "uvicorn.access", "uvicorn.error")
MASK = "***"
_QUERY = re.compile(r"(?i)([?&;](?:ticket|invite|key|api_key|token|access_token|subject)=)[^&#\s\"']*")
_TOKEN = re.compile(r"\bja[ki]_[A-Za-z0-9_-]+")
_URL_PASSWORD = re.compile(r"(?i)\b([a-z][a-z0-9+.-]*://[^\s/@:\"']*):[^\s/@\"']*@")
_SUBJECT_PATH = re.compile(r"(/api/subjects/)(?!erase(?:[?#\s\"']|$))[^/?#\s\"']+")


def redact_text(text: str) -> str:
    """``text`` with credentials, URL passwords and pseudonyms in paths and queries masked."""
    text = _URL_PASSWORD.sub(rf"\1:{MASK}@", text)
    text = _QUERY.sub(rf"\1{MASK}", text)
    text = _TOKEN.sub(MASK, text)
    return _SUBJECT_PATH.sub(rf"\1{MASK}", text)


def _redact_arg(value: Any) -> Any:
    return redact_text(value) if isinstance(value, str) else value


class RedactingFilter(logging.Filter):
    """Masks secrets in a record's message, arguments and traceback; never drops a record."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact_text(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_redact_arg(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _redact_arg(v) for k, v in record.args.items()}
        if record.exc_info and not record.exc_text:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        if record.exc_text:
            record.exc_text = redact_text(record.exc_text)
        return True


def install_redaction(names: Iterable[str] = LOGGERS) -> RedactingFilter:
    """Add one ``RedactingFilter`` to each named logger and to each of its handlers (a logger's
    own filters do not see records propagated from its children; its handlers do). Idempotent."""
    shared = RedactingFilter()
    for name in names:
        logger = logging.getLogger(name)
        for target in (logger, *logger.handlers):
            if not any(isinstance(f, RedactingFilter) for f in target.filters):
                target.addFilter(shared)
    return shared
