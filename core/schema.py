"""A small typed reader for JSON documents that names the offending field on every error.

Used by the skeleton and calibration-table loaders: every value is read through a ``Field``
that knows its path (``joints[0] (hip).e1``), so a bad file fails with a message such as
``soma_gemx.json: joints[0] (hip).e1: expected a unit vector (|e| = 1 ± 0.002), got |e| = 0.871``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping
from typing import Any

from core.rotations import check_unit_vector

__all__ = ["UNIT_ULPS", "Field", "SchemaError"]

#: ``Field.unit_vector`` leaves a vector whose norm is within this of 1 untouched. Dividing by a
#: norm that rounds to 1 ± 1 ulp would move its last digits on every load, and differently on
#: machines whose norm rounds differently. One normalisation leaves a norm within 1 ulp of 1.
UNIT_ULPS = 8 * sys.float_info.epsilon


class SchemaError(ValueError):
    """A document does not follow its schema; the message names the file and the field."""


class Field:
    """A JSON value at a named path. Getters raise ``SchemaError`` naming ``path.key``."""

    __slots__ = ("doc", "path", "value")

    def __init__(self, value: Any, path: str, doc: str) -> None:
        self.value = value
        self.path = path
        self.doc = doc

    def fail(self, message: str, key: str | None = None) -> SchemaError:
        where = self.path if key is None else (f"{self.path}.{key}" if self.path else key)
        return SchemaError(f"{self.doc}: {where or '(top level)'}: {message}")

    # -- structure -------------------------------------------------------------------------
    def obj(self) -> Mapping[str, Any]:
        if not isinstance(self.value, Mapping):
            raise self.fail(f"expected an object, got {type(self.value).__name__}")
        return self.value

    def only(self, allowed: Iterable[str]) -> None:
        """Reject keys outside ``allowed`` (catches typos such as ``offest_deg``)."""
        extra = sorted(set(self.obj()) - set(allowed))
        if extra:
            raise self.fail(f"unknown field(s) {extra}; allowed: {sorted(allowed)}")

    def has(self, key: str) -> bool:
        return key in self.obj()

    def child(self, key: str, label: str | None = None) -> Field:
        obj = self.obj()
        if key not in obj:
            raise self.fail("required field is missing", key)
        path = f"{self.path}.{key}" if self.path else key
        return Field(obj[key], path + (f" ({label})" if label else ""), self.doc)

    def items(self, key: str, *, min_len: int = 0) -> list[Field]:
        f = self.child(key)
        if not isinstance(f.value, list):
            raise f.fail(f"expected a list, got {type(f.value).__name__}")
        if len(f.value) < min_len:
            raise f.fail(f"expected at least {min_len} entries, got {len(f.value)}")
        return [Field(v, f"{f.path}[{i}]", self.doc) for i, v in enumerate(f.value)]

    def labelled(self, label: str) -> Field:
        return Field(self.value, f"{self.path} ({label})", self.doc)

    # -- scalars ---------------------------------------------------------------------------
    def text(self, key: str, *, optional: bool = False, default: str | None = None) -> Any:
        if optional and key not in self.obj():
            return default
        f = self.child(key)
        if not isinstance(f.value, str) or not f.value:
            raise f.fail(f"expected a non-empty string, got {f.value!r}")
        return f.value

    def enum(self, key: str, allowed: Iterable[str], *, optional: bool = False) -> Any:
        if optional and key not in self.obj():
            return None
        value = self.text(key)
        allowed = tuple(allowed)
        if value not in allowed:
            raise self.fail(f"expected one of {list(allowed)}, got {value!r}", key)
        return value

    def num(self, key: str, *, optional: bool = False) -> float | None:
        if optional and (key not in self.obj() or self.obj()[key] is None):
            return None
        f = self.child(key)
        return f.as_num()

    def as_num(self) -> float:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(f"expected a finite number, got {v!r}")
        return float(v)

    def integer(self, key: str, allowed: Iterable[int] | None = None, *, optional: bool = False) -> Any:
        if optional and (key not in self.obj() or self.obj()[key] is None):
            return None
        f = self.child(key)
        v = f.value
        if isinstance(v, bool) or not isinstance(v, int):
            raise f.fail(f"expected an integer, got {v!r}")
        if allowed is not None and v not in tuple(allowed):
            raise f.fail(f"expected one of {list(allowed)}, got {v}")
        return v

    def numbers(self, key: str, length: int) -> tuple[float, ...]:
        f = self.child(key)
        if not isinstance(f.value, list) or len(f.value) != length:
            n = len(f.value) if isinstance(f.value, list) else type(f.value).__name__
            raise f.fail(f"expected a list of {length} finite numbers, got {n}")
        return tuple(Field(v, f"{f.path}[{i}]", self.doc).as_num() for i, v in enumerate(f.value))

    def unit_vector(self, key: str) -> tuple[float, float, float]:
        """Three numbers of norm 1 ± 0.002, normalised; a vector already unit to within
        ``UNIT_ULPS`` is returned as written, so normalising a normalised vector changes nothing."""
        vals = self.numbers(key, 3)
        try:
            unit = check_unit_vector(vals, name=key)
        except ValueError as exc:
            raise self.fail(str(exc).removeprefix(f"{key}: "), key) from None
        if abs(math.hypot(*vals) - 1.0) <= UNIT_ULPS:
            return (vals[0], vals[1], vals[2])
        return (float(unit[0]), float(unit[1]), float(unit[2]))
