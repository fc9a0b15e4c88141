"""The ingest hello: ``parse_hello`` (``WS /ws/ingest``) and ``parse_camera_hello`` (``WS /ws/camera``)
check a connection's first message completely and say in ``HelloError`` why one is refused.

A valid ingest hello becomes an ``IngestSetup``: the stream's kind (``rotations`` or
``landmarks``), an optional stream name, its ``StreamInfo`` and its table. The table must be a
shipped one (an id, never a path); a named skeleton must be the table's body model; the
segments, rest pose and up axis must be what the extractor accepts (``AngleExtractor``'s own
construction checks). Landmark streams go through the body-model fit (``core.bodyfit``, table
``FIT_TABLE``) when the hello gives ``image_size`` (the fit needs the image landmarks in pixels),
as the server's camera does; without it, or with a landmark-rig table named, through the landmark
rig (``RIG_SKELETON``); ``IngestSetup.method`` and ``method_reason`` say which and why.
docs/protocol.md ("Ingest", "Browser camera") is the reference for clients.

Neither parser raises anything but ``HelloError``, whatever the text: JSON nested too deeply
(``RecursionError``), numbers too large for a float (``OverflowError``) and any other failure of
the checks become a refusal with a reason, never a server fault.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, ParamSpec, TypeVar

import numpy as np
from numpy.typing import NDArray

from core.extractor import AngleExtractor
from core.filters import FilterSpec
from core.rig.landmark_rig import LANDMARKS, SEGMENTS
from core.tables import SchemaError, Table, load_table, shipped_skeletons, shipped_tables
from service.frames import StreamInfo
from service.server.ingest.decoders import is_number
from service.server.protocol import PROTOCOL_VERSION

__all__ = ["CLOSE_POLICY", "FIT_BODY_MODEL", "FIT_SKELETON", "FIT_TABLE", "RIG_SKELETON", "RIG_TABLE",
           "HelloError", "IngestSetup", "Kind", "Method", "parse_camera_hello", "parse_hello"]

CLOSE_POLICY = 1008  # a refused hello or access
Float = NDArray[np.float64]
Kind = Literal["rotations", "landmarks"]
Method = Literal["fit", "rig"]  # how a landmarks stream becomes segment rotations
#: The rig's stream layout: what a ``landmarks`` connection without ``image_size`` (and the browser
#: camera) produces.
RIG_SKELETON, RIG_TABLE = "MediaPipeRig", "mediapipe_landmarks"
#: The body-model fit's layout (as the server camera's ``mediapipe_fit`` estimator): what a
#: ``landmarks`` connection with ``image_size`` produces. ``FIT_SKELETON`` is the skeleton file.
FIT_BODY_MODEL, FIT_SKELETON, FIT_TABLE = "MediaPipeFit", "mediapipe_fit", "mediapipe_fit"
NO_IMAGE_SIZE = ("landmark rig: the hello gave no image_size, which the body-model fit needs (send "
                 "image_size [width, height] and each frame's image landmarks for the fit)")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_SEGMENT = re.compile(r"[^\x00-\x1f]{1,64}")
_SHOWN = 60  # characters of a client's value quoted in a reason
_P = ParamSpec("_P")
_T = TypeVar("_T")


class HelloError(ValueError):
    """A hello (or the admission of a connection) is refused; ``code`` is the close code."""

    def __init__(self, reason: str, code: int = CLOSE_POLICY) -> None:
        super().__init__(reason)
        self.code = code


@dataclass(frozen=True, slots=True)
class IngestSetup:
    """What a valid hello declared: the stream's layout and its table; for ``landmarks``, the
    ``method`` (body-model fit or landmark rig) and why (``method_reason``, a sentence for the
    client's ``ready``); ``notice`` is a warning for the client (the fit not used for want of
    ``image_size``), or None."""

    kind: Kind
    name: str | None
    info: StreamInfo
    table: Table
    method: Method | None = None
    method_reason: str | None = None
    notice: str | None = None


_HELLO_KEYS: dict[str, frozenset[str]] = {
    "rotations": frozenset({"type", "protocol", "kind", "stream", "estimator", "skeleton", "segments",
                            "rest", "up", "table"}),
    "landmarks": frozenset({"type", "protocol", "kind", "stream", "estimator", "skeleton", "table",
                            "image_size"}),
}


def _refusing(parse: Callable[_P, _T]) -> Callable[_P, _T]:
    """``parse`` raising only ``HelloError``: whatever else a check raises becomes a refusal."""

    @functools.wraps(parse)
    def guarded(*args: _P.args, **kwargs: _P.kwargs) -> _T:
        try:
            return parse(*args, **kwargs)
        except HelloError:
            raise
        except (RecursionError, ValueError, TypeError, OverflowError, ArithmeticError, LookupError) as exc:
            raise HelloError(f"hello: not a valid hello ({type(exc).__name__}: {_show(str(exc))})") from None

    return guarded


def _show(value: object) -> str:
    """``repr(value)`` cut to a few dozen characters (a reason never echoes a whole message)."""
    try:
        text = repr(value)
    except RecursionError:  # pragma: no cover - JSON values nest at most as deep as json.loads allows
        text = f"<a {type(value).__name__} nested too deeply>"
    return text if len(text) <= _SHOWN else text[:_SHOWN - 3] + "..."


def _load_json(text: str) -> Any:
    """``json.loads`` whose failures (invalid, nested too deeply) are ``HelloError``."""
    try:
        return json.loads(text)
    except RecursionError:
        raise HelloError("hello: JSON nested too deeply; a hello is one flat JSON object") from None
    except ValueError as exc:
        raise HelloError(f"hello: not JSON ({_show(str(exc))})") from None


@_refusing
def parse_hello(text: str, *, max_segments: int = 256) -> IngestSetup:
    """Validate an ingest hello completely (see module docstring); ``HelloError`` says why not."""
    doc = _load_json(text)
    if not isinstance(doc, dict):
        raise HelloError(f"hello: expected a JSON object, got {type(doc).__name__}")
    if doc.get("type") != "hello":
        raise HelloError(f"hello: expected type 'hello' first, got {_show(doc.get('type'))}")
    if doc.get("protocol") != PROTOCOL_VERSION:
        raise HelloError(f"protocol: this server speaks {PROTOCOL_VERSION}, got {_show(doc.get('protocol'))}")
    kind = doc.get("kind")
    if not isinstance(kind, str) or kind not in _HELLO_KEYS:
        raise HelloError(f"kind: expected 'rotations' or 'landmarks', got {_show(kind)}")
    unknown = sorted(set(doc) - _HELLO_KEYS[kind])
    if unknown:
        raise HelloError(f"hello: unknown field(s) {_show(unknown)} for kind {kind!r}; expected some of "
                         f"{sorted(_HELLO_KEYS[kind])}")
    name = _stream_name(doc.get("stream"))
    estimator = doc.get("estimator", "ingest" if kind == "rotations" else "browser-mediapipe")
    if not (isinstance(estimator, str) and _NAME.fullmatch(estimator)):
        raise HelloError(f"estimator: expected a short name (letters, digits, '_', '.', '-'), got "
                         f"{_show(estimator)}")
    if kind == "landmarks":
        return _landmark_setup(doc, name, estimator)
    table = _hello_table(doc.get("table"))
    body_model = _hello_skeleton(doc.get("skeleton"), table)
    segments = _segments(doc.get("segments"), max_segments)
    rest = _rest(doc.get("rest"), len(segments))
    up = _up(doc.get("up"))
    info = StreamInfo(estimator=estimator, skeleton=body_model, table=table.id, segments=segments,
                      rest=rest, up=up)
    _check_layout(table, info)
    return IngestSetup(kind="rotations", name=name, info=info, table=table)


def _landmark_setup(doc: dict[str, Any], name: str | None, estimator: str) -> IngestSetup:
    """A ``landmarks`` hello's setup: the fit when ``image_size`` is given (unless a rig table is
    named), else the rig; the estimator's name gains ``-fit`` for the fit."""
    size = _image_size(doc.get("image_size"))
    named = doc.get("table")
    table = _hello_table(named or (FIT_TABLE if size is not None else RIG_TABLE))
    body_model = _hello_skeleton(doc.get("skeleton"), table)
    if body_model == FIT_BODY_MODEL:
        if size is None:
            raise HelloError(f"table: {table.id!r} is the body-model fit's, which needs image_size [width, "
                             f"height] (the image landmarks are normalised to it); send image_size, or use "
                             f"the landmark rig's table {RIG_TABLE!r}")
        fitted = estimator if estimator.endswith("-fit") else f"{estimator}-fit"
        info = StreamInfo(estimator=fitted, skeleton=FIT_SKELETON, table=table.id, segments=SEGMENTS,
                          keypoint_names=LANDMARKS, image_size=size)
        _check_layout(table, info)
        return IngestSetup(kind="landmarks", name=name, info=info, table=table, method="fit",
                           method_reason="image_size given: the body-model fit on the image and world "
                                         "landmarks (core.bodyfit, as the server's camera)")
    if body_model != RIG_SKELETON:
        raise HelloError(f"table: {table.id!r} is for body model {body_model}; landmark frames go through "
                         f"the body-model fit ({FIT_BODY_MODEL}, table {FIT_TABLE!r}, with image_size) or "
                         f"the landmark rig ({RIG_SKELETON}, e.g. table {RIG_TABLE!r})")
    info = StreamInfo(estimator=estimator, skeleton=body_model, table=table.id, segments=SEGMENTS,
                      keypoint_names=LANDMARKS, image_size=size)
    _check_layout(table, info)
    if size is None:
        return IngestSetup(kind="landmarks", name=name, info=info, table=table, method="rig",
                           method_reason=NO_IMAGE_SIZE, notice=NO_IMAGE_SIZE)
    return IngestSetup(kind="landmarks", name=name, info=info, table=table, method="rig",
                       method_reason=f"table {table.id!r} is the landmark rig's (named in the hello)")


@_refusing
def parse_camera_hello(text: str) -> tuple[str | None, Table]:
    """A browser camera's hello: ``{"type": "hello", "protocol": 1, "stream"?, "table"?}`` ->
    (stream name or None, the table: a landmark-rig table, default mediapipe_landmarks)."""
    doc = _load_json(text)
    if not isinstance(doc, dict) or doc.get("type") != "hello":
        raise HelloError("hello: expected a JSON object with type 'hello' first")
    if doc.get("protocol") != PROTOCOL_VERSION:
        raise HelloError(f"protocol: this server speaks {PROTOCOL_VERSION}, got {_show(doc.get('protocol'))}")
    unknown = sorted(set(doc) - {"type", "protocol", "stream", "table"})
    if unknown:
        raise HelloError(f"hello: unknown field(s) {_show(unknown)}; expected some of ['protocol', 'stream', "
                         f"'table', 'type']")
    name = _stream_name(doc.get("stream"))
    table = _hello_table(doc.get("table") or RIG_TABLE)
    if table.body_model != RIG_SKELETON:
        raise HelloError(f"table: {table.id!r} is for body model {table.body_model}; the camera's estimator "
                         f"gives landmark-rig segments ({RIG_SKELETON}), e.g. table {RIG_TABLE!r}")
    _check_layout(table, StreamInfo(estimator="camera", skeleton=RIG_SKELETON, table=table.id,
                                    segments=SEGMENTS))
    return name, table


def _stream_name(name: object) -> str | None:
    if name is None or (isinstance(name, str) and _NAME.fullmatch(name)):
        return name
    raise HelloError(f"stream: expected 1-64 letters, digits, '_', '.', '-' (starting with a letter or "
                     f"digit), got {_show(name)}")


def _hello_table(value: object) -> Table:
    if value is None:
        raise HelloError(f"table: required for kind 'rotations' (one of {sorted(shipped_tables())})")
    if not isinstance(value, str) or value not in shipped_tables():  # ids only, never a path
        raise HelloError(f"table: no table {_show(value)}; this server has {sorted(shipped_tables())}")
    try:
        return load_table(value)
    except (SchemaError, ValueError, OSError) as exc:  # pragma: no cover - a broken installation
        raise HelloError(f"table: {value!r} cannot be loaded ({exc})") from None


def _hello_skeleton(value: object, table: Table) -> str:
    """The table's body model; a named skeleton (file id or body model) must be the same one."""
    body_model = table.body_model
    if value is None:
        return body_model
    files = {path.stem: model for model, path in shipped_skeletons().items()}
    model = files.get(value) if isinstance(value, str) else None
    model = model or (value if isinstance(value, str) and value in shipped_skeletons() else None)
    if model is None:
        raise HelloError(f"skeleton: unknown {_show(value)}; known are {sorted(files)} (or their body models "
                         f"{sorted(files.values())})")
    if model != body_model:
        raise HelloError(f"skeleton: {value!r} ({model}) does not match table {table.id!r}, which is for "
                         f"body model {body_model}")
    return body_model


def _segments(value: object, max_segments: int) -> tuple[str, ...]:
    if not isinstance(value, list) or not value:
        raise HelloError("segments: expected a non-empty list of segment names (the rows of R)")
    if len(value) > max_segments:
        raise HelloError(f"segments: {len(value)} names exceed the limit of {max_segments}")
    bad = [v for v in value if not (isinstance(v, str) and _SEGMENT.fullmatch(v))]
    if bad:
        raise HelloError(f"segments: expected names of 1-64 printable characters, got {_show(bad[:3])}")
    dup = sorted({v for v in value if value.count(v) > 1})[:8]
    if dup:
        raise HelloError(f"segments: names must be unique, {dup} repeat")
    return tuple(value)


def _rest(value: object, n: int) -> Float | None:
    if value is None:
        return None
    try:
        rest = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise HelloError(f"rest: expected [{n}][3][3] numbers (one rotation per segment) or null") from None
    if rest.shape != (n, 3, 3):
        raise HelloError(f"rest: expected shape [{n}, 3, 3] (one rotation per segment), got "
                         f"{list(rest.shape)}")
    if not np.isfinite(rest).all():
        raise HelloError("rest: expected finite numbers (one rotation per segment)")
    return rest


def _up(value: object) -> tuple[float, float, float] | None:
    if value is None:
        return None
    if isinstance(value, list) and len(value) == 3 and all(is_number(v) for v in value):
        with contextlib.suppress(OverflowError):
            up = (float(value[0]), float(value[1]), float(value[2]))
            if all(math.isfinite(v) for v in up):
                return up
    raise HelloError(f"up: expected [x, y, z] (a unit vector of finite numbers) or null, got {_show(value)}")


def _image_size(value: object) -> tuple[int, int] | None:
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 16384 for v in value)):
        raise HelloError(f"image_size: expected [width, height] in pixels or null, got {_show(value)}")
    return (value[0], value[1])


#: layouts that passed ``_check_layout``: (id of the table, segments, rest pose bytes, up) -> that
#: table, held so that its id is not reused while the entry stands (tables are parsed once per
#: content of their file, ``core.tables``, so every stream of a layout meets the same table object)
_LAYOUTS_OK: dict[tuple[int, tuple[str, ...], bytes | None, tuple[float, float, float] | None], Table] = {}
_LAYOUTS_MAX = 64


def _check_layout(table: Table, info: StreamInfo) -> None:
    """The extractor's own construction checks: segments cover the table, rest pose, up axis.
    A layout that passed once with this table passes without building the extractor again
    (about 1 ms, most of a landmark hello's checks, once per connecting patient)."""
    rest = None if info.rest is None else np.ascontiguousarray(info.rest, dtype=np.float64).tobytes()
    key = (id(table), info.segments, rest, info.up)
    if _LAYOUTS_OK.get(key) is table:
        return
    try:
        AngleExtractor(table, segments=info.segments, rest=info.rest, up=info.up,
                       filter=FilterSpec(kind="none"))
    except ValueError as exc:
        reason = str(exc)
        strangers = sorted(set(info.segments) - set(table.skeleton.segment_names))
        if reason.startswith("stream lacks") and strangers:
            reason += f" (not names of {table.body_model}'s skeleton: {strangers[:8]})"
        raise HelloError(reason) from None
    if len(_LAYOUTS_OK) >= _LAYOUTS_MAX:
        _LAYOUTS_OK.clear()
    _LAYOUTS_OK[key] = table
