"""Skeletons and calibration tables: the body-model-specific data of the method, as files.

A *skeleton* file (``calibrations/skeletons/*.json``) declares a body model: its segment name
for each anatomical role, its default world up axis, the pelvis forward axis and whether its
rest pose is the neutral pose. A *calibration table* (``calibrations/*.json``) holds, per joint,
the parent/child segment names, the axes ``e1, e2, e3`` and per output channel the weights,
offset and per-side signs (paper, Appendix A). Both formats are documented in
``calibrations/README.md``. Loading validates everything and raises ``SchemaError`` naming the
file and field; nothing here computes angles.

Besides the command lines, only the file formats (this module, ``core.io.recording``,
``core.io.motfile``) and the calibration toolkit's inputs and outputs read or write files.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar, cast

import calibrations
from core.calibration.thresholds import DEFAULT_THRESHOLDS, ValidationThresholds
from core.schema import Field, SchemaError

__all__ = [
    "ROLES",
    "SIDES",
    "Channel",
    "ChannelSpec",
    "JointSpec",
    "SchemaError",
    "Skeleton",
    "Table",
    "load_skeleton",
    "load_table",
    "shipped_tables",
    "skeleton_for",
]

Side = Literal["r", "l"] | None
Role = Literal["clinical", "informational"]
Regime = Literal["strong", "moderate", "limited"]
Status = Literal["published", "validated", "geometric", "uncalibrated"]

#: Output order and suffix of bilateral joints (OpenSim style: hip_flexion_r, hip_flexion_l).
SIDES: tuple[Side, ...] = ("r", "l")
SIDE_WORDS = {"r": "right", "l": "left"}
#: Anatomical roles a skeleton names a segment for (paper Table D1 uses these pairings).
ROLES = (
    "pelvis", "chest",
    "upper_leg_l", "upper_leg_r", "lower_leg_l", "lower_leg_r", "foot_l", "foot_r",
    "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r",
)
STATUSES: tuple[str, ...] = ("published", "validated", "geometric", "uncalibrated")
CLINICAL_STATUSES = frozenset({"published", "validated"})
TABLE_FORMAT, SKELETON_FORMAT, FORMAT_VERSION = "clinical-angle-table", "skeleton", 1
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")

CALIBRATIONS_DIR = Path(calibrations.__file__).resolve().parent
SKELETONS_DIR = CALIBRATIONS_DIR / "skeletons"


@dataclass(frozen=True, slots=True)
class Skeleton:
    """A body model's segment naming and world conventions.

    ``up`` is the default world up axis of the estimator's output frame (a stream may override
    it); ``pelvis_forward`` is the pelvis segment's anterior axis in its own frame.
    ``rest_pose`` is ``"identity"`` when the body model's rest pose is the neutral pose (local
    rest rotations are identity) or ``"from_stream"`` when the stream must supply it.
    """

    body_model: str
    roles: Mapping[str, str]
    up: tuple[float, float, float]
    pelvis_forward: tuple[float, float, float]
    rest_pose: Literal["identity", "from_stream"]
    description: str = ""
    source: str = ""

    @property
    def segment_names(self) -> frozenset[str]:
        return frozenset(self.roles.values())


@dataclass(frozen=True, slots=True)
class ChannelSpec:
    """One output angle of a joint as the table defines it.

    ``theta = s * (w . c) + delta`` with ``c = (c0, c1, c2)`` in degrees (source
    ``components``), or ``theta = s * yaw + delta`` for the pelvis travel-direction surrogate
    (source ``travel_yaw``). ``s`` is ``sign[side]`` for every channel, central ones included.
    ``component`` is the paper's Table A1 index, kept as provenance.
    """

    name: str
    label: str
    role: Role
    source: Literal["components", "travel_yaw"]
    weights: tuple[float, float, float]
    offset_deg: float
    sign: Mapping[Side, int]
    component: int | None
    positive: str
    regime: Regime | None
    heldout: Mapping[Side, Mapping[str, float]] = field(default_factory=dict)
    notes: str = ""


@dataclass(frozen=True, slots=True)
class JointSpec:
    """A parent/child segment pair with its decomposition axes (parent-frame coordinates).

    ``parent[side]`` is None for the pelvis (the root: its motion is taken relative to the
    world, heading removed). Axes are unit length but deliberately not orthogonalised.
    """

    name: str
    sides: tuple[Side, ...]
    parent: Mapping[Side, str | None]
    child: Mapping[Side, str]
    e1: tuple[float, float, float]
    e2: tuple[float, float, float]
    e3: tuple[float, float, float]
    channels: tuple[ChannelSpec, ...]

    @property
    def is_root(self) -> bool:
        return all(p is None for p in self.parent.values())


@dataclass(frozen=True, slots=True)
class Channel:
    """One output channel as a stream announces it (name, label, unit, role, accuracy)."""

    name: str
    label: str
    joint: str
    side: Side
    role: Role
    clinical: bool
    regime: Regime | None
    positive: str
    heldout_mae_deg: float | None
    unit: str = "deg"


@dataclass(frozen=True, slots=True)
class Table:
    """A loaded, validated calibration table for one body model (and estimator)."""

    id: str
    version: str
    title: str
    body_model: str
    estimator: str
    status: Status
    skeleton: Skeleton
    joints: tuple[JointSpec, ...]
    provenance: Mapping[str, Any]
    source_path: str = ""

    @property
    def is_clinical(self) -> bool:
        """Only published or held-out validated tables may present clinical numbers."""
        return self.status in CLINICAL_STATUSES

    @property
    def segment_names(self) -> tuple[str, ...]:
        """Every segment the table reads, in first-use order."""
        names: dict[str, None] = {}
        for joint in self.joints:
            for side in joint.sides:
                parent = joint.parent[side]
                if parent is not None:
                    names[parent] = None
                names[joint.child[side]] = None
        return tuple(names)

    @property
    def channels(self) -> tuple[Channel, ...]:
        """Output channels in output order: joints in file order, sides r then l, channels."""
        out: list[Channel] = []
        for joint in self.joints:
            for side in joint.sides:
                for ch in joint.channels:
                    held = ch.heldout.get(side, {})
                    out.append(
                        Channel(
                            name=ch.name if side is None else f"{ch.name}_{side}",
                            label=ch.label if side is None else f"{ch.label} ({SIDE_WORDS[side]})",
                            joint=joint.name,
                            side=side,
                            role=ch.role,
                            clinical=ch.role == "clinical" and self.is_clinical,
                            regime=ch.regime,
                            positive=ch.positive,
                            heldout_mae_deg=held.get("mae_deg"),
                        )
                    )
        return tuple(out)


# -- skeletons -------------------------------------------------------------------------------


def load_skeleton(path: str | Path) -> Skeleton:
    """Read and validate a skeleton file (parsed once per content of the file, ``_parsed``)."""
    p = Path(path)
    return _parsed("skeleton", p, lambda data: parse_skeleton(data, doc=p.name))


def parse_skeleton(data: Any, *, doc: str = "skeleton") -> Skeleton:
    top = Field(data, "", doc)
    top.only({"format", "format_version", "body_model", "description", "up", "pelvis_forward",
              "rest_pose", "roles", "source"})
    _check_format(top, SKELETON_FORMAT)
    roles_f = top.child("roles")
    roles_f.only(ROLES)
    roles = {role: roles_f.text(role) for role in ROLES}
    dup = sorted({n for n in roles.values() if list(roles.values()).count(n) > 1})
    if dup:
        raise roles_f.fail(f"segment name(s) {dup} given to more than one role")
    return Skeleton(
        body_model=top.text("body_model"),
        roles=roles,
        up=top.unit_vector("up"),
        pelvis_forward=top.unit_vector("pelvis_forward"),
        rest_pose=top.enum("rest_pose", ("identity", "from_stream")),
        description=top.text("description", optional=True, default=""),
        source=top.text("source", optional=True, default=""),
    )


def shipped_skeletons() -> dict[str, Path]:
    """Body model name -> skeleton file, for every file in ``calibrations/skeletons``."""
    found: dict[str, Path] = {}
    for p in sorted(SKELETONS_DIR.glob("*.json")):
        body_model = _parsed("body_model", p, lambda data: data.get("body_model"))
        if isinstance(body_model, str):
            found[body_model] = p
    return found


def skeleton_for(body_model: str) -> Skeleton:
    """The shipped skeleton of ``body_model``; ``SchemaError`` if no skeleton declares it."""
    known = shipped_skeletons()
    if body_model not in known:
        raise SchemaError(f"unknown body model {body_model!r}: known are {sorted(known)}")
    return load_skeleton(known[body_model])


# -- tables ----------------------------------------------------------------------------------


def shipped_tables() -> dict[str, Path]:
    """Table id -> file for the tables in ``calibrations/`` (``joint_limits.json`` is not one:
    ``core.limits``)."""
    return {p.stem: p for p in sorted(CALIBRATIONS_DIR.glob("*.json")) if p.stem != "joint_limits"}


def load_table(name_or_path: str | Path, *, skeleton: Skeleton | None = None) -> Table:
    """Load a table by shipped id (``"soma_gemx"``) or path, validating every field.

    The body model's skeleton is looked up among the shipped ones unless given.
    """
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        tables = shipped_tables()
        if str(name_or_path) not in tables:
            raise SchemaError(f"no table {str(name_or_path)!r}: shipped are {sorted(tables)}")
        p = tables[str(name_or_path)]
    if skeleton is not None:
        return parse_table(_read_json(p), doc=p.name, skeleton=skeleton, source_path=str(p))
    return _parsed("table", p, lambda data: parse_table(data, doc=p.name, source_path=str(p)))


def parse_table(
    data: Any, *, doc: str = "table", skeleton: Skeleton | None = None, source_path: str = ""
) -> Table:
    """Validate a table document (already parsed JSON) and build a ``Table``."""
    top = Field(data, "", doc)
    top.only({"format", "format_version", "id", "version", "title", "body_model", "estimator",
              "status", "joints", "provenance"})
    _check_format(top, TABLE_FORMAT)
    body_model = top.text("body_model")
    if skeleton is None:
        try:
            skeleton = skeleton_for(body_model)
        except SchemaError as exc:
            raise top.fail(str(exc), "body_model") from None
    elif skeleton.body_model != body_model:
        raise top.fail(f"table is for {body_model!r}, skeleton for {skeleton.body_model!r}",
                       "body_model")
    joints = tuple(_parse_joint(f, skeleton) for f in top.items("joints", min_len=1))
    _check_unique(top, [j.name for j in joints], "joint name")
    _check_unique(top, [f"{c.name}_{s}" if s else c.name
                        for j in joints for s in j.sides for c in j.channels], "channel name")
    roots = [j.name for j in joints if j.is_root]
    if len(roots) > 1:
        raise top.fail(f"at most one root joint (parent null) is allowed, got {roots}", "joints")
    provenance = top.child("provenance").obj()
    top.child("provenance").text("source")
    status = top.enum("status", STATUSES)
    if status == "validated":
        _check_validated(top, joints)
    return Table(
        id=top.text("id"),
        version=top.text("version"),
        title=top.text("title"),
        body_model=body_model,
        estimator=top.text("estimator"),
        status=status,
        skeleton=skeleton,
        joints=joints,
        provenance=dict(provenance),
        source_path=source_path,
    )


def _recorded_thresholds(prov: Field) -> ValidationThresholds:
    """``provenance.acceptance.thresholds`` where a fit recorded them, else the defaults."""
    if not prov.has("acceptance"):
        return DEFAULT_THRESHOLDS
    acceptance = prov.child("acceptance")
    acceptance.obj()
    if not acceptance.has("thresholds"):
        return DEFAULT_THRESHOLDS
    f = acceptance.child("thresholds")
    try:
        return ValidationThresholds.from_mapping(f.obj())
    except ValueError as exc:
        raise f.fail(str(exc)) from None


def _check_validated(top: Field, joints: tuple[JointSpec, ...]) -> None:
    """A ``validated`` table must have earned it (``core.calibration.thresholds``): every clinical
    channel's stored held-out result passes the recorded (else default) thresholds, and the
    evaluation's subject count, where ``provenance.metrics`` states it, is enough."""
    prov = top.child("provenance")
    thresholds = _recorded_thresholds(prov)
    advice = "give the failing channel role 'informational' or the table a non-clinical status"
    metrics = prov.obj().get("metrics")
    if isinstance(metrics, Mapping) and "subjects" in metrics:
        failed = thresholds.evaluation_failures(metrics["subjects"])
        if failed:
            raise prov.fail(f"status 'validated' needs {thresholds.describe()}; {failed[0]}",
                            "metrics.subjects")
    for jf, joint in zip(top.items("joints"), joints, strict=True):
        for cf, ch in zip(jf.labelled(joint.name).items("channels"), joint.channels, strict=True):
            if ch.role != "clinical":
                continue
            for side, entry in ch.heldout.items():
                reasons = thresholds.channel_failures(entry)
                if reasons:
                    raise cf.labelled(ch.name).fail(
                        f"status 'validated' but this clinical channel's held-out result fails "
                        f"{thresholds.describe()}: {'; '.join(reasons)}; {advice}",
                        "heldout" if side is None else f"heldout.{side}")


def _parse_joint(f: Field, skeleton: Skeleton) -> JointSpec:
    name = f.text("name")
    f = f.labelled(name)
    f.only({"name", "sides", "parent", "child", "e1", "e2", "e3", "channels", "notes"})
    if not _NAME.match(name):
        raise f.fail(f"expected a lower-case identifier, got {name!r}", "name")
    sides: tuple[Side, ...] = (None,)
    if f.has("sides"):
        sides_f = f.child("sides")
        listed = sides_f.value
        if listed is not None:
            if not (isinstance(listed, list) and sorted(listed) == ["l", "r"]):
                raise sides_f.fail(f'expected ["r", "l"] or null, got {listed!r}')
            sides = SIDES
    parent = _per_side(f, "parent", sides, nullable=True)
    child = _per_side(f, "child", sides, nullable=False)
    known = skeleton.segment_names
    for key, names in (("parent", parent), ("child", child)):
        for side, seg in names.items():
            if seg is not None and seg not in known:
                where = key if side is None else f"{key}.{side}"
                raise f.fail(f"segment {seg!r} is not in the {skeleton.body_model} skeleton "
                             f"(known: {sorted(known)})", where)
    is_root = any(p is None for p in parent.values())
    if is_root and sides != (None,):
        raise f.fail("the root joint (parent null) is central: it has no sides", "sides")
    channels = tuple(
        _parse_channel(c, sides, is_root) for c in f.items("channels", min_len=1)
    )
    return JointSpec(
        name=name, sides=sides, parent=parent, child=child,
        e1=f.unit_vector("e1"), e2=f.unit_vector("e2"), e3=f.unit_vector("e3"),
        channels=channels,
    )


def _parse_channel(f: Field, sides: tuple[Side, ...], is_root: bool) -> ChannelSpec:
    name = f.text("name")
    f = f.labelled(name)
    f.only({"name", "label", "role", "source", "component", "weights", "offset_deg", "sign",
            "positive", "regime", "heldout", "in_sample_r", "notes"})
    if not _NAME.match(name):
        raise f.fail(f"expected a lower-case identifier, got {name!r}", "name")
    role = f.enum("role", ("clinical", "informational"))
    source: Literal["components", "travel_yaw"] = (
        f.enum("source", ("components", "travel_yaw"), optional=True) or "components")
    if source == "travel_yaw" and not is_root:
        raise f.fail("source 'travel_yaw' is only defined for the root (pelvis) joint", "source")
    if source == "components":
        weights = f.numbers("weights", 3)
        if not any(weights):
            raise f.fail("expected at least one non-zero weight", "weights")
    else:
        if f.has("weights"):
            raise f.fail("a travel_yaw channel has no component weights", "weights")
        weights = (0.0, 0.0, 0.0)
    sign_raw = _per_side(f, "sign", sides, nullable=False, kind="int")
    regime = f.enum("regime", ("strong", "moderate", "limited"), optional=True)
    if role == "clinical" and regime is None:
        raise f.fail("a clinical channel must state its accuracy regime", "regime")
    heldout: dict[Side, Mapping[str, float]] = {}
    if f.has("heldout"):
        heldout = _parse_heldout(f.child("heldout"), sides)
    if f.has("in_sample_r"):
        _per_side(f, "in_sample_r", sides, nullable=False, kind="num")
    return ChannelSpec(
        name=name,
        label=f.text("label"),
        role=role,
        source=source,
        weights=(weights[0], weights[1], weights[2]),
        offset_deg=float(f.num("offset_deg") or 0.0),
        sign={s: int(v) for s, v in sign_raw.items()},
        component=f.integer("component", (0, 1, 2), optional=True),
        positive=f.text("positive"),
        regime=regime,
        heldout=heldout,
        notes=f.text("notes", optional=True, default=""),
    )


def _parse_heldout(f: Field, sides: tuple[Side, ...]) -> dict[Side, Mapping[str, float]]:
    def one(g: Field) -> Mapping[str, float]:
        g.only({"mae_deg", "cmae_deg", "r", "r_unreliable", "rmse_deg"})
        out = {k: float(g.num(k) or 0.0) for k in ("mae_deg", "cmae_deg", "r", "rmse_deg")
               if g.has(k)}
        if g.has("r_unreliable"):
            if not isinstance(g.obj()["r_unreliable"], bool):
                raise g.fail("expected true or false", "r_unreliable")
            out["r_unreliable"] = float(g.obj()["r_unreliable"])
        return out

    if sides == (None,):
        return {None: one(f)}
    f.only({"r", "l"})
    return {s: one(f.child(str(s))) for s in sides}


def _per_side(
    f: Field, key: str, sides: tuple[Side, ...], *, nullable: bool, kind: str = "segment"
) -> dict[Side, Any]:
    """Read ``key`` as one value for all sides, or as ``{"r": ..., "l": ...}``."""

    def one(g: Field) -> Any:
        if g.value is None and nullable:
            return None
        if kind == "int":
            if g.value not in (-1, 1) or isinstance(g.value, bool):
                raise g.fail(f"expected +1 or -1, got {g.value!r}")
            return g.value
        if kind == "num":
            return g.as_num()
        if not isinstance(g.value, str) or not g.value:
            raise g.fail(f"expected a segment name{' or null' if nullable else ''}, "
                         f"got {g.value!r}")
        return g.value

    g = f.child(key)
    if isinstance(g.value, Mapping):
        if sides == (None,):
            raise g.fail("a central joint takes one value, not one per side")
        g.only({"r", "l"})
        return {s: one(g.child(str(s))) for s in sides}
    return {s: one(g) for s in sides}


def _check_format(top: Field, expected: str) -> None:
    fmt = top.text("format")
    if fmt != expected:
        raise top.fail(f"expected {expected!r}, got {fmt!r}", "format")
    top.integer("format_version", (FORMAT_VERSION,))


def _check_unique(top: Field, names: list[str], what: str) -> None:
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise top.fail(f"duplicate {what}(s) {dup}", "joints")


_T = TypeVar("_T")
#: (kind, path) -> (digest of the file's bytes when built, what ``build`` made of it)
_PARSED: dict[tuple[str, str], tuple[bytes, object]] = {}
_PARSED_MAX = 256


def _parsed(kind: str, path: Path, build: Callable[[Any], _T]) -> _T:
    """``build(the file's JSON)``, made once per content of the file and shared: tables and
    skeletons are immutable once loaded, and every live stream that starts loads its table twice
    (its hello, its extractors), about 5 ms a parse where reading and hashing the file takes
    some 20 us. Keyed by the bytes' digest, not the modification time, whose granularity (a
    clock tick) can hide a rewrite of the same size; a file that fails is not kept (the next
    call raises again)."""
    data = _read_bytes(path)
    digest = hashlib.blake2b(data, digest_size=16).digest()
    key = (kind, str(path))
    hit = _PARSED.get(key)
    if hit is not None and hit[0] == digest:
        return cast(_T, hit[1])
    value = build(_decode_json(data, path))
    if len(_PARSED) >= _PARSED_MAX:
        _PARSED.clear()
    _PARSED[key] = (digest, value)
    return value


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SchemaError(f"{path}: no such file") from None


def _decode_json(data: bytes, path: Path) -> Any:
    try:
        return json.loads(data.decode("utf-8"))
    except json.JSONDecodeError as exc:
        raise SchemaError(f"{path.name}: not valid JSON: {exc}") from None


def _read_json(path: Path) -> Any:
    return _decode_json(_read_bytes(path), path)
