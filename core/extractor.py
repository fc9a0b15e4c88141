"""Clinical joint angles from per-segment world rotations (paper section 2.2), frame by frame.

Use: build one ``AngleExtractor(table, segments=...)`` per stream, then call ``update(R, t,
root)`` once per captured frame in capture order. ``extract_batch`` does the same over a whole
recording and gives the same numbers. Per frame and joint (parent P, child C, sides r/l):

1. ``R_local = R_P^T R_C``, ``R_motion = R_local R_rest_local^T`` (parent-frame coordinates);
   the pelvis (root) uses its world rotation with the heading removed (``core.pelvis``);
2. swing-twist of ``R_motion`` about the table's ``e1``: ``c0`` = twist, ``c1, c2`` = swing
   rotation vector . ``e2``, ``e3``, in degrees; ``c0`` and the swing vector are unwrapped over
   time so that no channel jumps by 360 degrees, and a row goes back to the principal branch
   when a channel leaves its joint limits (``core.unwrap``, ``core.limits``);
3. ``theta = s * (w . c) + delta`` per channel (``s`` the per-side sign);
4. the causal filter of ``core.filters`` (Butterworth 6 Hz by default);
5. plausibility: a channel the joint limits list whose value (before or after the filter) lies
   outside its range is blanked (NaN) and flagged (``AngleFrame.implausible``,
   ``AngleSeries.implausible``); a value blanked before the filter is a missing sample to it,
   so it never leaks into the neighbouring frames (``docs/conventions.md``, "Plausibility").

Bad input never raises out of ``update``: the frame comes back with ``valid=False``, NaN angles
and a ``reason``; the stream goes on. A stream that lacks a segment the table needs, or a bad
rest pose, is refused when the extractor is built (``ValueError``).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.filters import FilterInfo, FilterSpec, filter_series, make_filter
from core.limits import HALF_TURN, JointLimits, load_joint_limits
from core.pelvis import (
    HeadingRemoval,
    PelvisSpec,
    TravelDirection,
    relative_yaw_deg,
    relative_yaw_deg_array,
    travel_velocity_series,
)
from core.rotations import (
    AxisDecomposition,
    Components,
    RotationReport,
    all_proper_rotations,
    check_rotation_matrices,
    check_unit_vector,
    inspect_rotations,
    orthonormalize,
)
from core.tables import Channel, Table
from core.unwrap import Bounds, BranchTracker, YawTracker, branch_series, yaw_series

__all__ = ["AngleExtractor", "AngleFrame", "AngleSeries", "Plausible", "blank_implausible", "extract_batch",
           "joint_components"]

Float = NDArray[np.float64]
Bool = NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class AngleFrame:
    """One output frame: ``angles [K]`` in degrees in ``channels`` order, NaN where undefined.

    ``implausible``: the indices (``channels`` order) of the channels whose value left their
    joint limits in this frame and were blanked (NaN in ``angles``); empty for most frames.
    """

    t: float
    angles: Float
    valid: bool
    reason: str | None = None
    implausible: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class AngleSeries:
    """A whole recording's output: ``angles [T, K]`` degrees, ``valid [T]``, ``reasons [T]``;
    ``implausible [T, K]``: the samples blanked for leaving their joint limits (NaN in
    ``angles``), as ``AngleFrame.implausible`` frame by frame."""

    t: Float
    angles: Float
    valid: Bool
    reasons: list[str | None]
    channels: tuple[Channel, ...]
    filter: FilterInfo
    implausible: Bool

    @property
    def implausible_counts(self) -> dict[str, int]:
        """Per channel name, how many samples were blanked (every channel, 0 included)."""
        counts = self.implausible.sum(axis=0).tolist()
        return {c.name: int(n) for c, n in zip(self.channels, counts, strict=True)}


@dataclass(frozen=True, slots=True)
class _Plan:
    """A table compiled for one stream's segment layout; rows = (joint, side) pairs."""

    parent: NDArray[np.intp]  # [N] segment index of each row's parent (root: its own child)
    child: NDArray[np.intp]  # [N]
    kernel: AxisDecomposition  # decomposes Q @ rest_local^T about e1, projects on e2, e3
    bounds: Bounds  # the component channels' joint limits, for the unwrapping
    weights: Float  # [K, 3N] signed weights, one row per channel
    offsets: Float  # [K]
    needed: NDArray[np.intp]  # segment indices the table reads
    needed_names: tuple[str, ...]
    root_row: int | None
    root_segment: int
    heading: HeadingRemoval
    forward_local: Float  # [3]
    up: Float  # [3]
    yaw_channel: int | None
    yaw_sign: float
    yaw_offset: float
    yaw_range: tuple[float, float]
    n_segments: int
    plausible: Plausible  # the output rule: channels outside their joint limits are blanked


@dataclass(frozen=True, slots=True)
class Plausible:
    """The plausibility rule for one channel layout: ``lo [K] <= value <= hi [K]`` (degrees),
    the joint limits' ranges (``core.limits``); a channel the limits do not list gets
    ``(-inf, inf)`` and is never blanked."""

    lo: Float
    hi: Float
    checked: bool  # some channel has a range

    @classmethod
    def of(cls, names: Sequence[str], limits: JointLimits | None = None) -> Plausible:
        limits = limits or load_joint_limits()
        ranges = [limits.ranges.get(n, (-math.inf, math.inf)) for n in names]
        lo = np.array([r[0] for r in ranges], dtype=np.float64)
        hi = np.array([r[1] for r in ranges], dtype=np.float64)
        return cls(lo, hi, bool(np.isfinite(lo).any() or np.isfinite(hi).any()))

    def outside(self, x: Float) -> Bool:
        """Where ``x [..., K]`` is finite and outside its channel's range."""
        if not self.checked:
            return np.zeros(x.shape, dtype=bool)
        out: Bool = (x < self.lo) | (x > self.hi)  # False for NaN
        return out

    def blank(self, x: Float) -> tuple[Float, Bool]:
        """``x`` with the samples outside their range set to NaN (a copy where any is), and
        where they were."""
        bad = self.outside(x)
        if bad.any():
            x = np.where(bad, np.nan, x)
        return x, bad


def blank_implausible(angles: ArrayLike, names: Sequence[str], limits: JointLimits | None = None
                      ) -> tuple[Float, Bool]:
    """The plausibility rule on any angle series ``angles [..., K]`` (degrees, columns named
    ``names``): ``(angles with the values outside their joint limits set to NaN, where)``.
    The extractor applies it to its output; the summary and the exports apply it again to
    what they read (a session stored before the rule, an imported file)."""
    x = np.asarray(angles, dtype=np.float64)
    if x.shape[-1:] != (len(names),):
        raise ValueError(f"blank_implausible: expected angles [..., {len(names)}] (one column per "
                         f"name), got {list(x.shape)}")
    return Plausible.of(names, limits).blank(x)


def _compile(table: Table, segments: Sequence[str], rest: Float, up: Float,
             limits: JointLimits | None = None) -> _Plan:
    index = {name: i for i, name in enumerate(segments)}
    channels = table.channels  # (a property that builds them: once here)
    segment_names = table.segment_names
    missing = [n for n in segment_names if n not in index]
    if missing:
        raise ValueError(f"stream lacks segment(s) {missing} that table {table.id!r} needs; "
                         f"it has {list(segments)}")
    parent: list[int] = []
    child: list[int] = []
    rest_local: list[Float] = []
    e1, e2, e3 = [], [], []
    n_rows = sum(len(j.sides) for j in table.joints)
    weights = np.zeros((len(channels), 3 * n_rows))
    offsets = np.zeros(len(channels))
    root_row, yaw = None, None
    bound_rows: list[int] = []
    bound_channels: list[int] = []
    k = 0  # channel index, in table.channels order
    for joint in table.joints:
        for side in joint.sides:
            row = len(parent)
            c = index[joint.child[side]]
            p_name = joint.parent[side]
            p = c if p_name is None else index[p_name]
            if p_name is None:
                root_row = row
                rest_local.append(np.eye(3))
            else:
                rest_local.append(rest[p].T @ rest[c])
            parent.append(p)
            child.append(c)
            e1.append(joint.e1)
            e2.append(joint.e2)
            e3.append(joint.e3)
            for ch in joint.channels:
                sign = float(ch.sign[side])
                if ch.source == "travel_yaw":
                    yaw = (k, sign, ch.offset_deg)
                else:
                    weights[k, 3 * row : 3 * row + 3] = sign * np.asarray(ch.weights)
                    offsets[k] = ch.offset_deg
                    bound_rows.append(row)
                    bound_channels.append(k)
                k += 1
    root_seg = child[root_row] if root_row is not None else 0
    needed = sorted({index[n] for n in segment_names})
    kernel = AxisDecomposition(e1, e2, e3, np.swapaxes(np.array(rest_local), -1, -2), degrees=True)
    limits = limits or load_joint_limits()
    names = [c.name for c in channels]
    ranges = np.array([limits.ranges.get(names[i], HALF_TURN) for i in bound_channels]).reshape(-1, 2)
    rows = np.array(bound_rows, dtype=np.intp)
    cols = 3 * rows[:, None] + np.arange(3)
    bounds = Bounds(row=rows, w=weights[bound_channels][np.arange(len(rows))[:, None], cols],
                    offset=offsets[bound_channels], lo=ranges[:, 0].copy(), hi=ranges[:, 1].copy(),
                    n_rows=n_rows)
    return _Plan(
        parent=np.array(parent, dtype=np.intp),
        child=np.array(child, dtype=np.intp),
        kernel=kernel,
        bounds=bounds,
        weights=weights,
        offsets=offsets,
        needed=np.array(needed, dtype=np.intp),
        needed_names=tuple(segments[i] for i in needed),
        root_row=root_row,
        root_segment=root_seg,
        heading=HeadingRemoval(up, rest[root_seg].T @ up),
        forward_local=np.asarray(table.skeleton.pelvis_forward, dtype=np.float64),
        up=up,
        yaw_channel=None if yaw is None else yaw[0],
        yaw_sign=0.0 if yaw is None else yaw[1],
        yaw_offset=0.0 if yaw is None else yaw[2],
        yaw_range=HALF_TURN if yaw is None else limits.ranges.get(names[yaw[0]], HALF_TURN),
        n_segments=len(segments),
        plausible=Plausible.of(names, limits),
    )


def _plan_key(plan: _Plan, max_gap_s: float) -> bytes:
    """A digest of every number ``plan`` and the branch tracking (``max_gap_s``) compute with:
    extractors with the same key turn the same frames, after the same history, into the same
    angles before filtering (``core.multistream`` steps them as one)."""
    h = hashlib.blake2b(repr(max_gap_s).encode(), digest_size=16)

    def add(value: object) -> None:
        if isinstance(value, np.ndarray):
            h.update(f"{value.dtype}{value.shape}".encode())
            h.update(np.ascontiguousarray(value).tobytes())
        elif isinstance(value, Bounds | Plausible):
            for f in fields(value):
                add(getattr(value, f.name))
        elif isinstance(value, AxisDecomposition):
            for arr in (value.e1, value.e23, value.post, value._functionals):
                add(arr)
            h.update(repr(value.scale).encode())
        elif isinstance(value, HeadingRemoval):
            add(value._linear)
        else:
            h.update(repr(value).encode())
        h.update(b";")

    for f in fields(plan):
        add(getattr(plan, f.name))
    return h.digest()


def _components(plan: _Plan, R: Float) -> Components:
    """Swing-twist components (degrees) of every row from world rotations ``R [..., J, 3, 3]``.

    Row motion: ``R_local = R_P^T R_C`` then ``R_motion = R_local R_rest_local^T`` (the kernel
    applies the rest factor); the root row is the pelvis without heading (``HeadingRemoval``).
    """
    if R.ndim == 3:  # one frame
        Q = np.swapaxes(R[plan.parent], 1, 2) @ R[plan.child]
    else:
        Q = np.swapaxes(R[:, plan.parent], -1, -2) @ R[:, plan.child]
    if plan.root_row is not None:
        Q[..., plan.root_row, :, :] = plan.heading(R[..., plan.root_segment, :, :])
    return plan.kernel(Q)


def _combine(plan: _Plan, twist: Float, proj: Float) -> Float:
    """``theta [..., K]`` from unwrapped twist ``[..., N]`` and swing projections ``[..., N, 2]``."""
    comps = np.concatenate([twist[..., None], proj], axis=-1).reshape((*twist.shape[:-1], -1))
    theta: Float = comps @ plan.weights.T + plan.offsets
    return theta


def joint_components(table: Table, R: ArrayLike, *, segments: Sequence[str],
                     rest: ArrayLike | None = None, up: ArrayLike | None = None) -> Float:
    """Raw components ``c [..., N, 3]`` (degrees, not unwrapped) per (joint, side) row.

    For calibration: no validation, filtering or combination. Rows follow ``table.joints``
    with sides r then l.
    """
    plan = _compile(table, segments, *_rest_and_up(table, segments, rest, up))
    comps = _components(plan, np.asarray(R, dtype=np.float64))
    out: Float = np.concatenate([comps.twist[..., None], comps.proj], axis=-1)
    return out


def _rest_and_up(
    table: Table, segments: Sequence[str], rest: ArrayLike | None, up: ArrayLike | None
) -> tuple[Float, Float]:
    if rest is None:
        if table.skeleton.rest_pose == "from_stream":
            raise ValueError(f"table {table.id!r} ({table.body_model}) needs the body model's "
                             "rest pose from the stream: pass rest=[J, 3, 3] world rotations")
        rest_arr = np.broadcast_to(np.eye(3), (len(segments), 3, 3)).copy()
    else:
        rest_arr = check_rotation_matrices(rest, name="rest")
        if rest_arr.shape != (len(segments), 3, 3):
            raise ValueError(f"rest: expected shape [{len(segments)}, 3, 3] (one per stream "
                             f"segment), got {list(rest_arr.shape)}")
    up_vec = check_unit_vector(table.skeleton.up if up is None else up, name="up", tol=1e-3)
    return rest_arr, up_vec


@dataclass(slots=True)
class _Inputs:
    R: Float
    t: float
    root: tuple[float, float, float] | None
    reason: str | None = None


class AngleExtractor:
    """Stateful clinical-angle extraction for one stream (one person, one segment layout).

    Args:
        table: the calibration table (``core.tables.load_table``).
        segments: the stream's segment names, in the order of its rotation arrays.
        rest: the body model's rest pose as world rotations ``[J, 3, 3]`` in the same world
            frame as the stream; required when the skeleton says ``rest_pose: from_stream``,
            identity otherwise.
        up: world up axis of the stream ``[3]``; default the skeleton's.
        filter: the smoothing (``FilterSpec(kind="none")`` switches it off).
        pelvis: settings of the pelvis-rotation surrogate.
        check_inputs: validate every rotation (finite, det > 0, orthonormal). Switch off only
            when the producer is known to emit valid rotations; shapes and times are always
            checked.
        limits: the joint limits that keep the unwrapping on a plausible branch and blank the
            output values outside them; default the shipped ``calibrations/joint_limits.json``.
            A channel it does not list gets ``[-180, 180]`` for the unwrapping and is never
            blanked.
        blank: blank implausible values (NaN) as well as flag them (the default). False keeps
            the values and only flags them (``AngleFrame.implausible``): for a store that
            applies the rule again when it reads (the live recorder's raw series, so that a
            session's summary can count them).

    ``channels`` describes the outputs; ``update`` returns an ``AngleFrame`` per call.
    """

    def __init__(
        self,
        table: Table,
        *,
        segments: Sequence[str],
        rest: ArrayLike | None = None,
        up: ArrayLike | None = None,
        filter: FilterSpec | None = None,
        pelvis: PelvisSpec | None = None,
        check_inputs: bool = True,
        limits: JointLimits | None = None,
        blank: bool = True,
    ) -> None:
        self.table = table
        self.blank = blank
        self.segments = tuple(segments)
        rest_arr, up_vec = _rest_and_up(table, self.segments, rest, up)
        self._plan = _compile(table, self.segments, rest_arr, up_vec, limits)
        self.channels: tuple[Channel, ...] = table.channels
        self.filter_spec = filter or FilterSpec()
        self.pelvis_spec = pelvis or PelvisSpec()
        self.check_inputs = check_inputs
        self._up = (float(up_vec[0]), float(up_vec[1]), float(up_vec[2]))
        self._nan = np.full(len(self.channels), np.nan)
        self._all_needed = bool(np.array_equal(self._plan.needed, np.arange(len(self.segments))))
        #: extractors with equal keys compute the same unfiltered angles (``core.multistream``)
        self.layout_key = _plan_key(self._plan, self.filter_spec.max_gap_s)
        self.reset()

    def reset(self) -> None:
        """Forget all history (filter, unwrapping, travel): the next frame starts afresh."""
        self._filter = make_filter(self.filter_spec, len(self.channels))
        plan = self._plan
        self._unwrap = BranchTracker(self.filter_spec.max_gap_s, plan.bounds)
        self._yaw_unwrap = YawTracker(self.filter_spec.max_gap_s, plan.yaw_sign, plan.yaw_offset,
                                      plan.yaw_range)
        self._travel = TravelDirection(self.pelvis_spec, self._up)
        self._last_t = -math.inf

    def filter_info(self) -> FilterInfo:
        """The filter's state for the stream's metadata (effective cut-off, clamping)."""
        return self._filter.info()

    def update(self, R: ArrayLike, t: float, root: ArrayLike | None = None) -> AngleFrame:
        """Angles for one frame: world rotations ``R [J, 3, 3]`` (seg2world) in the stream's
        segment order, capture time ``t`` in seconds (strictly increasing), optional root /
        centre-of-mass position ``root [3]`` in metres (world frame)."""
        inputs = self._read(R, t, root)
        if inputs.reason is not None:
            time_ok = inputs.t > self._last_t and math.isfinite(inputs.t)
            if time_ok:
                self._last_t = inputs.t
                self._filter.update(inputs.t, self._nan)
            return AngleFrame(inputs.t, self._nan.copy(), False, inputs.reason)
        self._last_t = inputs.t
        plan = self._plan
        twist, proj = self._unwrap.update(inputs.t, _components(plan, inputs.R))
        theta = _combine(plan, twist, proj)
        if plan.yaw_channel is not None:
            theta[plan.yaw_channel] = self._yaw(inputs)
        rule = plan.plausible
        if self.blank:
            theta, before = rule.blank(theta)
            y, after = rule.blank(self._filter.update(inputs.t, theta))
        else:
            before = rule.outside(theta)
            y = self._filter.update(inputs.t, theta)
            after = rule.outside(y)
        bad = before | after
        return AngleFrame(inputs.t, y, True, None,
                          tuple(np.flatnonzero(bad).tolist()) if bad.any() else ())

    def _yaw(self, inputs: _Inputs) -> float:
        plan = self._plan
        velocity = self._travel.update(inputs.t, inputs.root)
        forward = inputs.R[plan.root_segment] @ plan.forward_local
        yaw = relative_yaw_deg((float(forward[0]), float(forward[1]), float(forward[2])),
                               velocity, self._up, self.pelvis_spec.min_speed_m_s)
        return self._yaw_unwrap.update(inputs.t, yaw)

    def _read(self, R: ArrayLike, t: float, root: ArrayLike | None) -> _Inputs:
        """Validate one frame's inputs; never raises, sets ``reason`` instead."""
        J = self._plan.n_segments
        try:
            t_val = float(t)
        except (TypeError, ValueError):
            return _Inputs(np.empty(0), math.nan, None, f"t: expected seconds as a number, got {t!r}")
        try:
            R_arr = np.asarray(R, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            return _Inputs(np.empty(0), t_val, None, f"R: expected numbers ({exc})")
        if R_arr.shape != (J, 3, 3):
            return _Inputs(R_arr, t_val, None,
                           f"R: expected shape [{J}, 3, 3], got {list(R_arr.shape)}")
        if not math.isfinite(t_val):
            return _Inputs(R_arr, t_val, None, f"t: expected a finite time, got {t_val}")
        if t_val <= self._last_t:
            return _Inputs(R_arr, t_val, None, f"t: {t_val:.6f} s is not after the previous "
                           f"frame ({self._last_t:.6f} s)")
        root_vec, reason = _read_root(root)
        if reason is not None:
            return _Inputs(R_arr, t_val, None, reason)
        if self.check_inputs:
            needed = self._plan.needed
            sub = R_arr if self._all_needed else R_arr[needed]
            if all_proper_rotations(sub):
                return _Inputs(R_arr, t_val, root_vec)
            report = inspect_rotations(sub)
            if report.bad.any():
                return _Inputs(R_arr, t_val, None, _defect_reason(self._plan, report))
            if report.near.any():
                R_arr = R_arr.copy()
                R_arr[needed[report.near]] = orthonormalize(R_arr[needed[report.near]])
        return _Inputs(R_arr, t_val, root_vec)


def _read_root(root: ArrayLike | None) -> tuple[tuple[float, float, float] | None, str | None]:
    """``(root, reason)``: None for absent or non-finite roots; a reason for a malformed one."""
    if root is None:
        return None, None
    try:
        arr = np.asarray(root, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        return None, f"root: expected 3 numbers ({exc})"
    if arr.shape != (3,):
        return None, f"root: expected shape [3], got {list(arr.shape)}"
    x, y, z = arr.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return None, None
    return (x, y, z), None


def _defect_reason(plan: _Plan, report: RotationReport) -> str:
    """``"segment LeftFoot: missing (all values NaN)"`` etc., for one frame's report."""
    names = [plan.needed_names[i] for i in np.flatnonzero(report.bad)]
    if len(names) == len(plan.needed_names) and all(w.startswith("missing") for w in report.reasons):
        return "no pose: every segment is missing (all values NaN)"
    parts = [f"{n}: {w}" for n, w in zip(names, report.reasons, strict=True)]
    more = f"; and {len(parts) - 4} more" if len(parts) > 4 else ""
    return "segment " + "; ".join(parts[:4]) + more


# -- batch -----------------------------------------------------------------------------------


def extract_batch(
    table: Table,
    R: ArrayLike,
    t: ArrayLike,
    *,
    segments: Sequence[str],
    root: ArrayLike | None = None,
    rest: ArrayLike | None = None,
    up: ArrayLike | None = None,
    filter: FilterSpec | None = None,
    pelvis: PelvisSpec | None = None,
    check_inputs: bool = True,
    limits: JointLimits | None = None,
    blank: bool = True,
) -> AngleSeries:
    """``AngleExtractor.update`` over a whole recording: ``R [T, J, 3, 3]``, ``t [T]``,
    optional ``root [T, 3]``; same arguments, same results, vectorised over time.

    Raises ``ValueError`` only for arrays of the wrong overall shape; bad frames are rejected
    per frame with the same reasons as the streaming path.
    """
    ex = AngleExtractor(table, segments=segments, rest=rest, up=up, filter=filter,
                        pelvis=pelvis, check_inputs=check_inputs, limits=limits, blank=blank)
    plan, spec = ex._plan, ex.filter_spec
    R_arr = np.asarray(R, dtype=np.float64)
    t_arr = np.asarray(t, dtype=np.float64)
    T, J = len(t_arr), plan.n_segments
    if t_arr.ndim != 1 or R_arr.shape != (T, J, 3, 3):
        raise ValueError(f"expected R [T, {J}, 3, 3] and t [T], got R {list(R_arr.shape)} "
                         f"and t {list(t_arr.shape)}")
    root_arr = None if root is None else np.asarray(root, dtype=np.float64)
    if root_arr is not None and root_arr.shape != (T, 3):
        raise ValueError(f"root: expected shape [{T}, 3], got {list(root_arr.shape)}")
    reasons: list[str | None] = [None] * T
    time_ok, prev_max = _increasing(t_arr)
    for i in np.flatnonzero(~time_ok).tolist():
        reasons[i] = (f"t: expected a finite time, got {t_arr[i]}" if not math.isfinite(t_arr[i])
                      else f"t: {t_arr[i]:.6f} s is not after the previous frame ({prev_max[i]:.6f} s)")
    valid = time_ok.copy()
    if check_inputs:
        all_needed = np.array_equal(plan.needed, np.arange(J))
        report = inspect_rotations(R_arr if all_needed else R_arr[:, plan.needed])
        if report.bad.any():
            bad_frames = report.bad.any(axis=1) & valid
            starts = np.concatenate(([0], np.cumsum(report.bad.sum(axis=1))))
            for i in np.flatnonzero(bad_frames).tolist():
                frame = RotationReport(report.bad[i], report.near[i],
                                       report.reasons[starts[i] : starts[i + 1]])
                reasons[i] = _defect_reason(plan, frame)
            valid &= ~bad_frames
        near = report.near & valid[:, None]
        if near.any():
            R_arr = R_arr.copy()
            fi, si = np.nonzero(near)
            R_arr[fi, plan.needed[si]] = orthonormalize(R_arr[fi, plan.needed[si]])
    theta = np.full((T, len(ex.channels)), np.nan)
    vi = np.flatnonzero(valid)
    every = len(vi) == T
    if len(vi):
        R_valid, t_valid = (R_arr, t_arr) if every else (R_arr[vi], t_arr[vi])
        twist, proj = branch_series(t_valid, _components(plan, R_valid), plan.bounds, spec.max_gap_s)
        theta_valid = _combine(plan, twist, proj)
        if plan.yaw_channel is not None:
            theta_valid[:, plan.yaw_channel] = _yaw_series(ex, t_valid, R_valid, root_arr, vi)
        if every:
            theta = theta_valid
        else:
            theta[vi] = theta_valid
    rule = plan.plausible
    theta, before = rule.blank(theta) if blank else (theta, rule.outside(theta))
    if time_ok.all():
        y, info = filter_series(spec, t_arr, theta)
    else:
        y = np.full_like(theta, np.nan)
        y[time_ok], info = filter_series(spec, t_arr[time_ok], theta[time_ok])
    y, after = rule.blank(y) if blank else (y, rule.outside(y))
    return AngleSeries(t_arr, y, valid, reasons, ex.channels, info, before | after)


def _increasing(t: Float) -> tuple[Bool, Float]:
    """Frames whose time is finite and after every earlier finite time, and per frame the
    latest earlier time (-inf for the first)."""
    finite = np.isfinite(t)
    prev_max = np.maximum.accumulate(np.where(finite, t, -np.inf))
    prev_max = np.concatenate(([-np.inf], prev_max[:-1]))
    out: Bool = finite & (t > prev_max)
    return out, prev_max


def _yaw_series(ex: AngleExtractor, t: Float, R: Float, root: Float | None,
                frames: NDArray[np.intp]) -> Float:
    """``AngleExtractor._yaw`` over the valid frames, vectorised."""
    plan = ex._plan
    if root is None:
        velocity = np.full((len(t), 3), np.nan)
    else:
        roots = root if len(frames) == len(root) else root[frames]
        velocity = travel_velocity_series(t, roots, ex.pelvis_spec, ex._up)
    forward = R[:, plan.root_segment] @ plan.forward_local
    yaw = relative_yaw_deg_array(forward, velocity, ex._up, ex.pelvis_spec.min_speed_m_s)
    return yaw_series(t, yaw, ex.filter_spec.max_gap_s, plan.yaw_sign, plan.yaw_offset, plan.yaw_range)
