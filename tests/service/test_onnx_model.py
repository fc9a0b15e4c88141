"""The ONNX body-model estimator, on small test models built in the tests (onnx_test_models.py)."""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.rotations import inspect_rotations
from core.tables import load_skeleton, load_table
from service.capture.estimators.base import Estimator, EstimatorError
from service.capture.estimators.onnx.estimator import OnnxEstimator, choose_providers
from service.capture.estimators.onnx.manifest import InputSpec, Normalisation, load_manifest, parse_manifest
from service.capture.estimators.onnx.preprocess import preprocess
from service.frames import ImageFrame
from tests.service.onnx_test_models import (
    SOMA_TABLE_SEGMENTS,
    TEST_SEGMENTS,
    first_two_columns,
    manifest_doc,
    random_rotations,
    write_constant_estimator,
    write_manifest,
    write_test_model,
)

ROOT = Path(__file__).parents[2]
J = len(TEST_SEGMENTS)
EYE = np.broadcast_to(np.eye(3), (J, 3, 3))
rng = np.random.default_rng(20261214)


def image(h: int = 48, w: int = 64) -> np.ndarray:
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def estimate(est: OnnxEstimator, img: np.ndarray | None = None, t: float = 1.5, index: int = 7) -> Any:
    return est.estimate(ImageFrame(image() if img is None else img, t=t, index=index))


def model_and_manifest(tmp_path: Path, emits: dict[str, Any], *,
                       input_shape: tuple[Any, ...] = (1, 3, 32, 32), input_dtype: str = "float32",
                       **changes: Any) -> Path:
    """A test model emitting ``emits`` (plus identity rest rotations) and a manifest for it."""
    emits = {"rest_rotations": EYE[None], **emits}
    write_test_model(tmp_path / "test_model.onnx", emits, input_shape=input_shape, input_dtype=input_dtype)
    return write_manifest(tmp_path, manifest_doc("test_model.onnx", **changes), "model.json")


# -- rotations arrive unchanged --------------------------------------------------------------


def test_matrix_rotations_come_out_as_they_went_in(tmp_path: Path) -> None:
    files = write_constant_estimator(tmp_path)
    with OnnxEstimator(files.manifest) as est:
        assert isinstance(est, Estimator)
        assert est.info.segments == SOMA_TABLE_SEGMENTS == files.stream_segments
        assert est.info.estimator == "test model (constant rotations)"
        assert (est.info.skeleton, est.info.table) == ("soma.json", "soma_gemx")
        assert est.table.is_clinical and est.providers == ["CPUExecutionProvider"]
        np.testing.assert_array_equal(est.info.rest, np.broadcast_to(np.eye(3), (12, 3, 3)))
        frame = estimate(est, t=2.25, index=11)
    assert frame.valid and frame.reason == "" and (frame.t, frame.index) == (2.25, 11)
    assert frame.R.dtype == np.float64 and frame.R.shape == (12, 3, 3)
    # exactly the float32 values the model holds: no re-orthonormalisation, no reordering
    np.testing.assert_array_equal(frame.R, files.expected_R)
    idx = [TEST_SEGMENTS.index(s) for s in SOMA_TABLE_SEGMENTS]
    np.testing.assert_allclose(frame.R, random_rotations(J, 0)[idx], atol=1e-7)
    np.testing.assert_allclose(frame.root, [0.12, -0.34, 2.5], rtol=1e-12)
    np.testing.assert_allclose(frame.confidence, np.linspace(0, 1, J)[idx], atol=1e-7)
    assert frame.extra["inference_ms"] > 0


@pytest.mark.parametrize(("kind", "frame_name", "layout"), [
    ("matrix", "world2seg", "columns"), ("6d", "seg2world", "columns"), ("6d", "seg2world", "rows"),
    ("6d", "world2seg", "columns"),
])
def test_6d_and_world2seg_outputs_give_the_same_rotations(tmp_path: Path, kind: str, frame_name: str,
                                                          layout: str) -> None:
    files = write_constant_estimator(tmp_path, kind=kind, frame=frame_name, layout_6d=layout, seed=3)
    with OnnxEstimator(files.manifest) as est:
        frame = estimate(est)
    assert frame.valid, frame.reason
    np.testing.assert_allclose(frame.R, files.expected_R, atol=1e-6)
    assert not inspect_rotations(frame.R).bad.any()


def test_select_keeps_all_or_the_listed_segments_in_their_order(tmp_path: Path) -> None:
    files = write_constant_estimator(tmp_path, select=None)
    with OnnxEstimator(files.manifest) as est:
        assert est.info.segments == TEST_SEGMENTS
        np.testing.assert_array_equal(estimate(est).R, files.rotations)
    listed = ("Head", *reversed(SOMA_TABLE_SEGMENTS))
    files = write_constant_estimator(tmp_path, select=list(listed))
    with OnnxEstimator(files.manifest) as est:
        assert est.info.segments == listed
        expected = files.rotations[[TEST_SEGMENTS.index(s) for s in listed]]
        np.testing.assert_array_equal(estimate(est).R, expected)


def test_rest_pose_from_a_file(tmp_path: Path) -> None:
    R = random_rotations(J, 1)
    model = model_and_manifest(tmp_path, {"rotations": R[None]}, rest={"file": "rest.npy"})
    np.save(tmp_path / "rest.npy", R)
    with OnnxEstimator(model) as est:
        np.testing.assert_allclose(est.info.rest, R[[TEST_SEGMENTS.index(s) for s in SOMA_TABLE_SEGMENTS]])
    np.save(tmp_path / "rest.npy", R[:5])
    with pytest.raises(EstimatorError, match=r"model\.json: rest\.file: expected shape \[14, 3, 3\]"):
        OnnxEstimator(model)
    np.save(tmp_path / "rest.npy", -R)
    with pytest.raises(EstimatorError, match=r"model\.json: rest\.file: rest\.npy\[0\]: not a rotation"):
        OnnxEstimator(model)
    np.save(tmp_path / "rest.npy", np.zeros_like(R))
    with pytest.raises(EstimatorError, match=r"rest\.file: rest\.npy\[0\]: not a rotation \(det = 0\)"):
        OnnxEstimator(model)
    (tmp_path / "rest.npy").unlink()
    with pytest.raises(EstimatorError, match=r"model\.json: rest\.file: no such file"):
        OnnxEstimator(model)


# -- refused at load -------------------------------------------------------------------------


WRONG_OUTPUTS = [
    ({"rotations": random_rotations(J - 1)[None]}, {},
     r"model\.json: outputs\.rotations: output 'rotations' has shape \[1, 13, 3, 3\]; "
     r"expected \[1, 14, 3, 3\] or \[14, 3, 3\] \(kind 'matrix', 14 segments\)"),
    ({"rotations": random_rotations(J).reshape(1, J, 9)}, {},
     r"outputs\.rotations: output 'rotations' has shape \[1, 14, 9\]; expected \[1, 14, 3, 3\]"),
    ({"rotations": random_rotations(J)[None]}, {"kind": "6d"},
     r"outputs\.rotations: output 'rotations' has shape \[1, 14, 3, 3\]; expected \[1, 14, 6\] or \[14, 6\]"),
    ({"rotations": random_rotations(2 * J).reshape(2, J, 3, 3)}, {},
     r"output 'rotations' has shape \[2, 14, 3, 3\]; expected \[1, 14, 3, 3\] or \[14, 3, 3\]"),
]


@pytest.mark.parametrize(("outputs", "rot_changes", "message"), WRONG_OUTPUTS)
def test_a_wrong_rotation_shape_is_refused_at_load(tmp_path: Path, outputs: dict[str, Any],
                                                   rot_changes: dict[str, Any], message: str) -> None:
    rot = {"name": "rotations", "kind": "matrix", "frame": "seg2world", **rot_changes}
    path = model_and_manifest(tmp_path, outputs, outputs={"rotations": rot})
    with pytest.raises(EstimatorError, match=message):
        OnnxEstimator(path)


@pytest.mark.parametrize(("extra", "spec", "message"), [
    ({"t": np.zeros((1, 4))}, {"translation": {"name": "t", "units": "m"}},
     r"outputs\.translation: output 't' has shape \[1, 4\]; expected \[1, 3\] or \[3\]"),
    ({"kp": np.zeros((1, 5, 4))}, {"keypoints_2d": {"name": "kp", "coordinates": "normalized"}},
     r"outputs\.keypoints_2d: output 'kp' has shape \[1, 5, 4\]; expected \[1, K, 2\|3\] or \[K, 2\|3\]"),
    ({"kp": np.zeros((5, 2))}, {"keypoints_2d": {"name": "kp", "coordinates": "normalized", "names": ["a"]}},
     r"outputs\.keypoints_2d\.names: 1 names for output 'kp' of shape \[5, 2\] \(5 keypoints\)"),
    ({"c": np.zeros((1, J - 2))}, {"confidence": {"name": "c"}},
     r"outputs\.confidence: output 'c' has shape \[1, 12\]; expected \[1, 14\] or \[14\]"),
    ({"t": np.zeros(3)}, {"translation": {"name": "pred_cam_t", "units": "m"}},
     r"outputs\.translation\.name: the model has no output 'pred_cam_t'; its outputs are \["),
])
def test_wrong_or_missing_other_outputs_are_refused(tmp_path: Path, extra: dict[str, Any],
                                                     spec: dict[str, Any], message: str) -> None:
    outputs = {"rotations": {"name": "rotations", "kind": "matrix", "frame": "seg2world"}, **spec}
    path = model_and_manifest(tmp_path, {"rotations": EYE, **extra}, outputs=outputs)
    with pytest.raises(EstimatorError, match=message):
        OnnxEstimator(path)


def test_the_rest_output_is_checked_at_load(tmp_path: Path) -> None:
    write_test_model(tmp_path / "m.onnx", {"rotations": EYE, "rest_rotations": np.zeros((J, 3, 3))})
    path = write_manifest(tmp_path, manifest_doc("m.onnx"), "model.json")
    with pytest.raises(EstimatorError, match=r"model\.json: rest\.output: output 'rest_rotations' \(read "
                                             r"once, on the dry run\): segment 'Spine': not a rotation"):
        OnnxEstimator(path)
    write_test_model(tmp_path / "m.onnx", {"rotations": EYE, "rest_rotations": np.zeros((J, 6))})
    with pytest.raises(EstimatorError, match=r"rest\.output: output 'rest_rotations' has shape \[14, 6\]; "
                                             r"expected \[1, 14, 3, 3\] or \[14, 3, 3\] \(as the rotations"):
        OnnxEstimator(path)
    path = write_manifest(tmp_path, manifest_doc("m.onnx", rest={"output": "rest"}), "model.json")
    with pytest.raises(EstimatorError, match=r"rest\.output: the model has no output 'rest'"):
        OnnxEstimator(path)


@pytest.mark.parametrize(("input_shape", "input_dtype", "edit", "message"), [
    ((1, 3, 32, 32), "float32", lambda d: d["input"].update(name="pixels"),
     r"model\.json: input\.name: the model has no input 'pixels'; its inputs are \['image'\]"),
    ((1, 3, 24, 32), "float32", lambda d: None,
     r"input\.size: the model's input 'image' has shape \[1, 3, 24, 32\], which does not take \[32, 32\] "
     r"images in NCHW layout"),
    ((1, 32, 32, 3), "float32", lambda d: None,
     r"input\.layout: the model's input 'image' has shape \[1, 32, 32, 3\]: no 3-channel axis where NCHW"),
    ((1, 3, 32, 32), "uint8", lambda d: None,
     r"input\.dtype: the model's input 'image' is tensor\(uint8\), expected tensor\(float\)"),
    ((2, 3, 32, 32), "float32", lambda d: None, r"input\.name: the model's input 'image' has batch size 2"),
    ((32, 32), "float32", lambda d: None, r"input\.name: expected an image input of rank 3 or 4"),
])
def test_input_mismatches_are_refused(tmp_path: Path, input_shape: tuple[Any, ...], input_dtype: str,
                                      edit: Callable[[dict[str, Any]], None], message: str) -> None:
    write_test_model(tmp_path / "m.onnx", {"rotations": EYE, "rest_rotations": EYE},
                     input_shape=input_shape, input_dtype=input_dtype)
    doc = manifest_doc("m.onnx")
    edit(doc)
    with pytest.raises(EstimatorError, match=message):
        OnnxEstimator(write_manifest(tmp_path, doc, "model.json"))


def test_missing_model_file_says_where_it_goes(tmp_path: Path) -> None:
    path = write_manifest(tmp_path, manifest_doc("absent.onnx"), "model.json")
    with pytest.raises(EstimatorError, match=r"model\.json: model: no such file '.*absent\.onnx' \(the "
                                             r"weights are not shipped"):
        OnnxEstimator(path)
    (tmp_path / "broken.onnx").write_bytes(b"not a model")
    path = write_manifest(tmp_path, manifest_doc("broken.onnx"), "model.json")
    with pytest.raises(EstimatorError, match=r"model\.json: model: onnxruntime cannot load broken\.onnx"):
        OnnxEstimator(path)


# -- the manifest names the field that is wrong ----------------------------------------------


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(doc: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        obj = doc
        for key in parents:
            obj = obj[key]
        if value is _DELETE:
            del obj[last]
        else:
            obj[last] = value
    return edit


_DELETE = object()

BAD_MANIFESTS = [
    (_set("format", "onnx"), r"model\.json: format: expected 'onnx-body-model', got 'onnx'"),
    (_set("format_version", 2), r"model\.json: format_version: expected one of \[1\], got 2"),
    (_set("outputs.rotations.name", _DELETE),
     r"model\.json: outputs\.rotations\.name: required field is missing"),
    (_set("outputs.rotations.kind", "quaternion"),
     r"outputs\.rotations\.kind: expected one of \['matrix', '6d'\], got 'quaternion'"),
    (_set("outputs.rotations.6d_layout", "rows"),
     r"outputs\.rotations\.6d_layout: only a 6d rotation output"),
    (_set("outputs.rotations.frame", "world"), r"outputs\.rotations\.frame: expected one of \['seg2world'"),
    (_set("outputs.rotation", {}), r"outputs: unknown field\(s\) \['rotation'\]"),
    (_set("outputs.translation", {"name": "t", "units": "cm"}),
     r"outputs\.translation\.units: expected one of"),
    (_set("outputs.keypoints_2d", {"name": "k", "coordinates": "pixels"}),
     r"outputs\.keypoints_2d\.coordinates"),
    (_set("input.size", [32]), r"input\.size: expected \[height, width\], got \[32\]"),
    (_set("input.size", [32, 0]), r"input\.size\[1\]: expected a positive integer, got 0"),
    (_set("input.layout", "CHW"), r"input\.layout: expected one of \['NCHW', 'NHWC'\], got 'CHW'"),
    (_set("input.crop", "pad"), r"input\.crop: expected one of \['full', 'letterbox', 'center_square'\]"),
    (_set("input.normalisation.std", [0.2, 0.0, 0.2]), r"input\.normalisation\.std: expected three positive"),
    (_set("input.normalisation.mean", [0.5]),
     r"input\.normalisation\.mean: expected a list of 3 finite numbers"),
    (_set("input.normalisation", _DELETE), r"input\.normalisation: required field is missing"),
    (_set("input.dtype", "uint8"), r"input\.normalisation: a uint8 input takes raw pixels"),
    (_set("input.pad_value", 300), r"input\.pad_value: expected a pixel value in 0\.\.255, got 300"),
    (_set("input.colour", "rgb"), r"input: unknown field\(s\) \['colour'\]"),
    (_set("segments", ["a", "b", "a"]), r"segments: duplicate name\(s\) \['a'\]"),
    (_set("segments", []), r"segments: expected at least 1 entries, got 0"),
    (_set("select", ["Hips", "Pelvis"]), r"select: segment\(s\) \['Pelvis'\] are not in segments"),
    (_set("select", "all"), r"select: expected \"table\" or a list of segment names, got 'all'"),
    (_set("rest", {"output": "a", "file": "b"}), r"rest: expected exactly one of \"output\""),
    (_set("up", [0, 2, 0]), r"up: expected a unit vector"),
    (_set("skeleton", "../soma.json"), r"skeleton: expected a file name under calibrations/skeletons"),
    (_set("table", "soma_gemx.json"), r"table: expected a table id such as 'soma_gemx'"),
    (_set("modle", "x.onnx"), r"\(top level\): unknown field\(s\) \['modle'\]"),
    # references to the calibrations
    (_set("skeleton", "smpl.json"), r"model\.json: skeleton: no skeleton file 'smpl\.json' in "
                                    r"calibrations/skeletons \(shipped: \[.*'soma\.json'"),
    (_set("table", "nope"), r"model\.json: table: no table 'nope': shipped are \["),
    (_set("table", "mhr_sam3d"), r"model\.json: table: .*table is for 'MHR', skeleton for 'SOMA'"),
    (_set("select", ["Hips", "Chest"]), r"model\.json: select: the table 'soma_gemx' reads segment\(s\) "
                                        r"\['RightLeg', 'LeftLeg'"),
    (_set("segments", ["Spine", *SOMA_TABLE_SEGMENTS[1:]]),
     r"model\.json: segments: the table 'soma_gemx' reads segment\(s\) \['Hips'\] that the model does not"),
    (_set("rest", _DELETE), r"model\.json: rest: required: skeleton soma\.json says rest_pose 'from_stream'"),
]


@pytest.mark.parametrize(("edit", "message"), BAD_MANIFESTS)
def test_manifest_errors_name_the_field(tmp_path: Path, edit: Callable[[dict[str, Any]], None],
                                        message: str) -> None:
    doc = manifest_doc("test_model.onnx")
    edit(doc)
    with pytest.raises(EstimatorError, match=message):
        load_manifest(write_manifest(tmp_path, doc, "model.json"))


def test_manifest_files_and_defaults(tmp_path: Path) -> None:
    with pytest.raises(EstimatorError, match=r"nope\.json: no such manifest file"):
        load_manifest(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{", encoding="utf-8")
    with pytest.raises(EstimatorError, match=r"bad\.json: not valid JSON"):
        load_manifest(tmp_path / "bad.json")
    doc = manifest_doc("sub/test_model.onnx", skeleton="soma", select=None, up=[0, 1, 0])
    m = parse_manifest(copy.deepcopy(doc), doc="inline", base_dir=tmp_path)
    assert m.model == tmp_path / "sub" / "test_model.onnx" and m.skeleton == "soma.json"
    assert m.select is None and m.up == (0.0, 1.0, 0.0) and m.rotations.layout_6d == "columns"
    assert m.input.normalisation == IMAGENET_NORM
    assert m.translation is None and m.keypoints is None and m.confidence is None
    with pytest.raises(EstimatorError, match=r"^inline: input\.name: required field is missing"):
        del doc["input"]["name"]
        parse_manifest(doc, doc="inline")


# -- per frame: never an exception -----------------------------------------------------------


@pytest.mark.parametrize(("rotations", "kind", "reason"), [
    (np.zeros((J, 3, 3)), "matrix",
     r"^rotations: segment 'Hips': not a rotation \(det = 0\); 11 more segment\(s\) unusable$"),
    (np.full((J, 3, 3), np.nan), "matrix",
     r"^rotations: segment 'Hips': missing \(all values NaN\); 11 more"),
    (-EYE, "matrix", r"^rotations: segment 'Hips': not a rotation \(det = -1\)"),
    (EYE * 1.1, "matrix", r"^rotations: segment 'Hips': not orthonormal"),
    (np.zeros((J, 6)), "6d",
     r"^rotations: segment 'Hips': degenerate 6D rotation: the first vector has zero"),
    (np.tile([1.0, 0, 0, 2.0, 0, 0], (J, 1)), "6d", r"^rotations: segment 'Hips': degenerate 6D rotation: "
                                                   r"the two vectors are parallel"),
])
def test_invalid_rotations_give_a_missing_frame_with_the_reason(tmp_path: Path, rotations: np.ndarray,
                                                                 kind: str, reason: str) -> None:
    rest = first_two_columns(EYE) if kind == "6d" else EYE
    rot_spec = {"name": "rotations", "kind": kind, "frame": "seg2world"}
    path = model_and_manifest(tmp_path, {"rotations": rotations[None], "rest_rotations": rest[None]},
                              outputs={"rotations": rot_spec})
    with OnnxEstimator(path) as est:
        frame = estimate(est, t=3.0, index=4)
    assert not frame.valid and (frame.t, frame.index) == (3.0, 4)
    assert frame.R.shape == (12, 3, 3) and np.isnan(frame.R).all()
    assert frame.reason.count("rotations") == 1 and re.search(reason, frame.reason), frame.reason


def test_a_bad_segment_outside_the_selection_does_not_matter(tmp_path: Path) -> None:
    R = random_rotations(J, 5)
    R[TEST_SEGMENTS.index("Head")] = 0.0
    path = model_and_manifest(tmp_path, {"rotations": R[None]})
    with OnnxEstimator(path) as est:
        assert estimate(est).valid


def test_near_rotations_are_repaired(tmp_path: Path) -> None:
    R = random_rotations(J, 6)
    path = model_and_manifest(tmp_path, {"rotations": (R * 1.002)[None]})
    with OnnxEstimator(path) as est:
        frame = estimate(est)
    assert frame.valid
    np.testing.assert_allclose(np.swapaxes(frame.R, -1, -2) @ frame.R, np.broadcast_to(np.eye(3), (12, 3, 3)),
                               atol=1e-12)
    np.testing.assert_allclose(frame.R, R[[TEST_SEGMENTS.index(s) for s in SOMA_TABLE_SEGMENTS]], atol=1e-6)


@pytest.mark.parametrize(("img", "reason"), [
    (np.zeros((48, 64, 3), dtype=np.float32),
     r"expected a BGR uint8 image \[H, W, 3\], got float32 \[48, 64, 3\]"),
    (np.zeros((48, 64), dtype=np.uint8), r"got uint8 \[48, 64\]"),
    (np.zeros((48, 64, 4), dtype=np.uint8), r"got uint8 \[48, 64, 4\]"),
    (np.zeros((0, 64, 3), dtype=np.uint8), r"got uint8 \[0, 64, 3\]"),
    (None, r"got NoneType"),
])
def test_bad_images_give_missing_frames(tmp_path: Path, img: Any, reason: str) -> None:
    files = write_constant_estimator(tmp_path)
    with OnnxEstimator(files.manifest) as est:
        frame = est.estimate(ImageFrame(img, t=0.5, index=2))
        assert not frame.valid and re.search(reason, frame.reason), frame.reason
        assert estimate(est, image(1, 1)).valid  # a one-pixel image is still an image
        assert estimate(est, image(1000, 3)).valid
        assert estimate(est, image()[:, ::-1]).valid  # a mirrored view, not a copy


class _FlakySession:
    """Wraps a real session: fails or changes an output's shape on request (test double)."""

    def __init__(self, session: Any) -> None:
        self.session, self.mode = session, "ok"

    def run(self, names: list[str], feed: dict[str, Any]) -> list[Any]:
        if self.mode == "raise":
            raise RuntimeError("device lost")
        out = self.session.run(names, feed)
        return [o[:, :-1] for o in out] if self.mode == "shape" else out

    def get_providers(self) -> list[str]:
        return list(self.session.get_providers())


def test_inference_failures_and_shape_changes_give_missing_frames(tmp_path: Path) -> None:
    files = write_constant_estimator(tmp_path)
    with OnnxEstimator(files.manifest) as est:
        flaky = _FlakySession(est._session)
        est._session = flaky
        flaky.mode = "raise"
        assert estimate(est).reason == "inference failed: device lost"
        flaky.mode = "shape"
        assert estimate(est).reason == "output 'rotations' changed shape from [1, 14, 3, 3] to [1, 13, 3, 3]"
        flaky.mode = "ok"
        assert estimate(est).valid


def test_close_releases_the_model(tmp_path: Path) -> None:
    est = OnnxEstimator(write_constant_estimator(tmp_path).manifest)
    assert "providers=['CPUExecutionProvider']" in repr(est)
    est.close()
    est.close()
    assert est.providers == [] and "closed" in repr(est)
    with pytest.raises(EstimatorError, match=r"estimate\(\) after close\(\)"):
        estimate(est)


# -- preprocessing and keypoints back in image pixels ----------------------------------------


IMAGENET_NORM = Normalisation(1 / 255, (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))


def spec(crop: str = "letterbox", *, h: int = 32, w: int = 32, **kw: Any) -> InputSpec:
    args: dict[str, Any] = {"name": "image", "height": h, "width": w, "layout": "NCHW", "dtype": "float32",
                            "color": "rgb", "crop": crop, "normalisation": IMAGENET_NORM}
    args.update(kw)
    return InputSpec(**args)


def test_letterbox_keypoints_map_back_to_original_pixels_exactly(tmp_path: Path) -> None:
    files = write_constant_estimator(tmp_path)  # 32 x 32 input, letterbox
    with OnnxEstimator(files.manifest) as est:
        frame = estimate(est, image(48, 64))
    # 64 x 48 -> scale 0.5, 32 x 24 pixels, 4 rows of border on top: x = u / 0.5, y = (v - 4) / 0.5
    uv = files.keypoints_input
    np.testing.assert_array_equal(frame.keypoints[:, 0], uv[:, 0] * 2)
    np.testing.assert_array_equal(frame.keypoints[:, 1], (uv[:, 1] - 4) * 2)
    np.testing.assert_array_equal(frame.keypoints[:, 2], uv[:, 2])
    np.testing.assert_array_equal(frame.keypoints[0], [0.0, -8.0, 1.0])
    assert est.info.keypoint_names == ("kp0", "kp1", "kp2", "kp3", "kp4")
    # an awkward size: 641 x 479 -> 32 x 24 (rounded), border 4 on top, 4 below
    _, crop = preprocess(image(479, 641), spec())
    assert (crop.sx, crop.sy, crop.ox, crop.oy) == (32 / 641, 24 / 479, 0.0, 4.0)
    pts = rng.uniform(0, 479, size=(50, 2))
    np.testing.assert_allclose(crop.to_image(crop.to_input(pts)), pts, rtol=1e-13)


@pytest.mark.parametrize(("crop_name", "h", "w"), [("letterbox", 479, 641), ("letterbox", 640, 360),
                                                   ("full", 479, 641), ("center_square", 300, 500),
                                                   ("center_square", 500, 300)])
def test_the_crop_transform_matches_where_the_pixels_land(crop_name: str, h: int, w: int) -> None:
    """A bright block in the image lands where CropTransform says (to a fraction of an input pixel)."""
    img = np.zeros((h, w, 3), dtype=np.uint8)
    y0, y1, x0, x1 = h // 3, h // 3 + h // 4, w // 3, w // 3 + w // 4
    img[y0:y1, x0:x1] = 255
    s = spec(crop_name, h=64, w=96, layout="NHWC", normalisation=Normalisation())
    tensor, crop = preprocess(img, s)
    assert tensor.shape == (64, 96, 3)
    mass = tensor[..., 0] / 255.0  # continuous coordinates: pixel i covers [i, i + 1)
    total = mass.sum()
    centre_uv = np.array([(mass.sum(axis=0) * (np.arange(96) + 0.5)).sum(),
                          (mass.sum(axis=1) * (np.arange(64) + 0.5)).sum()]) / total
    np.testing.assert_allclose(crop.to_image(centre_uv), [(x0 + x1) / 2, (y0 + y1) / 2],
                               atol=0.3 / min(crop.sx, crop.sy))
    np.testing.assert_allclose(total, (x1 - x0) * (y1 - y0) * crop.sx * crop.sy, rtol=0.03)


def test_center_square_and_full_keypoints(tmp_path: Path) -> None:
    files = write_constant_estimator(tmp_path, crop="center_square")
    with OnnxEstimator(files.manifest) as est:
        frame = estimate(est, image(60, 100))  # central 60 x 60 from x = 20, scale 32 / 60
    uv = files.keypoints_input
    np.testing.assert_allclose(frame.keypoints[:, :2], np.c_[uv[:, 0] * 60 / 32 + 20, uv[:, 1] * 60 / 32],
                               rtol=1e-12)
    files = write_constant_estimator(tmp_path, crop="full", size=(24, 40))
    with OnnxEstimator(files.manifest) as est:
        frame = estimate(est, image(48, 64))
    uv = files.keypoints_input
    np.testing.assert_allclose(frame.keypoints[:, :2], np.c_[uv[:, 0] * 64 / 40, uv[:, 1] * 48 / 24],
                               rtol=1e-12)


def test_normalized_keypoints_without_confidence(tmp_path: Path) -> None:
    kp = np.array([[0.5, 0.5], [0.0, 1.0]])
    outputs = {"rotations": {"name": "rotations", "kind": "matrix", "frame": "seg2world"},
               "keypoints_2d": {"name": "kp", "coordinates": "normalized", "names": ["centre", "corner"]}}
    path = model_and_manifest(tmp_path, {"rotations": EYE, "kp": kp}, outputs=outputs)
    with OnnxEstimator(path) as est:
        frame = estimate(est, image(48, 64))
        assert est.info.keypoint_names == ("centre", "corner")
    np.testing.assert_allclose(frame.keypoints, [[32.0, 24.0, 1.0], [0.0, 56.0, 1.0]], rtol=1e-12)


def test_normalisation_colour_order_layout_and_padding() -> None:
    img = np.zeros((16, 32, 3), dtype=np.uint8)
    img[...] = (10, 20, 30)  # B, G, R
    n = IMAGENET_NORM
    tensor, _ = preprocess(img, spec(pad_value=128.0))
    assert tensor.shape == (3, 32, 32) and tensor.dtype == np.float32 and tensor.flags.c_contiguous
    rgb = np.array([30, 20, 10]) / 255
    for c in range(3):
        np.testing.assert_allclose(tensor[c, 8:24], (rgb[c] - n.mean[c]) / n.std[c], rtol=1e-5)
        np.testing.assert_allclose(tensor[c, :8], (128 / 255 - n.mean[c]) / n.std[c], rtol=1e-5)
        np.testing.assert_allclose(tensor[c, 24:], (128 / 255 - n.mean[c]) / n.std[c], rtol=1e-5)
    tensor, _ = preprocess(img, spec("full", color="bgr", layout="NHWC", dtype="uint8", normalisation=None))
    assert tensor.shape == (32, 32, 3) and tensor.dtype == np.uint8
    np.testing.assert_array_equal(tensor[5, 7], [10, 20, 30])


def test_uint8_nhwc_model_with_dynamic_axes(tmp_path: Path) -> None:
    doc_input = {"name": "image", "size": [24, 40], "layout": "NHWC", "dtype": "uint8", "color": "bgr",
                 "crop": "letterbox"}
    R = random_rotations(J, 8)
    path = model_and_manifest(tmp_path, {"rotations": R}, input_shape=("batch", "height", "width", 3),
                              input_dtype="uint8", input=doc_input)
    with OnnxEstimator(path) as est:
        frame = estimate(est)
    assert frame.valid
    np.testing.assert_allclose(frame.R, R[[TEST_SEGMENTS.index(s) for s in SOMA_TABLE_SEGMENTS]], atol=1e-7)
    path = model_and_manifest(tmp_path, {"rotations": R}, input_shape=(24, 40, 3), input_dtype="uint8",
                              input=doc_input)
    with OnnxEstimator(path) as est:  # no batch axis on the input either
        assert estimate(est).valid


# -- execution providers ---------------------------------------------------------------------


def test_providers_are_chosen_in_order_or_named() -> None:
    have = ["AzureExecutionProvider", "CPUExecutionProvider", "CUDAExecutionProvider",
            "TensorrtExecutionProvider"]
    assert choose_providers(available=have) == ["TensorrtExecutionProvider", "CUDAExecutionProvider",
                                                "CPUExecutionProvider"]
    assert choose_providers(available=["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    assert choose_providers(available=[]) == ["CPUExecutionProvider"]
    assert choose_providers(["CUDAExecutionProvider", "CPUExecutionProvider"], available=have) == [
        "CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(EstimatorError, match=r"providers: \['CUDAExecutionProvider'\] requested, available"):
        choose_providers(["CUDAExecutionProvider"], available=["CPUExecutionProvider"])
    with pytest.raises(EstimatorError, match=r"providers: an empty list requested"):
        choose_providers([], available=have)


def test_explicit_providers_and_threads(tmp_path: Path) -> None:
    files = write_constant_estimator(tmp_path)
    with OnnxEstimator(files.manifest, providers=["CPUExecutionProvider"], threads=1,
                       provider_options={"CPUExecutionProvider": {}}) as est:
        assert est.providers == ["CPUExecutionProvider"] and estimate(est).valid
    with pytest.raises(EstimatorError, match=r"providers: \['NopeExecutionProvider'\]"):
        OnnxEstimator(files.manifest, providers=["NopeExecutionProvider"])


# -- the SAM 3D Body / MHR files -------------------------------------------------------------


SAM3D_MANIFEST = ROOT / "calibrations" / "onnx" / "sam3d_body.manifest.json"


def test_the_mhr_skeleton_and_uncalibrated_table_load() -> None:
    skeleton = load_skeleton(ROOT / "calibrations" / "skeletons" / "mhr.json")
    table = load_table("mhr_sam3d")
    assert table.skeleton == skeleton and skeleton.body_model == "MHR"
    assert table.status == "uncalibrated" and not table.is_clinical
    assert not any(c.clinical for c in table.channels)
    assert set(table.segment_names) <= skeleton.segment_names
    soma = load_table("soma_gemx")
    assert [c.name for c in table.channels] == [c.name for c in soma.channels]
    assert [c.role for c in table.channels] == [c.role for c in soma.channels]
    assert "NOT a calibration" in table.provenance["source"]


def test_the_sam3d_body_example_manifest(tmp_path: Path) -> None:
    m = load_manifest(SAM3D_MANIFEST)
    assert len(m.segments) == 127 and m.rotations.name == "pred_global_rots"
    assert (m.input.height, m.input.width, m.input.name) == (512, 512, "image")
    assert m.skeleton == "mhr.json" and m.table == "mhr_sam3d" and m.select == "table"
    table = load_table("mhr_sam3d")
    assert set(table.segment_names) <= set(m.segments)
    assert m.model.parent == SAM3D_MANIFEST.parent
    if not m.model.exists():  # no weights here: the estimator says where they go
        with pytest.raises(EstimatorError, match=r"sam3d_body\.manifest\.json: model: no such file .*"
                                                 r"sam3d_body\.onnx"):
            OnnxEstimator(m)
    # the same manifest drives a stand-in test model with 127 outputs and reads only what the table needs
    doc = json.loads(SAM3D_MANIFEST.read_text(encoding="utf-8"))
    R = random_rotations(127, 9)
    write_test_model(tmp_path / "test_model_sam3d_layout.onnx",
                     {"pred_global_rots": R[None], "pred_cam_t": np.array([[0.0, 0.2, 3.0]]),
                      "pred_keypoints_2d": np.zeros((1, 70, 2))}, input_shape=(1, 3, 512, 512))
    np.save(tmp_path / "rest.npy", np.broadcast_to(np.eye(3), (127, 3, 3)))
    doc.update(model="test_model_sam3d_layout.onnx", rest={"file": "rest.npy"})
    with OnnxEstimator(write_manifest(tmp_path, doc, "sam3d.json")) as est:
        assert est.info.segments == table.segment_names and not est.table.is_clinical
        frame = estimate(est, image(720, 1280))
    assert frame.valid
    np.testing.assert_allclose(frame.R, R[[m.segments.index(s) for s in table.segment_names]], atol=1e-7)
