"""What a source spec names (``--source``, ``WorkerConfig.source``): the one classifier that the
capture worker (``open_source``), the server (which clock a stream runs on) and the command line
(whether a file loops) share, so that they never disagree.

Kinds: ``demo`` (the bundled clip), ``replay`` (``replay:REC.npz``, recorded rotations),
``push`` (JPEGs handed in by the service), ``camera`` (an index or ``/dev/video*``,
``/dev/v4l/...``), ``stream`` (a URL with a scheme of ``STREAM_SCHEMES``), ``file`` (a path
or ``file://PATH``) and ``none`` (``NO_SOURCE``: an API-only replica, no camera and no worker).
Cameras, streams and pushed frames are *live*: their frame times are ``time.monotonic()`` capture
times; demo, replay and files run on media time.
"""

from __future__ import annotations

import re
from typing import Literal

from service.urls import redact_url

__all__ = ["LIVE_KINDS", "NO_SOURCE", "STREAM_SCHEMES", "SourceKind", "file_path", "is_live", "source_kind"]

SourceKind = Literal["demo", "replay", "push", "camera", "stream", "file", "none"]
#: URL schemes of a network stream (read by OpenCV's FFmpeg backend).
STREAM_SCHEMES = ("rtsp", "rtsps", "http", "https", "udp", "tcp")
#: The spec of no source at all: the service runs as an API replica without a capture worker.
NO_SOURCE = "none"
LIVE_KINDS: frozenset[SourceKind] = frozenset({"camera", "stream", "push"})
_CAMERA_PATH = re.compile(r"^/dev/(video\d+|v4l/.+)$")


def source_kind(spec: str | int) -> SourceKind:
    """The kind of ``spec`` (see module docstring); ``ValueError`` for an empty spec or a URL
    scheme that is neither a stream's nor ``file``."""
    text = str(spec).strip()
    if not text:
        raise ValueError("source: empty spec; expected demo, push, replay:REC.npz, a camera index or "
                         "/dev/video*, a file or a URL")
    if text == NO_SOURCE:
        return "none"
    if text in ("demo", "push"):
        return "demo" if text == "demo" else "push"
    if text.startswith("replay:"):
        return "replay"
    if text.isdigit() or _CAMERA_PATH.match(text):
        return "camera"
    scheme = text.split("://", 1)[0].lower() if "://" in text else ""
    if scheme in STREAM_SCHEMES:
        return "stream"
    if scheme in ("", "file"):
        return "file"
    raise ValueError(f"source: unsupported URL scheme {scheme!r} in {redact_url(text)!r}; expected one of "
                     f"{', '.join(STREAM_SCHEMES)} or a file path")


def is_live(spec: str | int) -> bool:
    """Whether ``spec``'s frames carry live capture times (camera, stream, push), not media time."""
    return source_kind(spec) in LIVE_KINDS


def file_path(spec: str) -> str:
    """The path of a ``file`` spec (``file://PATH`` -> ``PATH``)."""
    text = spec.strip()
    return text[len("file://"):] if text.lower().startswith("file://") else text
