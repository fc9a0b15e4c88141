"""A session's summary, recomputed from its raw angle series: statistics per channel,
repetitions, gait metrics and data quality, as one frozen ``Summary`` with ``to_dict()``.

Call ``summarise(t, angles, channels, valid=..., ...)`` once on a whole stored session; it is
pure (no clock, no files) and deterministic. Steps:

1. Frames with a non-finite time or one not after every earlier frame are set aside (counted
   as ``out_of_order_frames``); frames with ``valid=False`` count as missing (NaN). Values
   outside their channel's joint limits are blanked (NaN) and counted, as the extractor does
   (``core.extractor.blank_implausible``, ``docs/conventions.md`` "Plausibility"): a session
   stored before the rule, or a raw series stored with the values kept, gets the same rule.
2. ``zero_phase_filter``: Butterworth low-pass (order 2, ``cutoff_hz`` 6 Hz by default, clamped
   to 0.4 of the rate) run forward and backward (``scipy.signal.sosfiltfilt``), so there is no
   lag, unlike the causal live filter. The two passes square the gain: the response is that of
   a 4th-order filter, -6 dB (not -3 dB) at the cut-off. The rate is ``1 / median`` frame
   interval. Per channel, finite samples form *runs*; holes up to ``max_gap_s`` (0.25 s, as
   live) are bridged by linear interpolation, longer ones split runs. Each run is resampled to
   a uniform grid at the measured rate (linear interpolation, which also evens out timing
   jitter), filtered, and read back at its own frames; a run too short for the filter's
   padding (``sosfiltfilt``'s default ``padlen``, 9 samples at order 2) is kept unfiltered and
   counted. Missing samples stay NaN in the output; a filtered value outside its joint limits
   (the filter's overshoot next to a limit) is blanked and counted too, so every figure below
   (statistics, ROM, repetitions, gait) uses only plausible samples.
3. Statistics of each filtered channel: min, max, mean, SD (ddof 1), ROM = max - min, p5, p95
   (linear interpolation), the number of finite samples; roles and clinical flags are carried
   over so informational channels stay marked as such.
4. The activity: a label containing ``walk`` or ``gait`` asks for gait metrics
   (``core.analysis.gait``); ``squat`` or ``lunge`` for repetitions counted on flexion; ``sit`` and
   ``stand``, ``sts`` or ``chair`` for repetitions in ``auto`` direction (from sitting or
   standing). No label, or another one: gait metrics if both knees swing in alternation
   (``core.analysis.gait.looks_like_walking``), else repetitions (``auto`` direction) if at least
   ``AUTO_MIN_REPS`` are found, else neither. Repetitions use ``core.analysis.repetitions`` on its
   default signal (knee flexion, else hip flexion) of the filtered series.
5. Data quality: frames, valid frames and fraction, dropped frames (as reported by capture),
   time gaps (intervals over 1.5 median intervals) and the frames they miss, the measured rate,
   latency p50 / p99 when latencies are given, and per channel the samples blanked as
   implausible (``implausible_samples``, every channel, 0 included; ``implausible_total``).

Undefined numbers are NaN in the dataclasses and None in ``to_dict()``.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from core.analysis.gait import GaitSpec, GaitSummary, analyse_gait, looks_like_walking, side_of
from core.analysis.repetitions import (
    RepetitionSpec,
    RepEvent,
    count_repetitions,
    flexion_channels,
    flexion_signal,
)
from core.extractor import blank_implausible
from core.limits import JointLimits
from core.tables import Channel

__all__ = [
    "AUTO_MIN_REPS",
    "ChannelStats",
    "DataQuality",
    "FilterReport",
    "RepetitionSummary",
    "Summary",
    "ZeroPhase",
    "activity_plan",
    "summarise",
    "zero_phase_filter",
]

Float = NDArray[np.float64]
Analysis = Literal["walking", "repetitions"]

#: Without an activity label, repetitions are reported from this many on.
AUTO_MIN_REPS = 3
#: Root positions are low-passed at this cut-off (Hz) before the walking speed.
ROOT_CUTOFF_HZ = 0.5
#: An interval longer than this many median intervals is a time gap.
GAP_FACTOR = 1.5


# -- zero-phase filtering ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class ZeroPhase:
    """``zero_phase_filter``'s output ``y [T, K]`` (degrees, NaN where the input is) and what
    it did; run counts are summed over channels."""

    y: Float
    rate_hz: float
    cutoff_hz: float
    effective_cutoff_hz: float
    clamped: bool
    order: int
    filtered_runs: int
    unfiltered_runs: int
    unfiltered_samples: int


def _padlen(sos: Float) -> int:
    """``sosfiltfilt``'s default padding length for ``sos``."""
    zeros = min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * (2 * len(sos) + 1 - zeros)


def zero_phase_filter(
    t: ArrayLike,
    x: ArrayLike,
    *,
    cutoff_hz: float = 6.0,
    order: int = 2,
    max_gap_s: float = 0.25,
    max_cutoff_fraction: float = 0.4,
) -> ZeroPhase:
    """Zero-phase Butterworth low-pass of ``x [T, K]`` sampled at ``t [T]`` (strictly increasing
    seconds), per run of finite samples; see the module docstring (step 2)."""
    t_arr = np.asarray(t, dtype=np.float64)
    x_arr = np.asarray(x, dtype=np.float64)
    if x_arr.ndim != 2 or t_arr.shape != (x_arr.shape[0],):
        raise ValueError(f"zero_phase_filter: expected t [T] and x [T, K], got {list(t_arr.shape)} and "
                         f"{list(x_arr.shape)}")
    if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
        raise ValueError(f"zero_phase_filter cutoff_hz: expected a positive number, got {cutoff_hz!r}")
    if len(t_arr) > 1 and not (np.isfinite(t_arr).all() and (np.diff(t_arr) > 0).all()):
        raise ValueError("zero_phase_filter: t must be finite and strictly increasing")
    period = float(np.median(np.diff(t_arr))) if len(t_arr) > 1 else math.nan
    rate = 1.0 / period
    y = np.full_like(x_arr, np.nan)
    effective, clamped = cutoff_hz, False
    sos: Float | None = None
    padlen = 0
    if math.isfinite(rate):
        effective = min(cutoff_hz, max_cutoff_fraction * rate)
        clamped = cutoff_hz > max_cutoff_fraction * rate
        sos = signal.butter(order, effective, btype="low", output="sos", fs=rate)
        padlen = _padlen(sos)
    done = short = short_samples = 0
    for k in range(x_arr.shape[1]):
        idx = np.flatnonzero(np.isfinite(x_arr[:, k]))
        if len(idx) == 0:
            continue
        breaks = np.flatnonzero(np.diff(t_arr[idx]) > max_gap_s) + 1
        for run in np.split(idx, breaks):
            tr, xr = t_arr[run], x_arr[run, k]
            n = round((tr[-1] - tr[0]) / period) + 1 if sos is not None else 0
            if sos is None or n <= padlen:
                y[run, k] = xr
                short += 1
                short_samples += len(run)
                continue
            grid = np.linspace(tr[0], tr[-1], n)
            y[run, k] = np.interp(tr, grid, signal.sosfiltfilt(sos, np.interp(grid, tr, xr)))
            done += 1
    return ZeroPhase(y, rate, cutoff_hz, effective, clamped, order, done, short, short_samples)


# -- the summary ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChannelStats:
    """One channel of the filtered series (degrees); ``n_valid`` finite samples."""

    name: str
    label: str
    role: str | None
    clinical: bool
    n_valid: int
    min_deg: float
    max_deg: float
    mean_deg: float
    sd_deg: float
    rom_deg: float
    p5_deg: float
    p95_deg: float


@dataclass(frozen=True, slots=True)
class RepetitionSummary:
    """Repetitions found on ``channels`` (their mean) in ``direction``; ROM in degrees."""

    count: int
    direction: str | None
    channels: tuple[str, ...]
    rom_mean_deg: float
    rom_sd_deg: float
    duration_mean_s: float
    events: tuple[RepEvent, ...]


@dataclass(frozen=True, slots=True)
class DataQuality:
    """Frame counts, the measured rate (Hz), time gaps and latency (ms)."""

    frames: int
    valid_frames: int
    valid_fraction: float
    dropped_frames: int
    out_of_order_frames: int
    duration_s: float
    rate_hz: float
    time_gaps: int
    missing_frames: int
    latency_p50_ms: float
    latency_p99_ms: float
    latency_samples: int
    implausible_samples: Mapping[str, int] = dataclasses.field(default_factory=dict)
    implausible_total: int = 0


@dataclass(frozen=True, slots=True)
class FilterReport:
    """The summary's zero-phase filter: nominal order (effective order twice that)."""

    kind: str
    zero_phase: bool
    order: int
    effective_order: int
    cutoff_hz: float
    effective_cutoff_hz: float
    clamped: bool
    rate_hz: float
    max_gap_s: float
    filtered_runs: int
    unfiltered_runs: int
    unfiltered_samples: int


@dataclass(frozen=True, slots=True)
class Summary:
    """A session's summary; ``analysed`` says whether gait or repetitions were reported."""

    activity: str | None
    analysed: Analysis | None
    quality: DataQuality
    filter: FilterReport
    channels: tuple[ChannelStats, ...]
    repetitions: RepetitionSummary | None
    gait: GaitSummary | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready plain types: dicts, lists, str, int, float, bool, None (for NaN)."""
        out = _plain(self)
        assert isinstance(out, dict)
        return out


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return _plain(obj.value)
    if isinstance(obj, np.generic):
        return _plain(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, bool | int | str) or obj is None:
        return obj
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, Sequence | np.ndarray):
        return [_plain(v) for v in obj]
    raise TypeError(f"to_dict: cannot convert {type(obj).__name__}")


def activity_plan(activity: str | None) -> tuple[Analysis | None, Literal["flexion", "auto"]]:
    """``(analysis, repetition direction)`` for an activity label; analysis None = decide from
    the data. See the module docstring (step 4)."""
    if activity is None:
        return None, "auto"
    words = re.sub(r"[^a-z0-9]+", "_", activity.lower())
    if "walk" in words or "gait" in words:
        return "walking", "auto"
    if "squat" in words or "lunge" in words:
        return "repetitions", "flexion"
    if ("sit" in words and "stand" in words) or "sts" in words.split("_") or "chair" in words:
        return "repetitions", "auto"
    return None, "auto"


@dataclass(frozen=True, slots=True)
class _Described:
    name: str
    label: str
    role: str | None
    clinical: bool
    side: str | None


def _describe(ch: Channel | str | Mapping[str, Any]) -> _Described:
    if isinstance(ch, Channel):
        return _Described(ch.name, ch.label, ch.role, ch.clinical, ch.side)
    if isinstance(ch, str):
        return _Described(ch, ch, None, False, side_of(ch))
    name = str(ch["name"])
    role = ch.get("role")
    side = ch.get("side", side_of(name))
    return _Described(name, str(ch.get("label", name)), None if role is None else str(role),
                      bool(ch.get("clinical", False)), None if side is None else str(side))


def _stats(d: _Described, v: Float) -> ChannelStats:
    v = v[np.isfinite(v)]
    if len(v) == 0:
        nan = math.nan
        return ChannelStats(d.name, d.label, d.role, d.clinical, 0, nan, nan, nan, nan, nan, nan, nan)
    lo, hi = float(v.min()), float(v.max())
    p5, p95 = (float(p) for p in np.percentile(v, [5.0, 95.0]))
    sd = float(v.std(ddof=1)) if len(v) > 1 else math.nan
    return ChannelStats(d.name, d.label, d.role, d.clinical, len(v), lo, hi, float(v.mean()), sd,
                        hi - lo, p5, p95)


def _quality(t: Float, frames: int, valid_frames: int, dropped: int, out_of_order: int,
             latency_ms: ArrayLike | None, implausible: Mapping[str, int]) -> DataQuality:
    dt = np.diff(t)
    period = float(np.median(dt)) if len(dt) else math.nan
    gaps = dt[dt > GAP_FACTOR * period] if len(dt) else dt
    lat = np.zeros(0) if latency_ms is None else np.asarray(latency_ms, dtype=np.float64).ravel()
    lat = lat[np.isfinite(lat)]
    p50, p99 = (float(p) for p in np.percentile(lat, [50.0, 99.0])) if len(lat) else (math.nan, math.nan)
    return DataQuality(
        frames=frames,
        valid_frames=valid_frames,
        valid_fraction=valid_frames / frames if frames else math.nan,
        dropped_frames=int(dropped),
        out_of_order_frames=out_of_order,
        duration_s=float(t[-1] - t[0]) if len(t) else math.nan,
        rate_hz=1.0 / period,
        time_gaps=len(gaps),
        missing_frames=int(np.rint(gaps / period).sum() - len(gaps)) if len(gaps) else 0,
        latency_p50_ms=p50,
        latency_p99_ms=p99,
        latency_samples=len(lat),
        implausible_samples=dict(implausible),
        implausible_total=sum(implausible.values()),
    )


def _repetitions(t: Float, y: Float, names: Sequence[str], spec: RepetitionSpec) -> RepetitionSummary:
    idx = flexion_channels(names)
    events = tuple(count_repetitions(t, flexion_signal(y, idx), spec)) if idx else ()
    roms = np.array([e.rom_deg for e in events])
    direction = spec.direction
    if direction == "auto" and events:
        direction = "flexion" if events[0].peak_deg > events[0].start_deg else "extension"
    return RepetitionSummary(
        count=len(events),
        direction=None if direction == "auto" else direction,
        channels=tuple(names[i] for i in idx),
        rom_mean_deg=float(roms.mean()) if len(roms) else math.nan,
        rom_sd_deg=float(roms.std(ddof=1)) if len(roms) > 1 else math.nan,
        duration_mean_s=float(np.mean([e.duration_s for e in events])) if events else math.nan,
        events=events,
    )


def summarise(
    t: ArrayLike,
    angles: ArrayLike,
    channels: Sequence[Channel | str | Mapping[str, Any]],
    *,
    valid: ArrayLike | None = None,
    root: ArrayLike | None = None,
    activity: str | None = None,
    latency_ms: ArrayLike | None = None,
    dropped_frames: int = 0,
    cutoff_hz: float = 6.0,
    max_gap_s: float = 0.25,
    up: ArrayLike = (0.0, 1.0, 0.0),
    repetitions: RepetitionSpec | None = None,
    gait: GaitSpec | None = None,
    limits: JointLimits | None = None,
) -> Summary:
    """Summary of a session's raw series: ``t [T]`` (s), ``angles [T, K]`` (degrees, NaN =
    undefined) in the order of ``channels`` (``core.tables.Channel``, names, or mappings with
    ``name`` and optionally ``label``, ``role``, ``clinical``, ``side``).

    ``valid [T]``: the extractor's frame validity (default: all valid); ``root [T, 3]``: root
    positions in metres, only when the estimator's root is metric (None otherwise), ``up`` its
    vertical axis (either sign); ``latency_ms [N]``: per-frame latencies; ``dropped_frames``:
    frames capture dropped before extraction. ``repetitions`` overrides the counter settings
    (its direction included); ``gait`` the gait settings; ``limits`` the joint limits of the
    plausibility rule (default the shipped ones). Raises ``ValueError`` only for arrays of the
    wrong shape.
    """
    t_all = np.asarray(t, dtype=np.float64)
    x_all = np.asarray(angles, dtype=np.float64)
    described = [_describe(c) for c in channels]
    T = len(t_all)
    if t_all.ndim != 1 or x_all.shape != (T, len(described)):
        raise ValueError(f"summarise: expected t [T] and angles [T, {len(described)}] (one column per "
                         f"channel), got {list(t_all.shape)} and {list(x_all.shape)}")
    valid_all = np.ones(T, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if valid_all.shape != (T,):
        raise ValueError(f"summarise: valid: expected shape [{T}], got {list(valid_all.shape)}")
    root_all = None if root is None else np.asarray(root, dtype=np.float64)
    if root_all is not None and root_all.shape != (T, 3):
        raise ValueError(f"summarise: root: expected shape [{T}, 3], got {list(root_all.shape)}")
    prev_max = np.maximum.accumulate(np.concatenate(([-np.inf], t_all[:-1]))) if T else t_all
    keep = np.isfinite(t_all) & (t_all > prev_max)
    t_k = t_all[keep]
    names = [d.name for d in described]
    x_k, before = blank_implausible(np.where(valid_all[keep, None], x_all[keep], np.nan), names, limits)
    zp = zero_phase_filter(t_k, x_k, cutoff_hz=cutoff_hz, max_gap_s=max_gap_s)
    y, after = blank_implausible(zp.y, names, limits)
    zp = dataclasses.replace(zp, y=y)
    counts = (before | after).sum(axis=0).tolist()
    implausible = {n: int(c) for n, c in zip(names, counts, strict=True)}
    plan, direction = activity_plan(activity)
    rep_spec = repetitions or RepetitionSpec(direction=direction)
    gait_spec = gait or GaitSpec()
    rep_summary: RepetitionSummary | None = None
    gait_summary: GaitSummary | None = None
    if plan in ("walking", None):
        root_lp = None
        if root_all is not None:
            root_lp = zero_phase_filter(t_k, root_all[keep], cutoff_hz=ROOT_CUTOFF_HZ, max_gap_s=max_gap_s).y
        found = analyse_gait(t_k, zp.y, names, sides=[d.side for d in described], root=root_lp, up=up,
                             spec=gait_spec)
        if plan == "walking" or looks_like_walking(found, gait_spec):
            plan, gait_summary = "walking", found
    if plan in ("repetitions", None):
        found_reps = _repetitions(t_k, zp.y, names, rep_spec)
        if plan == "repetitions" or found_reps.count >= AUTO_MIN_REPS:
            plan, rep_summary = "repetitions", found_reps
    return Summary(
        activity=activity,
        analysed=plan,
        quality=_quality(t_k, T, int((valid_all & keep).sum()), dropped_frames, int(T - keep.sum()),
                         latency_ms, implausible),
        filter=FilterReport("butterworth", True, zp.order, 2 * zp.order, cutoff_hz, zp.effective_cutoff_hz,
                            zp.clamped, zp.rate_hz, max_gap_s, zp.filtered_runs, zp.unfiltered_runs,
                            zp.unfiltered_samples),
        channels=tuple(_stats(d, zp.y[:, k]) for k, d in enumerate(described)),
        repetitions=rep_summary,
        gait=gait_summary,
    )
