"""Any ONNX body-model estimator through onnxruntime, described by a small JSON manifest.

``load_manifest(path)`` reads and validates a manifest (format ``onnx-body-model``, version 1,
documented field by field in docs/onnx_manifest.md); every error names the file and the field,
e.g. ``model.json: outputs.rotations.name: required field is missing``. ``OnnxEstimator`` then
opens the model (execution providers TensorRT, CUDA, CPU in that order among those available,
or an explicit list), checks that the manifest's input and outputs exist, runs the model once on
a zero image and refuses a model whose output shapes do not match (``EstimatorError`` naming the
output, the expected and the actual shape). After that ``estimate`` never raises for a bad image
or a bad output: it returns ``RotationFrame.missing`` with the reason.

Conventions:

- Images arrive as OpenCV BGR uint8 ``[H, W, 3]`` and are converted to the model's colour order,
  cropped (``full``: stretch; ``letterbox``: keep the aspect ratio, pad; ``center_square``:
  the central square), resized, normalised ``x = (pixel * scale - mean) / std`` per channel in
  the model's channel order, and laid out NCHW or NHWC, with a batch axis of 1 when the model's
  input has rank 4.
- Pixel coordinates are continuous: pixel ``(i, j)`` covers ``[i, i + 1) x [j, j + 1)``, so its
  centre is ``(i + 0.5, j + 0.5)``. The crop is the affine map ``u = sx x + ox``,
  ``v = sy y + oy`` from image to model-input pixels (``CropTransform``); keypoints are mapped
  back to the original image with its inverse.
- Rotations leave the estimator as ``seg2world`` float64 ``[J, 3, 3]`` (``world2seg`` outputs are
  transposed, 6D outputs go through ``core.rotations.matrices_from_6d``), in the model's own
  world frame (for image models usually the camera's: x right, y down, z away from the camera),
  for the manifest's ``select``-ed segments. Each frame is checked with ``core.rotations``:
  unusable matrices make the frame missing, near-rotations are re-orthonormalised.
- Outputs may carry a leading batch axis of size 1 or none; the dry run decides which and a
  later frame whose output shape differs is missing.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import cv2
import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from core.rotations import (
    all_proper_rotations,
    check_rotation_matrices,
    inspect_rotations,
    matrices_from_6d,
    orthonormalize,
)
from core.schema import Field, SchemaError
from core.tables import SKELETONS_DIR, Skeleton, Table, load_skeleton, load_table
from service.capture.estimators.base import EstimatorError
from service.frames import ImageFrame, RotationFrame, StreamInfo

__all__ = [
    "MANIFEST_FORMAT",
    "PROVIDER_PREFERENCE",
    "ConfidenceSpec",
    "CropTransform",
    "InputSpec",
    "KeypointsSpec",
    "Normalisation",
    "OnnxEstimator",
    "OnnxManifest",
    "RestSpec",
    "RotationsSpec",
    "TranslationSpec",
    "choose_providers",
    "load_manifest",
    "parse_manifest",
    "preprocess",
    "resolve_calibration",
]

Float = NDArray[np.float64]
Layout = Literal["NCHW", "NHWC"]
Dtype = Literal["float32", "uint8"]
Color = Literal["rgb", "bgr"]
Crop = Literal["full", "letterbox", "center_square"]

MANIFEST_FORMAT, MANIFEST_VERSION = "onnx-body-model", 1
#: Execution providers tried in this order when the caller names none (CPU is always there).
PROVIDER_PREFERENCE = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
_ORT_TYPE = {"float32": "tensor(float)", "uint8": "tensor(uint8)"}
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


def _fail(m: OnnxManifest, where: str, message: str) -> EstimatorError:
    return EstimatorError(f"{m.doc}: {where}: {message}")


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


# -- preprocessing ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CropTransform:
    """``u = sx x + ox``, ``v = sy y + oy``: image pixels -> model-input pixels (continuous)."""

    sx: float
    sy: float
    ox: float
    oy: float

    def to_input(self, xy: NDArray[Any]) -> Float:
        """Image coordinates ``[..., 2]`` -> model-input coordinates."""
        a = np.asarray(xy, dtype=np.float64)
        out: Float = a * (self.sx, self.sy) + (self.ox, self.oy)
        return out

    def to_image(self, uv: NDArray[Any]) -> Float:
        """Model-input coordinates ``[..., 2]`` -> image coordinates (the inverse map)."""
        a = np.asarray(uv, dtype=np.float64)
        out: Float = (a - (self.ox, self.oy)) / (self.sx, self.sy)
        return out


def _resize(image: NDArray[Any], width: int, height: int) -> NDArray[Any]:
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    shrink = width < w and height < h
    out: NDArray[Any] = cv2.resize(image, (width, height),
                                   interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return out


def _round(x: float) -> int:
    return int(np.floor(x + 0.5))


def preprocess(image: NDArray[np.uint8], spec: InputSpec) -> tuple[NDArray[Any], CropTransform]:
    """The model-input tensor (no batch axis) for a BGR uint8 image ``[H, W, 3]``, and its crop."""
    h, w = image.shape[:2]
    H, W = spec.height, spec.width
    pixels: NDArray[Any]
    if spec.crop == "full":
        pixels = _resize(image, W, H)
        crop = CropTransform(W / w, H / h, 0.0, 0.0)
    elif spec.crop == "letterbox":
        s = min(W / w, H / h)
        nw, nh = min(W, max(1, _round(w * s))), min(H, max(1, _round(h * s)))
        left, top = (W - nw) // 2, (H - nh) // 2
        pixels = _resize(image, nw, nh)
        if (nw, nh) != (W, H):
            pad = (spec.pad_value,) * 3
            pixels = cv2.copyMakeBorder(pixels, top, H - nh - top, left, W - nw - left,
                                        cv2.BORDER_CONSTANT, value=pad)
        crop = CropTransform(nw / w, nh / h, float(left), float(top))
    else:  # center_square
        m = min(h, w)
        x0, y0 = (w - m) // 2, (h - m) // 2
        pixels = _resize(image[y0:y0 + m, x0:x0 + m], W, H)
        crop = CropTransform(W / m, H / m, -x0 * W / m, -y0 * H / m)
    if spec.color == "rgb":
        pixels = cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    tensor: NDArray[Any]
    if spec.normalisation is not None:
        n = spec.normalisation
        gain = (n.scale / np.asarray(n.std, dtype=np.float64)).astype(np.float32)
        bias = (-np.asarray(n.mean, dtype=np.float64) / np.asarray(n.std)).astype(np.float32)
        tensor = pixels.astype(np.float32) * gain + bias
    else:
        tensor = pixels
    if spec.layout == "NCHW":
        tensor = tensor.transpose(2, 0, 1)
    return np.ascontiguousarray(tensor), crop


# -- the estimator ---------------------------------------------------------------------------


def choose_providers(requested: Sequence[str] | None = None, *,
                     available: Sequence[str] | None = None) -> list[str]:
    """Execution providers to use: ``requested`` (all must be available) or, by default,
    TensorRT, CUDA and CPU in that order among ``onnxruntime.get_available_providers()``."""
    have = list(ort.get_available_providers() if available is None else available)
    if requested is None:
        return [p for p in PROVIDER_PREFERENCE if p in have] or ["CPUExecutionProvider"]
    missing = [p for p in requested if p not in have]
    if missing or not requested:
        raise EstimatorError(f"providers: {missing or 'an empty list'} requested, available here: {have}")
    return list(requested)


@dataclass(frozen=True, slots=True)
class _Output:
    name: str
    shape: tuple[int, ...]  # as seen in the dry run, batch axis included
    batched: bool


def _first_bad_6d(x: Float, names: Sequence[str], layout: Literal["columns", "rows"]) -> str:
    """``segment 'name': what is wrong`` for the first unusable 6D row of ``x [J, 6]``."""
    for j, name in enumerate(names):
        try:
            matrices_from_6d(x[j], layout=layout)
        except ValueError as exc:
            return f"segment {name!r}: {str(exc).removeprefix('x: ')}"
    return ""


class OnnxEstimator:
    """An ``Estimator`` for any ONNX body model that a manifest describes.

    Build it once (``OnnxEstimator("model.json")``: loads, checks and dry-runs the model), then
    call ``estimate(frame)`` per image from one thread, and ``close()`` at the end (also a
    context manager). ``providers`` overrides the execution-provider order; ``provider_options``
    maps a provider name to its onnxruntime options (e.g. TensorRT's ``trt_fp16_enable``).
    ``table`` is the loaded calibration table: only a table whose ``is_clinical`` is True may
    have its output presented as clinical.
    """

    def __init__(self, manifest: OnnxManifest | str | Path, *, providers: Sequence[str] | None = None,
                 provider_options: Mapping[str, Mapping[str, Any]] | None = None,
                 threads: int | None = None) -> None:
        m = manifest if isinstance(manifest, OnnxManifest) else load_manifest(manifest)
        self.manifest = m
        self.skeleton, self.table, keep = resolve_calibration(m)
        self._keep = np.array([m.segments.index(s) for s in keep], dtype=np.intp)
        self._keep_names = keep
        if not m.model.is_file():
            raise _fail(m, "model", f"no such file {str(m.model)!r} (the weights are not shipped: "
                                    f"put the exported model there)")
        rest_all = self._read_rest_file() if m.rest is not None and m.rest.file is not None else None
        self._session: Any = self._open(choose_providers(providers), provider_options or {}, threads)
        self._batched_input = self._check_model_io()
        self._fetch = [s.name for s in (m.rotations, m.translation, m.keypoints, m.confidence)
                       if s is not None]
        dry = self._dry_run()
        self._outputs = self._check_shapes(dry)
        if m.rest is not None and m.rest.output is not None:
            rest_all = self._rest_from_output(m.rest.output, dry[m.rest.output])
        K = self._outputs[m.keypoints.name].shape[-2] if m.keypoints is not None else 0
        names = (m.keypoints.names or tuple(f"kp{i}" for i in range(K))) if m.keypoints else ()
        self._info = StreamInfo(
            estimator=m.name, skeleton=m.skeleton, table=self.table.id, segments=keep,
            keypoint_names=names, rest=None if rest_all is None else rest_all[self._keep], up=m.up)

    # -- loading ---------------------------------------------------------------------------
    def _open(self, providers: list[str], options: Mapping[str, Mapping[str, Any]],
              threads: int | None) -> Any:
        so = ort.SessionOptions()
        so.log_severity_level = 3
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads is not None:
            so.intra_op_num_threads = threads
        chosen = [(p, dict(options[p])) if p in options else p for p in providers]
        try:
            return ort.InferenceSession(str(self.manifest.model), so, providers=chosen)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise _fail(self.manifest, "model", f"onnxruntime cannot load {self.manifest.model.name}: "
                                                f"{exc}") from None

    def _check_model_io(self) -> bool:
        m, spec = self.manifest, self.manifest.input
        inputs = {i.name: i for i in self._session.get_inputs()}
        if spec.name not in inputs:
            raise _fail(m, "input.name", f"the model has no input {spec.name!r}; "
                                         f"its inputs are {sorted(inputs)}")
        extra = sorted(set(inputs) - {spec.name})
        if extra:
            raise _fail(m, "input.name", f"the model has further inputs {extra} that this estimator "
                                         f"cannot feed (only one image input is supported)")
        node = inputs[spec.name]
        if node.type != _ORT_TYPE[spec.dtype]:
            raise _fail(m, "input.dtype", f"the model's input {spec.name!r} is {node.type}, "
                                          f"expected {_ORT_TYPE[spec.dtype]}")
        shape = list(node.shape)
        if len(shape) not in (3, 4):
            raise _fail(m, "input.name", f"expected an image input of rank 3 or 4, the model's "
                                         f"{spec.name!r} has shape {shape}")
        batched = len(shape) == 4
        if batched and isinstance(shape[0], int) and shape[0] != 1:
            raise _fail(m, "input.name", f"the model's input {spec.name!r} has batch size {shape[0]}; "
                                         f"expected 1 or a dynamic batch axis")
        dims = shape[1:] if batched else shape
        chan, hw = (dims[0], dims[1:]) if spec.layout == "NCHW" else (dims[2], dims[:2])
        if isinstance(chan, int) and chan != 3:
            raise _fail(m, "input.layout", f"the model's input {spec.name!r} has shape {shape}: "
                                           f"no 3-channel axis where {spec.layout} puts it")
        for got, want in zip(hw, (spec.height, spec.width), strict=True):
            if isinstance(got, int) and got != want:
                raise _fail(m, "input.size", f"the model's input {spec.name!r} has shape {shape}, which "
                                             f"does not take [{spec.height}, {spec.width}] images "
                                             f"in {spec.layout} layout")
        names = [o.name for o in self._session.get_outputs()]
        wanted = [("outputs.rotations.name", m.rotations), ("outputs.translation.name", m.translation),
                  ("outputs.keypoints_2d.name", m.keypoints), ("outputs.confidence.name", m.confidence)]
        for where, spec_out in wanted:
            if spec_out is not None and spec_out.name not in names:
                raise _fail(m, where, f"the model has no output {spec_out.name!r}; its outputs are {names}")
        if m.rest is not None and m.rest.output is not None and m.rest.output not in names:
            raise _fail(m, "rest.output", f"the model has no output {m.rest.output!r}; "
                                          f"its outputs are {names}")
        return batched

    def _dry_run(self) -> dict[str, NDArray[Any]]:
        m = self.manifest
        names = list(dict.fromkeys(
            self._fetch + ([m.rest.output] if m.rest is not None and m.rest.output is not None else [])))
        zero = np.zeros((m.input.height, m.input.width, 3), dtype=np.uint8)
        try:
            values = self._run(zero, names)[0]
        except Exception as exc:
            raise _fail(m, "model", f"the dry run on a zero image failed: {exc}") from None
        return dict(zip(names, values, strict=True))

    def _check_shapes(self, dry: Mapping[str, NDArray[Any]]) -> dict[str, _Output]:
        m = self.manifest
        J = len(m.segments)
        rot = (J, 3, 3) if m.rotations.kind == "matrix" else (J, 6)
        what = f"kind {m.rotations.kind!r}, {J} segments"
        out = {m.rotations.name: self._expect(dry, m.rotations.name, "outputs.rotations", rot, what)}
        if m.translation is not None:
            out[m.translation.name] = self._expect(dry, m.translation.name, "outputs.translation", (3,),
                                                   "a root position")
        if m.confidence is not None:
            out[m.confidence.name] = self._expect(dry, m.confidence.name, "outputs.confidence", (J,),
                                                  f"one per segment, {J} segments")
        if m.keypoints is not None:
            out[m.keypoints.name] = self._expect_keypoints(dry[m.keypoints.name])
        if m.rest is not None and m.rest.output is not None:
            out[m.rest.output] = self._expect(dry, m.rest.output, "rest.output", rot,
                                              f"as the rotations: {what}")
        return out

    def _expect(self, dry: Mapping[str, NDArray[Any]], name: str, where: str, base: tuple[int, ...],
                what: str) -> _Output:
        shape = tuple(int(d) for d in np.shape(dry[name]))
        if shape == base:
            return _Output(name, shape, False)
        if shape == (1, *base):
            return _Output(name, shape, True)
        raise _fail(self.manifest, where, f"output {name!r} has shape {list(shape)}; expected "
                                          f"{[1, *base]} or {list(base)} ({what})")

    def _expect_keypoints(self, value: NDArray[Any]) -> _Output:
        spec = self.manifest.keypoints
        assert spec is not None
        shape = tuple(int(d) for d in np.shape(value))
        batched = len(shape) == 3 and shape[0] == 1
        core = shape[1:] if batched else shape
        if len(core) != 2 or core[1] not in (2, 3) or core[0] < 1:
            raise _fail(self.manifest, "outputs.keypoints_2d",
                        f"output {spec.name!r} has shape {list(shape)}; expected [1, K, 2|3] or [K, 2|3]")
        if spec.names is not None and len(spec.names) != core[0]:
            raise _fail(self.manifest, "outputs.keypoints_2d.names",
                        f"{len(spec.names)} names for output {spec.name!r} of shape {list(shape)} "
                        f"({core[0]} keypoints)")
        return _Output(spec.name, shape, batched)

    def _read_rest_file(self) -> Float:
        m = self.manifest
        assert m.rest is not None and m.rest.file is not None
        path = m.rest.file
        try:
            arr = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise _fail(m, "rest.file", f"no such file {str(path)!r}") from None
        except (OSError, ValueError) as exc:
            raise _fail(m, "rest.file", f"cannot read {path.name} as a .npy array: {exc}") from None
        if np.shape(arr) != (len(m.segments), 3, 3):
            raise _fail(m, "rest.file", f"expected shape [{len(m.segments)}, 3, 3] (seg2world, one per "
                                        f"segment), got {list(np.shape(arr))}")
        try:
            return check_rotation_matrices(arr, name=path.name)
        except ValueError as exc:
            raise _fail(m, "rest.file", str(exc)) from None

    def _rest_from_output(self, name: str, value: NDArray[Any]) -> Float:
        m = self.manifest
        raw = np.asarray(value)[0] if self._outputs[name].batched else np.asarray(value)
        R, reason = self._to_rotations(raw, np.arange(len(m.segments)), m.segments)
        if R is None:
            raise _fail(m, "rest.output", f"output {name!r} (read once, on the dry run): "
                                          f"{reason.removeprefix('rotations: ')}")
        return R

    # -- per frame ---------------------------------------------------------------------------
    def _run(self, image: NDArray[np.uint8], names: list[str]) -> tuple[list[NDArray[Any]], CropTransform]:
        tensor, crop = preprocess(image, self.manifest.input)
        if self._batched_input:
            tensor = tensor[None]
        return self._session.run(names, {self.manifest.input.name: tensor}), crop

    def _to_rotations(self, raw: NDArray[Any], keep: NDArray[np.intp],
                      names: Sequence[str]) -> tuple[Float | None, str]:
        """``raw`` model rotations (no batch axis) -> checked seg2world ``[len(keep), 3, 3]``."""
        spec = self.manifest.rotations
        x = raw[keep].astype(np.float64)
        if spec.kind == "6d":
            try:
                x = matrices_from_6d(x, layout=spec.layout_6d)
            except ValueError as exc:
                return None, f"rotations: {_first_bad_6d(x, names, spec.layout_6d) or exc}"
        R = np.ascontiguousarray(np.swapaxes(x, -1, -2)) if spec.frame == "world2seg" else x
        if not all_proper_rotations(R):
            report = inspect_rotations(R)
            if report.bad.any():
                bad = np.flatnonzero(report.bad)
                more = f"; {len(bad) - 1} more segment(s) unusable" if len(bad) > 1 else ""
                return None, f"rotations: segment {names[int(bad[0])]!r}: {report.reasons[0]}{more}"
            if report.near.any():
                R[report.near] = orthonormalize(R[report.near])
        return R, ""

    def estimate(self, frame: ImageFrame) -> RotationFrame:
        """Estimate the pose in ``frame.image`` (BGR uint8 ``[H, W, 3]``); never raises for a bad
        image or output (the frame comes back ``missing`` with the reason)."""
        if self._session is None:
            raise EstimatorError("OnnxEstimator: estimate() after close()")
        info, m = self._info, self.manifest
        image = frame.image
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3
                and image.shape[2] == 3 and image.shape[0] > 0 and image.shape[1] > 0):
            got = (f"{image.dtype} {list(image.shape)}" if isinstance(image, np.ndarray)
                   else type(image).__name__)
            return RotationFrame.missing(info, frame.t, f"expected a BGR uint8 image [H, W, 3], got {got}",
                                         index=frame.index)
        start = time.perf_counter()
        try:
            values, crop = self._run(image, self._fetch)
        except Exception as exc:  # a model failing on one image must not end the stream
            return RotationFrame.missing(info, frame.t, f"inference failed: {exc}", index=frame.index)
        inference_ms = (time.perf_counter() - start) * 1e3
        out: dict[str, NDArray[Any]] = {}
        for name, value in zip(self._fetch, values, strict=True):
            expected = self._outputs[name]
            if tuple(np.shape(value)) != expected.shape:
                return RotationFrame.missing(info, frame.t, f"output {name!r} changed shape from "
                                             f"{list(expected.shape)} to {list(np.shape(value))}",
                                             index=frame.index)
            out[name] = np.asarray(value)[0] if expected.batched else np.asarray(value)
        R, reason = self._to_rotations(out[m.rotations.name], self._keep, self._keep_names)
        if R is None:
            return RotationFrame.missing(info, frame.t, reason, index=frame.index)
        root = keypoints = confidence = None
        if m.translation is not None:
            root = out[m.translation.name].astype(np.float64) * (1e-3 if m.translation.units == "mm" else 1.0)
        if m.keypoints is not None:
            keypoints = self._keypoints(out[m.keypoints.name], crop)
        if m.confidence is not None:
            c = out[m.confidence.name][self._keep].astype(np.float64)
            confidence = np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0)
        return RotationFrame(info=info, t=frame.t, R=R, root=root, keypoints=keypoints,
                             confidence=confidence, index=frame.index,
                             extra={"inference_ms": inference_ms})

    def _keypoints(self, raw: NDArray[Any], crop: CropTransform) -> Float:
        spec = self.manifest.keypoints
        assert spec is not None
        k = raw.astype(np.float64)
        uv = k[:, :2]
        if spec.coordinates == "normalized":
            uv = uv * (self.manifest.input.width, self.manifest.input.height)
        out = np.empty((len(k), 3))
        out[:, :2] = crop.to_image(uv)
        out[:, 2] = np.clip(np.nan_to_num(k[:, 2], nan=0.0), 0.0, 1.0) if k.shape[1] == 3 else 1.0
        return out

    # -- protocol and lifetime ---------------------------------------------------------------
    @property
    def info(self) -> StreamInfo:
        """The stream layout: ``segments`` are the manifest's selected segments, in order."""
        return self._info

    @property
    def providers(self) -> list[str]:
        """The execution providers onnxruntime actually uses, in priority order."""
        return [] if self._session is None else list(self._session.get_providers())

    def close(self) -> None:
        """Release the onnxruntime session (idempotent)."""
        self._session = None

    def __enter__(self) -> OnnxEstimator:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        state = ", closed" if self._session is None else f", providers={self.providers}"
        return (f"OnnxEstimator(name={self.manifest.name!r}, model={self.manifest.model.name!r}, "
                f"segments={len(self._info.segments)}{state})")
