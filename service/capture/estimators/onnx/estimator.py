"""Any ONNX body-model estimator through onnxruntime, described by a small JSON manifest.

The manifest is read and validated by ``manifest.py`` (docs/onnx_manifest.md), images are
prepared by ``preprocess.py``. ``OnnxEstimator`` opens the model (execution providers TensorRT,
CUDA, CPU in that order among those available, or an explicit list), checks that the manifest's
input and outputs exist, runs the model once on a zero image and refuses a model whose output
shapes do not match (``EstimatorError`` naming the output, the expected and the actual shape).
After that ``estimate`` never raises for a bad image or a bad output: it returns
``RotationFrame.missing`` with the reason.

Conventions:

- Rotations leave the estimator as ``seg2world`` float64 ``[J, 3, 3]`` (``world2seg`` outputs are
  transposed, 6D outputs go through ``core.rotations.matrices_from_6d``), in the model's own
  world frame (for image models usually the camera's: x right, y down, z away from the camera),
  for the manifest's ``select``-ed segments. Each frame is checked with ``core.rotations``:
  unusable matrices make the frame missing, near-rotations are re-orthonormalised.
- Outputs may carry a leading batch axis of size 1 or none; the dry run decides which and a
  later frame whose output shape differs is missing.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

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
from service.capture.estimators.base import EstimatorError
from service.capture.estimators.onnx.manifest import (
    OnnxManifest,
    load_manifest,
    resolve_calibration,
)
from service.capture.estimators.onnx.manifest import manifest_error as _fail
from service.capture.estimators.onnx.preprocess import CropTransform, keypoints_to_image, preprocess
from service.frames import ImageFrame, RotationFrame, StreamInfo

__all__ = ["PROVIDER_PREFERENCE", "OnnxEstimator", "choose_providers", "load_manifest"]

Float = NDArray[np.float64]

#: Execution providers tried in this order when the caller names none (CPU is always there).
PROVIDER_PREFERENCE = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
_ORT_TYPE = {"float32": "tensor(float)", "uint8": "tensor(uint8)"}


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
            keypoints = keypoints_to_image(out[m.keypoints.name], crop, m.keypoints, m.input)
        if m.confidence is not None:
            c = out[m.confidence.name][self._keep].astype(np.float64)
            confidence = np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0)
        return RotationFrame(info=info, t=frame.t, R=R, root=root, keypoints=keypoints,
                             confidence=confidence, index=frame.index,
                             extra={"inference_ms": inference_ms})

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
