"""Held-out acceptance of a fitted table: which clinical channels keep clinical output, the
table's status and the ``provenance.acceptance`` record (the rule: ``core.calibration.thresholds``).

``accept`` judges every clinical channel of the fitted joint documents against the held-out
metrics per output channel (``knee_angle_r``: ``mae_deg``, ``r``, ``r_unreliable``). A
channel failing on any side becomes ``informational`` (its ``regime`` dropped, the reason
appended to its ``notes``). The status is ``validated`` only when the evaluation is stated
(``provenance.validation`` and ``provenance.metrics``), covers enough subjects
(``provenance.metrics.subjects``) and at least one channel passes; otherwise ``uncalibrated``
(fitted, not backed by a held-out evaluation: the status a fit without one gets).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from core.calibration.fitting.motions import _out_name
from core.calibration.thresholds import DEFAULT_THRESHOLDS, ValidationThresholds
from core.tables import Side

__all__ = ["Acceptance", "accept"]

Heldout = Mapping[str, Mapping[str, float | bool]]


@dataclass(frozen=True, slots=True)
class Acceptance:
    """The judged joint documents, the table's status and what ``provenance.acceptance`` records
    (None when there was nothing to judge: no held-out results at all)."""

    joints: list[dict[str, Any]]
    status: str
    record: dict[str, Any] | None


def _sides(joint: Mapping[str, Any]) -> tuple[Side, ...]:
    return ("r", "l") if joint.get("sides") else (None,)


def _demoted(channel: Mapping[str, Any], failures: Mapping[str, list[str]]) -> dict[str, Any]:
    why = "; ".join(f"{out} {', '.join(r)}" for out, r in failures.items() if r)
    doc = {k: v for k, v in channel.items() if k != "regime"}
    doc["role"] = "informational"
    note = f"demoted to informational by the held-out thresholds: {why}"
    doc["notes"] = f"{doc['notes']}; {note}" if doc.get("notes") else note
    return doc


def _evaluation_failures(provenance: Mapping[str, Any], thresholds: ValidationThresholds) -> list[str]:
    if "validation" not in provenance or "metrics" not in provenance:
        return ["no held-out evaluation stated (provenance.validation and provenance.metrics)"]
    metrics = provenance["metrics"]
    return thresholds.evaluation_failures(metrics.get("subjects") if isinstance(metrics, Mapping) else None)


def accept(joints: Sequence[Mapping[str, Any]], heldout: Heldout | None,
           provenance: Mapping[str, Any] | None,
           thresholds: ValidationThresholds = DEFAULT_THRESHOLDS) -> Acceptance:
    """Judge the clinical channels of ``joints`` (table joint documents; not modified)."""
    given = provenance or {}
    if heldout is None and "validation" not in given and "metrics" not in given:
        return Acceptance([dict(j) for j in joints], "uncalibrated", None)
    held: Heldout = heldout or {}
    verdicts: dict[str, dict[str, Any]] = {}
    kept: list[str] = []
    demoted: list[str] = []
    out_joints: list[dict[str, Any]] = []
    for joint in joints:
        channels = []
        for ch in joint["channels"]:
            if ch["role"] != "clinical":
                channels.append(ch)
                continue
            failures = {(out := _out_name(ch["name"], s)): thresholds.channel_failures(held.get(out))
                        for s in _sides(joint)}
            verdicts |= {out: {"channel": ch["name"], "pass": not r, "reasons": r}
                         for out, r in failures.items()}
            failed = any(failures.values())
            (demoted if failed else kept).append(ch["name"])
            channels.append(_demoted(ch, failures) if failed else ch)
        out_joints.append({**joint, "channels": channels})
    evaluation = _evaluation_failures(given, thresholds)
    why_not = evaluation or ([] if kept else ["no clinical channel passes the held-out thresholds"])
    status = "uncalibrated" if why_not else "validated"
    record: dict[str, Any] = {
        "rule": ("a clinical channel stays clinical when on every side its held-out MAE <= "
                 "max_mae_deg and r >= min_r, else it is demoted to informational; the table is "
                 "validated when the evaluation covers >= min_subjects subjects and at least one "
                 "channel passes (core/calibration/thresholds.py)"),
        "thresholds": thresholds.as_dict(),
        "evaluation": "; ".join(evaluation) or "adequate",
        "status": status,
        **({"reason": "; ".join(why_not)} if why_not else {}),
        "clinical": kept,
        "demoted": demoted,
        "channels": verdicts,
    }
    return Acceptance(out_joints, status, record)
