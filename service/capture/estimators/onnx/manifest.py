"""The manifest of an ONNX body model: reading, validating and resolving its calibration.

``load_manifest(path)`` reads and validates a manifest (format ``onnx-body-model``, version 1,
documented field by field in docs/onnx_manifest.md); every error names the file and the field,
e.g. ``model.json: outputs.rotations.name: required field is missing``. ``resolve_calibration``
loads the skeleton and table it names and checks that they fit the segments it keeps.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from core.schema import Field, SchemaError
from core.tables import SKELETONS_DIR, Skeleton, Table, load_skeleton, load_table
from service.capture.estimators.base import EstimatorError

__all__ = [
    "MANIFEST_FORMAT",
    "MANIFEST_VERSION",
    "ConfidenceSpec",
    "InputSpec",
    "KeypointsSpec",
    "Normalisation",
    "OnnxManifest",
    "RestSpec",
    "RotationsSpec",
    "TranslationSpec",
    "load_manifest",
    "manifest_error",
    "parse_manifest",
    "resolve_calibration",
]

Layout = Literal["NCHW", "NHWC"]
Dtype = Literal["float32", "uint8"]
Color = Literal["rgb", "bgr"]
Crop = Literal["full", "letterbox", "center_square"]

MANIFEST_FORMAT, MANIFEST_VERSION = "onnx-body-model", 1
_TABLE_ID = re.compile(r"^[A-Za-z0-9_\-]+$")



# -- the manifest ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Normalisation:
    """``x = (pixel * scale - mean) / std`` per channel, in the model's channel order."""

    scale: float = 1.0
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True, slots=True)
class InputSpec:
    """The model's image input: ``height`` x ``width`` pixels, layout, dtype, colours, crop."""

    name: str
    height: int
    width: int
    layout: Layout
    dtype: Dtype
    color: Color
    crop: Crop
    normalisation: Normalisation | None  # None for uint8 inputs: raw pixels
    pad_value: float = 0.0  # letterbox border, a pixel value 0..255 before normalisation


@dataclass(frozen=True, slots=True)
class RotationsSpec:
    """The rotation output: ``[1, J, 3, 3]`` / ``[J, 3, 3]`` matrices or ``[1, J, 6]`` / ``[J, 6]``."""

    name: str
    kind: Literal["matrix", "6d"]
    frame: Literal["seg2world", "world2seg"]
    layout_6d: Literal["columns", "rows"] = "columns"  # Zhou et al. 2019: the first two columns


@dataclass(frozen=True, slots=True)
class TranslationSpec:
    """Root position ``[1, 3]`` / ``[3]`` in the rotations' world frame, in ``units``."""

    name: str
    units: Literal["m", "mm"]


@dataclass(frozen=True, slots=True)
class KeypointsSpec:
    """Image keypoints ``[1, K, 2|3]`` / ``[K, 2|3]`` (x, y[, confidence]) on the model input."""

    name: str
    coordinates: Literal["pixels_of_input", "normalized"]
    names: tuple[str, ...] | None = None


@dataclass(frozen=True, slots=True)
class ConfidenceSpec:
    """Per-segment confidence ``[1, J]`` / ``[J]`` (clipped to 0..1, NaN read as 0)."""

    name: str


@dataclass(frozen=True, slots=True)
class RestSpec:
    """Where the rest pose comes from: a model output read once at load, or a ``.npy`` file."""

    output: str | None = None
    file: Path | None = None


@dataclass(frozen=True, slots=True)
class OnnxManifest:
    """A validated manifest. ``model`` and ``rest.file`` are resolved against the manifest's folder;
    ``doc`` is the manifest's file name, used in every error message."""

    name: str
    model: Path
    input: InputSpec
    rotations: RotationsSpec
    segments: tuple[str, ...]
    skeleton: str  # file name under calibrations/skeletons, e.g. "mhr.json"
    table: str  # table id, e.g. "mhr_sam3d"
    translation: TranslationSpec | None = None
    keypoints: KeypointsSpec | None = None
    confidence: ConfidenceSpec | None = None
    select: tuple[str, ...] | Literal["table"] | None = None  # None: keep every segment
    rest: RestSpec | None = None
    up: tuple[float, float, float] | None = None
    description: str = ""
    source: str = ""
    doc: str = "manifest"


_TOP = {"format", "format_version", "name", "model", "input", "outputs", "segments", "select", "rest",
        "skeleton", "table", "up", "description", "source"}


def load_manifest(path: str | Path) -> OnnxManifest:
    """Read and validate a manifest file, including its skeleton and table references.

    Raises ``EstimatorError`` naming the file and field. The model file itself is not opened
    (``OnnxEstimator`` does that), so a manifest can be checked where its weights are absent.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise EstimatorError(f"{p}: no such manifest file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise EstimatorError(f"{p.name}: not valid JSON: {exc}") from None
    manifest = parse_manifest(data, doc=p.name, base_dir=p.resolve().parent)
    resolve_calibration(manifest)
    return manifest


def parse_manifest(data: Any, *, doc: str = "manifest", base_dir: str | Path = ".") -> OnnxManifest:
    """Validate a manifest document (parsed JSON); relative paths resolve against ``base_dir``."""
    try:
        return _parse(Field(data, "", doc), Path(base_dir))
    except SchemaError as exc:
        raise EstimatorError(str(exc)) from None


def _parse(top: Field, base: Path) -> OnnxManifest:
    top.only(_TOP)
    fmt = top.text("format")
    if fmt != MANIFEST_FORMAT:
        raise top.fail(f"expected {MANIFEST_FORMAT!r}, got {fmt!r}", "format")
    top.integer("format_version", (MANIFEST_VERSION,))
    outputs = top.child("outputs")
    outputs.only({"rotations", "translation", "keypoints_2d", "confidence"})
    segments = _names(top, "segments")
    select: tuple[str, ...] | Literal["table"] | None = None
    if top.has("select"):
        sel = top.child("select")
        if sel.value == "table":
            select = "table"
        else:
            if not isinstance(sel.value, list):
                raise sel.fail(f'expected "table" or a list of segment names, got {sel.value!r}')
            select = _names(top, "select")
            unknown = [s for s in select if s not in segments]
            if unknown:
                raise sel.fail(f"segment(s) {unknown} are not in segments")
    skeleton = top.text("skeleton")
    if "/" in skeleton or "\\" in skeleton:
        raise top.fail(f"expected a file name under calibrations/skeletons, got {skeleton!r}", "skeleton")
    table = top.text("table")
    if not _TABLE_ID.match(table):
        raise top.fail(f"expected a table id such as 'soma_gemx' (a file under calibrations/ "
                       f"without .json), got {table!r}", "table")
    return OnnxManifest(
        name=top.text("name"),
        model=base / top.text("model"),
        input=_parse_input(top.child("input")),
        rotations=_parse_rotations(outputs.child("rotations")),
        segments=segments,
        skeleton=skeleton if skeleton.endswith(".json") else f"{skeleton}.json",
        table=table,
        translation=_optional(outputs, "translation", _parse_translation),
        keypoints=_optional(outputs, "keypoints_2d", _parse_keypoints),
        confidence=_optional(outputs, "confidence", _parse_confidence),
        select=select,
        rest=_optional(top, "rest", lambda f: _parse_rest(f, base)),
        up=top.unit_vector("up") if top.has("up") else None,
        description=top.text("description", optional=True, default=""),
        source=top.text("source", optional=True, default=""),
        doc=top.doc,
    )


def _optional(parent: Field, key: str, parse: Any) -> Any:
    return parse(parent.child(key)) if parent.has(key) else None


def _names(f: Field, key: str) -> tuple[str, ...]:
    items = f.items(key, min_len=1)
    names = []
    for g in items:
        if not isinstance(g.value, str) or not g.value:
            raise g.fail(f"expected a non-empty string, got {g.value!r}")
        names.append(g.value)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise f.fail(f"duplicate name(s) {dup}", key)
    return tuple(names)


def _parse_input(f: Field) -> InputSpec:
    f.only({"name", "size", "layout", "dtype", "color", "normalisation", "crop", "pad_value"})
    size = f.child("size")
    if not isinstance(size.value, list) or len(size.value) != 2:
        raise size.fail(f"expected [height, width], got {size.value!r}")
    hw = []
    for i, v in enumerate(size.value):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise Field(v, f"{size.path}[{i}]", f.doc).fail(f"expected a positive integer, got {v!r}")
        hw.append(v)
    dtype = f.enum("dtype", ("float32", "uint8"))
    norm: Normalisation | None = None
    if dtype == "float32":
        norm = _parse_normalisation(f.child("normalisation"))
    elif f.has("normalisation"):
        raise f.fail("a uint8 input takes raw pixels: remove normalisation or use dtype float32",
                     "normalisation")
    pad = 0.0
    if f.has("pad_value"):
        pad = f.child("pad_value").as_num()
        if not 0.0 <= pad <= 255.0:
            raise f.fail(f"expected a pixel value in 0..255, got {pad:g}", "pad_value")
    return InputSpec(
        name=f.text("name"), height=hw[0], width=hw[1],
        layout=f.enum("layout", ("NCHW", "NHWC")), dtype=dtype,
        color=f.enum("color", ("rgb", "bgr")),
        crop=f.enum("crop", ("full", "letterbox", "center_square")),
        normalisation=norm, pad_value=pad,
    )


def _parse_normalisation(f: Field) -> Normalisation:
    f.only({"scale", "mean", "std"})
    scale = f.child("scale").as_num()
    if scale <= 0:
        raise f.fail(f"expected a positive number, got {scale:g}", "scale")
    mean = f.numbers("mean", 3)
    std = f.numbers("std", 3)
    if min(std) <= 0:
        raise f.fail(f"expected three positive numbers, got {list(std)}", "std")
    return Normalisation(scale, (mean[0], mean[1], mean[2]), (std[0], std[1], std[2]))


def _parse_rotations(f: Field) -> RotationsSpec:
    f.only({"name", "kind", "frame", "6d_layout"})
    kind = f.enum("kind", ("matrix", "6d"))
    layout: Literal["columns", "rows"] = "columns"
    if f.has("6d_layout"):
        if kind != "6d":
            raise f.fail("only a 6d rotation output has a 6d_layout", "6d_layout")
        layout = f.enum("6d_layout", ("columns", "rows"))
    return RotationsSpec(name=f.text("name"), kind=kind,
                         frame=f.enum("frame", ("seg2world", "world2seg")), layout_6d=layout)


def _parse_translation(f: Field) -> TranslationSpec:
    f.only({"name", "units"})
    return TranslationSpec(name=f.text("name"), units=f.enum("units", ("m", "mm")))


def _parse_keypoints(f: Field) -> KeypointsSpec:
    f.only({"name", "coordinates", "names"})
    return KeypointsSpec(name=f.text("name"),
                         coordinates=f.enum("coordinates", ("pixels_of_input", "normalized")),
                         names=_names(f, "names") if f.has("names") else None)


def _parse_confidence(f: Field) -> ConfidenceSpec:
    f.only({"name"})
    return ConfidenceSpec(name=f.text("name"))


def _parse_rest(f: Field, base: Path) -> RestSpec:
    f.only({"output", "file"})
    if f.has("output") == f.has("file"):
        raise f.fail('expected exactly one of "output" (a model output) or "file" (a .npy file)')
    if f.has("output"):
        return RestSpec(output=f.text("output"))
    return RestSpec(file=base / f.text("file"))


def manifest_error(m: OnnxManifest, where: str, message: str) -> EstimatorError:
    """An ``EstimatorError`` naming the manifest file and the field ``where``."""
    return EstimatorError(f"{m.doc}: {where}: {message}")


_fail = manifest_error


def resolve_calibration(m: OnnxManifest) -> tuple[Skeleton, Table, tuple[str, ...]]:
    """The manifest's skeleton and table, and the segment names its stream carries.

    Checks that the table is for the skeleton's body model, that every segment the table reads
    is kept, and that a skeleton with ``rest_pose: from_stream`` gets a ``rest``.
    """
    path = SKELETONS_DIR / m.skeleton
    if not path.is_file():
        shipped = sorted(p.name for p in SKELETONS_DIR.glob("*.json"))
        raise _fail(m, "skeleton", f"no skeleton file {m.skeleton!r} in calibrations/skeletons "
                                   f"(shipped: {shipped})")
    try:
        skeleton = load_skeleton(path)
    except SchemaError as exc:
        raise _fail(m, "skeleton", str(exc)) from None
    try:
        table = load_table(m.table, skeleton=skeleton)
    except SchemaError as exc:
        raise _fail(m, "table", str(exc)) from None
    if m.select is None:
        keep = m.segments
    elif m.select == "table":
        keep = table.segment_names
        absent = [s for s in keep if s not in m.segments]
        if absent:
            raise _fail(m, "segments", f"the table {table.id!r} reads segment(s) {absent} that the "
                                       f"model does not output")
    else:
        keep = m.select
    unread = [s for s in table.segment_names if s not in keep]
    if unread:
        raise _fail(m, "select" if m.select is not None else "segments",
                    f"the table {table.id!r} reads segment(s) {unread} that the stream would not carry")
    if m.rest is None and skeleton.rest_pose == "from_stream":
        raise _fail(m, "rest", f"required: skeleton {m.skeleton} says rest_pose 'from_stream'; give "
                               f'{{"output": NAME}} or {{"file": "rest.npy"}}')
    return skeleton, table, tuple(keep)
