"""The landmark rig: MediaPipe Pose's 33 world landmarks -> anatomical segment rotations.

Pure numpy, batched over any leading dimensions. docs/landmark_rig.md explains the design; the
calibration table that reads these frames is ``calibrations/mediapipe_landmarks.json``
(status ``geometric``) with the skeleton ``calibrations/skeletons/mediapipe_rig.json``.

Frames:
- MediaPipe's world landmarks are metres, hip-centred, camera-aligned: x right, y down (as in
  the image), z away from the camera.
- The *rig world* turns those axes so that a person facing the camera at neutral standing has
  identity rotations: X toward the camera, Y up, Z toward the image's left (the subject's
  right). ``RIG_FROM_MEDIAPIPE`` maps MediaPipe coordinates to rig-world coordinates.
- Every segment frame is X anterior, Y superior (proximal along the long axis), Z right, for
  left and right segments alike; the rest pose (neutral standing) is identity everywhere.

Construction per segment (``u`` = world up, unit vectors throughout):
- pelvis: Z along the hip line (left hip -> right hip), Y = up made perpendicular to Z. Pelvic
  tilt is therefore not observable (a level camera is assumed).
- torso: Z along the shoulder line, Y = hip centre -> shoulder centre made perpendicular to Z.
- thigh/shank (upper arm/forearm): Y along the segment from its distal to its proximal joint.
  Z is the normal of the knee's (elbow's) flexion plane, signed to agree with the fallback
  frame, while the joint is flexed by at least ``PLANE_FULL_DEG``. The fallback, used alone
  below ``PLANE_MIN_DEG`` and blended in between, is the parent frame swung by the minimal
  rotation onto the segment's long axis (zero twist relative to the parent), so a straight limb
  never flips its medio-lateral axis. It is singular only for a long axis pointing exactly
  opposite the parent's Y (an arm straight overhead).
- foot: X from heel to toe, Z = the shank's Z made perpendicular to X, Y = Z x X.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "LANDMARKS",
    "PLANE_FULL_DEG",
    "PLANE_MIN_DEG",
    "RIG_FROM_MEDIAPIPE",
    "SEGMENTS",
    "rig_confidence",
    "rig_rotations",
]

Float = NDArray[np.float64]

#: MediaPipe Pose landmark names, in its output order (33).
LANDMARKS: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_pinky", "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)
_I = {name: i for i, name in enumerate(LANDMARKS)}
_RL = ("right", "left")
# index arrays, not lists: numpy converts a list index on every use (the rig's hot path)
_HIPS = np.array([_I[f"{w}_hip"] for w in _RL])
_SHOULDERS = np.array([_I[f"{w}_shoulder"] for w in _RL])
_HEELS = np.array([_I[f"{w}_heel"] for w in _RL])
_TOES = np.array([_I[f"{w}_foot_index"] for w in _RL])
# limbs, batched in this order: right leg, left leg, right arm, left arm
_LIMB_PARENT = np.array([0, 0, 1, 1])  # pelvis, pelvis, torso, torso
_LIMB_PROXIMAL = np.concatenate([_HIPS, _SHOULDERS])
_LIMB_MIDDLE = np.array([_I[f"{w}_knee"] for w in _RL] + [_I[f"{w}_elbow"] for w in _RL])
_LIMB_DISTAL = np.array([_I[f"{w}_ankle"] for w in _RL] + [_I[f"{w}_wrist"] for w in _RL])

#: Segments the rig outputs, in order (the names of calibrations/skeletons/mediapipe_rig.json).
SEGMENTS: tuple[str, ...] = (
    "pelvis", "torso",
    "femur_r", "tibia_r", "foot_r", "femur_l", "tibia_l", "foot_l",
    "humerus_r", "forearm_r", "humerus_l", "forearm_l",
)
#: Landmarks that define each segment (its confidence is their lowest visibility).
SEGMENT_LANDMARKS: dict[str, tuple[str, ...]] = {
    "pelvis": ("left_hip", "right_hip"),
    "torso": ("left_hip", "right_hip", "left_shoulder", "right_shoulder"),
    **{f"femur_{s}": (f"{w}_hip", f"{w}_knee") for s, w in (("r", "right"), ("l", "left"))},
    **{f"tibia_{s}": (f"{w}_knee", f"{w}_ankle") for s, w in (("r", "right"), ("l", "left"))},
    **{f"foot_{s}": (f"{w}_ankle", f"{w}_heel", f"{w}_foot_index")
       for s, w in (("r", "right"), ("l", "left"))},
    **{f"humerus_{s}": (f"{w}_shoulder", f"{w}_elbow") for s, w in (("r", "right"), ("l", "left"))},
    **{f"forearm_{s}": (f"{w}_elbow", f"{w}_wrist") for s, w in (("r", "right"), ("l", "left"))},
}

_CONF_INDEX = np.array([[_I[n] for n in (names * 4)[:4]]  # padded by repetition to 4 columns
                        for names in (SEGMENT_LANDMARKS[seg] for seg in SEGMENTS)])

#: rig-world coordinates = RIG_FROM_MEDIAPIPE @ MediaPipe world coordinates (a proper rotation).
RIG_FROM_MEDIAPIPE: Float = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])
UP = np.array([0.0, 1.0, 0.0])
#: Flexion below which the flexion plane is ignored, and above which it is used alone (degrees).
PLANE_MIN_DEG, PLANE_FULL_DEG = 5.0, 20.0
_S_MIN, _S_FULL = np.sin(np.radians(PLANE_MIN_DEG)), np.sin(np.radians(PLANE_FULL_DEG))
_EPS = 1e-9


def rig_rotations(world_landmarks: ArrayLike) -> Float:
    """Segment rotations ``[..., 12, 3, 3]`` (seg2world, rig world) from ``[..., 33, 3]``.

    ``world_landmarks`` are MediaPipe world landmarks in metres (x right, y down, z away).
    Rows follow ``SEGMENTS``. Non-finite or degenerate input (coincident landmarks) gives NaN
    for the affected segments. The four limbs (and the two feet) are computed as one batch.
    """
    lm = np.asarray(world_landmarks, dtype=np.float64)
    if lm.shape[-2:] != (len(LANDMARKS), 3):
        raise ValueError(f"world_landmarks: expected shape [..., {len(LANDMARKS)}, 3], got {list(lm.shape)}")
    with np.errstate(invalid="ignore", divide="ignore"):  # degenerate input: NaN (once: it costs per call)
        return _rotations(lm)


def _rotations(lm: Float) -> Float:
    p = lm @ RIG_FROM_MEDIAPIPE.T
    hips, shoulders = p[..., _HIPS, :], p[..., _SHOULDERS, :]  # [..., 2, 3]: right, left
    y_hint = np.empty(hips.shape)  # pelvis: up; torso: hip centre -> shoulder centre
    y_hint[..., 0, :] = UP
    np.subtract(shoulders.sum(axis=-2), hips.sum(axis=-2), out=y_hint[..., 1, :])
    z_axis = np.empty(hips.shape)
    np.subtract(hips[..., 0, :], hips[..., 1, :], out=z_axis[..., 0, :])
    np.subtract(shoulders[..., 0, :], shoulders[..., 1, :], out=z_axis[..., 1, :])
    trunk = _frame_from_yz(y_hint, z_axis)  # [..., 2, 3, 3]: pelvis, torso
    parents = trunk[..., _LIMB_PARENT, :, :]
    upper, lower = _limb(parents, p[..., _LIMB_PROXIMAL, :], p[..., _LIMB_MIDDLE, :], p[..., _LIMB_DISTAL, :])
    feet = _foot(lower[..., :2, :, :], p[..., _HEELS, :], p[..., _TOES, :])
    # rows: pelvis torso femur_r tibia_r foot_r femur_l tibia_l foot_l humerus_r forearm_r humerus_l forearm_l
    out = np.concatenate([
        trunk,
        upper[..., 0:1, :, :], lower[..., 0:1, :, :], feet[..., 0:1, :, :],
        upper[..., 1:2, :, :], lower[..., 1:2, :, :], feet[..., 1:2, :, :],
        upper[..., 2:3, :, :], lower[..., 2:3, :, :], upper[..., 3:4, :, :], lower[..., 3:4, :, :],
    ], axis=-3)
    return out


def rig_confidence(visibility: ArrayLike) -> Float:
    """Per-segment confidence ``[..., 12]``: the lowest visibility of its defining landmarks."""
    vis = np.asarray(visibility, dtype=np.float64)
    if vis.shape[-1] != len(LANDMARKS):
        raise ValueError(f"visibility: expected shape [..., {len(LANDMARKS)}], got {list(vis.shape)}")
    out: Float = np.minimum(np.maximum(vis[..., _CONF_INDEX].min(axis=-1), 0.0), 1.0)  # np.clip, cheaper
    return out


# The helpers below run under ``rig_rotations``' errstate (NaN for degenerate input, no warning)
# and avoid numpy's per-call overheads (this module is on the ingest's hot path): reductions by
# method, products by fancy indexing, the same arithmetic per element.
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])
# vec([k]x) = k @ _SKEW: the cross-product matrix of k, flattened
_SKEW = np.zeros((3, 9))
_EYE = np.eye(3)
_SKEW[2, 1], _SKEW[1, 2], _SKEW[0, 5] = -1.0, 1.0, -1.0
_SKEW[2, 3], _SKEW[1, 6], _SKEW[0, 7] = 1.0, -1.0, 1.0


def _norm(v: Float) -> Float:
    out: Float = np.sqrt((v * v).sum(axis=-1, keepdims=True))
    return out


def _cross(a: Float, b: Float) -> Float:
    """``np.cross`` for [..., 3]: component i is ``a[i+1] b[i+2] - a[i+2] b[i+1]``."""
    out: Float = a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]
    return out


def _unit(v: Float) -> Float:
    n = _norm(v)
    return np.where(n > _EPS, v / n, np.nan)


def _dot(a: Float, b: Float) -> Float:
    out: Float = (a * b).sum(axis=-1, keepdims=True)
    return out


def _columns(x: Float, y: Float, z: Float) -> Float:
    """``np.stack([x, y, z], axis=-1)`` (of equal shapes) without its per-call overhead."""
    out = np.empty((*x.shape, 3))
    out[..., 0], out[..., 1], out[..., 2] = x, y, z
    return out


def _frame_from_yz(y_hint: ArrayLike, z: Float) -> Float:
    """Frame with Z along ``z`` and Y along ``y_hint`` made perpendicular to Z (X = Y x Z)."""
    zu = _unit(z)
    yh = np.broadcast_to(np.asarray(y_hint, dtype=np.float64), zu.shape)
    y = _unit(yh - _dot(yh, zu) * zu)
    return _columns(_cross(y, zu), y, zu)


def _swing(a: Float, b: Float) -> Float:
    """Minimal rotation taking unit ``a`` to unit ``b`` (NaN when they are opposite)."""
    k = _cross(a, b)
    c = _dot(a, b)[..., None]
    K = (k @ _SKEW).reshape((*k.shape[:-1], 3, 3))
    return _EYE + K + (K @ K) / np.where(1.0 + c > _EPS, 1.0 + c, np.nan)


def _zero_twist(parent: Float, y: Float) -> Float:
    """The parent frame swung by the minimal rotation that takes its Y onto ``y``."""
    return _swing(parent[..., :, 1], y) @ parent


def _limb(parent: Float, proximal: Float, middle: Float, distal: Float) -> tuple[Float, Float]:
    """Upper and lower segment frames of a two-segment limb (thigh/shank, upper arm/forearm)."""
    y_up = _unit(proximal - middle)
    y_low = _unit(middle - distal)
    normal = _cross(y_up, -y_low)  # |normal| = sin(flexion)
    sin_flex = _norm(normal)
    weight = _smoothstep((sin_flex - _S_MIN) / (_S_FULL - _S_MIN))
    upper = _toward_plane(_zero_twist(parent, y_up), y_up, normal, weight)
    lower = _toward_plane(_zero_twist(upper, y_low), y_low, normal, weight)
    return upper, lower


def _toward_plane(fallback: Float, y: Float, normal: Float, weight: Float) -> Float:
    """``fallback`` with its Z turned toward the flexion-plane normal by ``weight`` (0..1)."""
    z_fb = fallback[..., :, 2]
    signed = np.where(_dot(normal, z_fb) < 0.0, -normal, normal)
    z = weight * _unit_or_zero(signed) + (1.0 - weight) * z_fb
    z = _unit(z - _dot(z, y) * y)
    return _columns(_cross(y, z), y, z)


def _foot(shank: Float, heel: Float, toe: Float) -> Float:
    x = _unit(toe - heel)
    z_shank = shank[..., :, 2]
    z = _unit(z_shank - _dot(z_shank, x) * x)
    return _columns(x, _cross(z, x), z)


def _unit_or_zero(v: Float) -> Float:
    n = _norm(v)
    return np.where(n > _EPS, v / np.where(n > _EPS, n, 1.0), 0.0)


def _smoothstep(x: Float) -> Float:
    x = np.minimum(np.maximum(x, 0.0), 1.0)  # np.clip, without its per-call overhead (NaN stays NaN)
    return x * x * (3.0 - 2.0 * x)
