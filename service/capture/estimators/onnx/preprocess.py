"""Image preprocessing for an ONNX body model, and the map of its keypoints back to the image.

Images arrive as OpenCV BGR uint8 ``[H, W, 3]`` and are converted to the model's colour order,
cropped (``full``: stretch; ``letterbox``: keep the aspect ratio, pad; ``center_square``: the
central square), resized, normalised ``x = (pixel * scale - mean) / std`` per channel in the
model's channel order, and laid out NCHW or NHWC (``preprocess``). Pixel coordinates are
continuous: pixel ``(i, j)`` covers ``[i, i + 1) x [j, j + 1)``, so its centre is
``(i + 0.5, j + 0.5)``. The crop is the affine map ``u = sx x + ox``, ``v = sy y + oy`` from
image to model-input pixels (``CropTransform``); ``keypoints_to_image`` maps the model's
keypoints back to the original image with its inverse.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.capture.estimators.onnx.manifest import InputSpec, KeypointsSpec

__all__ = ["CropTransform", "keypoints_to_image", "preprocess"]

Float = NDArray[np.float64]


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


def keypoints_to_image(raw: NDArray[Any], crop: CropTransform, spec: KeypointsSpec,
                       input_spec: InputSpec) -> Float:
    """A model's keypoints ``[K, 2|3]`` (no batch axis) -> image pixels and confidence ``[K, 3]``
    (confidence 1 when the model gives none; NaN confidence -> 0)."""
    k = raw.astype(np.float64)
    uv = k[:, :2]
    if spec.coordinates == "normalized":
        uv = uv * (input_spec.width, input_spec.height)
    out = np.empty((len(k), 3))
    out[:, :2] = crop.to_image(uv)
    out[:, 2] = np.clip(np.nan_to_num(k[:, 2], nan=0.0), 0.0, 1.0) if k.shape[1] == 3 else 1.0
    return out
