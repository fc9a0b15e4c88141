"""What crosses Redis per stream: tagged messages on the stream's channel, and the JSON of a
relayed frame made from its msgpack.

A message is one tag byte and a body: ``f`` + the frame's msgpack bytes (exactly what a
msgpack viewer gets), ``h`` + the hello (UTF-8 JSON), ``e`` + why the stream ended (UTF-8).
"""

from __future__ import annotations

import json
import math
from typing import Any

import msgpack
import numpy as np

__all__ = ["END", "FRAME", "HELLO", "frame_json", "renamed_hello"]

FRAME, HELLO, END = b"f", b"h", b"e"


def frame_json(packed: bytes) -> str:
    """The JSON text of a msgpack angle frame, as ``protocol.encode_frame`` writes it: angles
    rounded to 4 decimals and keypoints to 3, NaN as null. Made from the msgpack's float32
    values, so a value may differ from the producer's own JSON in its last decimal."""
    doc: dict[str, Any] = msgpack.unpackb(packed, raw=False)
    doc["angles"] = _values(doc.get("angles"), 4)
    if "kp" in doc:
        doc["kp"] = None if doc["kp"] is None else _values(doc["kp"], 3)
    return json.dumps(doc, allow_nan=False)


def _values(raw: Any, digits: int) -> list[float | None]:
    if not isinstance(raw, bytes):
        return []
    values: list[float] = np.frombuffer(raw, dtype="<f4").astype(np.float64).tolist()
    return [None if math.isnan(v) else round(v, digits) for v in values]


def renamed_hello(hello: str, stream_id: str) -> str:
    """``hello`` naming the stream ``stream_id`` (a replica's ``live`` is ``live-<replica>`` elsewhere)."""
    doc = json.loads(hello)
    if doc.get("stream") == stream_id:
        return hello
    doc["stream"] = stream_id
    return json.dumps(doc, allow_nan=False)
