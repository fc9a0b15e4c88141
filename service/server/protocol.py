"""The angle-stream protocol, sans I/O: what goes over ``/ws/live`` and ``/ws/streams/{id}``.

docs/protocol.md is the reference for clients; this module is its implementation. No sockets,
no asyncio: it turns a stream's description into a ``hello`` and each ``AngleFrame`` into one
encoded message, once, for every client of that encoding.

Messages (version ``PROTOCOL_VERSION``):

- ``hello`` (always JSON text): protocol version, stream id, channel list in frame order (name,
  label, unit, role, clinical, plausible range), table id/version/status and whether it is clinical, filter,
  estimator, nominal rate. Sent first, again whenever the stream's layout changes, and again
  with the same layout once the rate is known or the filter redesigned (``same_layout``).
- ``frame``: ``seq`` (int, +1 per frame of this stream), ``t`` (capture time, float64 seconds
  on the stream's own clock), ``sent_ms`` (server wall-clock send time, integer milliseconds
  since the Unix epoch), ``age_ms`` (capture-to-send delay measured by the server, float, when
  the stream's clock is the server's monotonic clock, else null), ``valid``, ``reason``,
  ``reps`` (running repetition count of the stream), ``angles``, ``implausible`` (the hello
  indices of the channels whose value left their joint limits in this frame: NaN in ``angles``,
  to be shown as "out of range", never as a number; usually empty). Binary msgpack by default:
  ``angles`` is a ``bin`` of little-endian float32 in hello order, NaN where undefined. JSON
  on request: ``angles`` is a list with null for NaN. Times are never float32.
- Preview (opt-in, ``--preview``; docs/protocol.md "Preview"): the service's own stream adds
  ``keypoints`` (names, image size) to its ``hello`` and ``kp`` to each frame: the estimator's
  image keypoints, K * 3 little-endian float32 (x px, y px, confidence; NaN = unknown) as a
  ``bin``, a flat list with null in JSON, nil/null when the frame has none. Without the
  preview, neither key is present and the messages are exactly as above.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import msgpack
import numpy as np

from core.extractor import AngleFrame
from core.filters import FilterInfo
from core.limits import load_joint_limits
from core.tables import Channel, Table
from service.frames import Float, StreamInfo

__all__ = ["PROTOCOL_VERSION", "EncodedFrame", "Format", "encode_frame", "hello_message", "same_layout"]

PROTOCOL_VERSION = 1
Format = Literal["msgpack", "json"]


def _channel(ch: Channel, table_clinical: bool) -> dict[str, Any]:
    limits = load_joint_limits().get(ch.name)
    return {"name": ch.name, "label": ch.label, "unit": "deg", "role": ch.role,
            "clinical": bool(table_clinical and ch.clinical), "positive": ch.positive,
            "plausible": None if limits is None else [limits[0], limits[1]]}


def hello_message(*, stream_id: str, info: StreamInfo, table: Table, channels: Sequence[Channel],
                  filter: FilterInfo | None, nominal_rate_hz: float | None,
                  keypoints: bool = False) -> str:
    """The JSON ``hello`` for a stream (see module docstring); ``keypoints``: announce the
    stream's image keypoints (the preview), when its info names any."""
    clinical = table.is_clinical
    doc: dict[str, Any] = {
        "type": "hello",
        "protocol": PROTOCOL_VERSION,
        "stream": stream_id,
        "channels": [_channel(c, clinical) for c in channels],
        "table": {"id": table.id, "version": table.version, "status": table.status,
                  "clinical": clinical, "body_model": table.body_model},
        "estimator": info.estimator,
        "filter": None if filter is None else {
            "kind": filter.kind, "cutoff_hz": filter.effective_cutoff_hz,
            "design_rate_hz": filter.design_rate_hz, "note": filter.note},
        "nominal_rate_hz": nominal_rate_hz,
        "encoding": {"msgpack": "angles: bin, little-endian float32, NaN = undefined",
                     "json": "angles: list, null = undefined"},
    }
    if keypoints and info.keypoint_names:
        doc["keypoints"] = {"names": list(info.keypoint_names),
                            "image_size": None if info.image_size is None else list(info.image_size)}
    if not clinical:
        doc["warning"] = (f"table {table.id} is {table.status}: NOT VALIDATED, not for clinical use")
    return json.dumps(doc, allow_nan=False)


#: the hello's fields that describe the stream now rather than its layout (docs/protocol.md "hello")
_NOT_LAYOUT = ("filter", "nominal_rate_hz")


def same_layout(old: str | None, new: str) -> bool:
    """Whether hello ``new`` repeats ``old``'s layout, differing at most in filter and rate (its
    frames read as before: same channels, table, estimator, keypoints). False for no ``old``."""
    if old is None:
        return False
    a, b = json.loads(old), json.loads(new)
    for doc in (a, b):
        for key in _NOT_LAYOUT:
            doc.pop(key, None)
    return bool(a == b)


@dataclass(frozen=True, slots=True)
class EncodedFrame:
    """One frame encoded for both formats (JSON only when some client asked for it)."""

    msgpack: bytes
    json: str | None

    def for_format(self, fmt: Format) -> bytes | str:
        if fmt == "json":
            assert self.json is not None
            return self.json
        return self.msgpack


_local = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's msgpack packer (``msgpack.packb`` makes one per call: most of its cost for a
    frame; a packer resets after each ``pack``)."""
    packer: msgpack.Packer | None = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True)
    return packer


def encode_frame(frame: AngleFrame, *, seq: int, sent_ms: int, age_ms: float | None,
                 json_too: bool, reps: int = 0, with_keypoints: bool = False,
                 keypoints: Float | None = None) -> EncodedFrame:
    """Encode ``frame`` once as msgpack and, when ``json_too``, once as JSON.

    ``reps``: the stream's running repetition count (``core.analysis.repetitions``, knee or hip flexion).
    ``with_keypoints``: add ``kp``, the image ``keypoints`` ``[K, 3]`` (x px, y px, confidence)
    or None when the frame has none; without it the message has no ``kp`` key at all.
    """
    angles = frame.angles
    data = (angles.astype("<f4") if type(angles) is np.ndarray else np.asarray(angles, dtype="<f4")).tobytes()
    implausible = frame.implausible  # a tuple: msgpack and json write it as the list it is
    doc: dict[str, Any] = {
        "type": "frame", "seq": seq, "t": float(frame.t), "sent_ms": sent_ms, "age_ms": age_ms,
        "valid": bool(frame.valid), "reason": frame.reason, "reps": reps, "angles": data,
        "implausible": implausible,
    }
    kp = None
    if with_keypoints and keypoints is not None:
        kp = np.asarray(keypoints, dtype=np.float64).reshape(-1)
        kp = np.where(np.isfinite(kp), kp, np.nan)
    if with_keypoints:
        doc["kp"] = None if kp is None else kp.astype("<f4").tobytes()
    packed = _packer().pack(doc)
    text = None
    if json_too:
        values = [None if math.isnan(v) else round(v, 4) for v in np.asarray(frame.angles).tolist()]
        doc = {"type": "frame", "seq": seq, "t": float(frame.t), "sent_ms": sent_ms,
               "age_ms": age_ms, "valid": bool(frame.valid), "reason": frame.reason,
               "reps": reps, "angles": values, "implausible": implausible}
        if with_keypoints:
            doc["kp"] = None if kp is None else [None if math.isnan(v) else round(v, 3) for v in kp.tolist()]
        text = json.dumps(doc, allow_nan=False)
    return EncodedFrame(msgpack=packed, json=text)


def decode_frame(message: bytes | str) -> dict[str, Any]:
    """A client-side decoder (the reference client and the tests): angles as a float64 array,
    ``kp`` (when present and not null) as a float64 ``[K, 3]`` array."""
    if isinstance(message, bytes):
        doc: dict[str, Any] = msgpack.unpackb(message, raw=False)
        if doc.get("type") == "frame":
            doc["angles"] = np.frombuffer(doc["angles"], dtype="<f4").astype(np.float64)
            if doc.get("kp") is not None:
                doc["kp"] = np.frombuffer(doc["kp"], dtype="<f4").astype(np.float64).reshape(-1, 3)
        return doc
    doc = json.loads(message)
    if doc.get("type") == "frame":
        doc["angles"] = np.array([np.nan if v is None else v for v in doc["angles"]], dtype=np.float64)
        if doc.get("kp") is not None:
            doc["kp"] = np.array([np.nan if v is None else v for v in doc["kp"]],
                                 dtype=np.float64).reshape(-1, 3)
    return doc
