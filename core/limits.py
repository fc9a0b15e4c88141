"""Plausible joint ranges per clinical channel (``calibrations/joint_limits.json``).

Ranges are ``[min, max]`` in degrees, in the OpenSim coordinate conventions the channels are
named after (``knee_angle_r`` positive = flexion, ...), keyed by the full channel name, sides
included. Every range lies within ``[-180, 180]``: a joint angle is never more than a half-turn.
The extractor uses them to keep its unwrapping on a plausible branch and to blank output
values outside them (``core.extractor``, docs/conventions.md "Plausibility"); they are not
clinical normal ranges. Loading validates every field and names the wrong one
(``SchemaError``); the file format is in ``calibrations/README.md``.
"""

from __future__ import annotations

import functools
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from core.schema import Field, SchemaError
from core.tables import CALIBRATIONS_DIR

__all__ = ["HALF_TURN", "JOINT_LIMITS_FILE", "JointLimits", "load_joint_limits", "parse_joint_limits"]

LIMITS_FORMAT = "joint-limits"
LIMITS_FORMAT_VERSION = 1
JOINT_LIMITS_FILE = CALIBRATIONS_DIR / "joint_limits.json"
HALF_TURN: tuple[float, float] = (-180.0, 180.0)
"""The widest range any channel may have, and the one a channel the file does not list gets
where a caller asks for a default."""

_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Validated joint limits: ``range(channel) -> (min_deg, max_deg)``."""

    id: str
    version: str
    title: str
    ranges: Mapping[str, tuple[float, float]]
    basis: Mapping[str, str]
    anatomical_ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    provenance: Mapping[str, str] = field(default_factory=dict)
    source_path: str = ""

    def range(self, channel: str) -> tuple[float, float]:
        """``(min, max)`` degrees of ``channel``; ``KeyError`` naming the known channels."""
        try:
            return self.ranges[channel]
        except KeyError:
            raise KeyError(f"joint limits {self.id!r} have no range for channel {channel!r}; "
                           f"they have {sorted(self.ranges)}") from None

    def anatomical(self, channel: str) -> tuple[float, float]:
        """The model's own ``(min, max)`` of ``channel`` before the file's margin (its
        ``anatomical`` field; ``range`` where the file gives none). ``KeyError`` as ``range``."""
        return self.anatomical_ranges.get(channel) or self.range(channel)

    def get(self, channel: str, default: tuple[float, float] | None = None) -> tuple[float, float] | None:
        """``range(channel)``, or ``default`` for a channel the file does not list."""
        return self.ranges.get(channel, default)

    def __contains__(self, channel: object) -> bool:
        return channel in self.ranges

    @property
    def channels(self) -> tuple[str, ...]:
        """The channel names with a range, in file order."""
        return tuple(self.ranges)


def load_joint_limits(path: str | Path | None = None) -> JointLimits:
    """The shipped joint limits (``calibrations/joint_limits.json``), or those at ``path``.

    Parsed once per path and cached (the result is immutable).
    """
    return _load(str(JOINT_LIMITS_FILE if path is None else Path(path).resolve()))


@functools.lru_cache(maxsize=8)
def _load(path: str) -> JointLimits:
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SchemaError(f"{p}: no such file") from None
    except json.JSONDecodeError as exc:
        raise SchemaError(f"{p.name}: not valid JSON: {exc}") from None
    return parse_joint_limits(data, doc=p.name, source_path=str(p))


def parse_joint_limits(data: Any, *, doc: str = "joint limits", source_path: str = "") -> JointLimits:
    """Validate a joint-limits document (already parsed JSON) and build ``JointLimits``."""
    top = Field(data, "", doc)
    top.only({"format", "format_version", "id", "version", "title", "provenance", "channels"})
    fmt = top.text("format")
    if fmt != LIMITS_FORMAT:
        raise top.fail(f"expected {LIMITS_FORMAT!r}, got {fmt!r}", "format")
    top.integer("format_version", (LIMITS_FORMAT_VERSION,))
    prov = top.child("provenance")
    prov_obj = prov.obj()
    prov.text("source")
    provenance = {}
    for key in prov_obj:
        provenance[key] = prov.text(key)
    chans = top.child("channels")
    if not chans.obj():
        raise chans.fail("expected at least one channel")
    ranges: dict[str, tuple[float, float]] = {}
    basis: dict[str, str] = {}
    anatomical: dict[str, tuple[float, float]] = {}
    for name in chans.obj():
        entry = chans.child(name)
        if not _NAME.match(name):
            raise entry.fail("expected a channel name in lower case (letters, digits, '_'), "
                             f"got {name!r}")
        entry.only({"range", "basis", "anatomical"})
        lo, hi = _range(entry, "range", HALF_TURN)
        ranges[name] = (lo, hi)
        basis[name] = entry.text("basis")
        if "anatomical" in entry.obj():
            anatomical[name] = _range(entry, "anatomical", (lo, hi))
    return JointLimits(
        id=top.text("id"), version=top.text("version"), title=top.text("title"),
        ranges=MappingProxyType(ranges), basis=MappingProxyType(basis),
        anatomical_ranges=MappingProxyType(anatomical),
        provenance=MappingProxyType(provenance), source_path=source_path,
    )


def _range(entry: Field, key: str, within: tuple[float, float]) -> tuple[float, float]:
    """``entry[key]`` as ``(min, max)`` with min < max, inside ``within`` (degrees)."""
    lo, hi = entry.numbers(key, 2)
    if not lo < hi:
        raise entry.fail(f"expected min < max, got [{lo:g}, {hi:g}]", key)
    if lo < within[0] or hi > within[1]:
        raise entry.fail(f"expected a range within [{within[0]:g}, {within[1]:g}] degrees, "
                         f"got [{lo:g}, {hi:g}]", key)
    return lo, hi
