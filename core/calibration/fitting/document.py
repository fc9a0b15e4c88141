"""The fitted table's JSON document (the ``calibrations/`` schema) and ``write_table``."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.calibration.fitting.motions import _out_name, _trial_label
from core.calibration.fitting.settings import FitSettings
from core.calibration.trials import Trial
from core.tables import (
    FORMAT_VERSION,
    TABLE_FORMAT,
    ChannelSpec,
    JointSpec,
    Side,
    Skeleton,
    Table,
)

Float = NDArray[np.float64]


def _rule_text(settings: FitSettings) -> str:
    if settings.lambda_rule == "min":
        return "inner-CV minimum"
    return f"largest within {100 * settings.lambda_tolerance:g} % of the inner-CV minimum"


def _r(x: float, nd: int = 6) -> float:
    return float(round(x, nd)) + 0.0  # + 0.0 turns -0.0 into 0.0


def _per_side(values: Mapping[Side, Any], sides: tuple[Side, ...]) -> Any:
    return values[None] if sides == (None,) else {str(s): values[s] for s in sides}


def _regime(ch: ChannelSpec, joint: JointSpec, heldout: Mapping[str, Mapping[str, float]] | None) -> Any:
    if heldout is None:
        return ch.regime
    rs = [heldout[n]["r"] for s in joint.sides if (n := _out_name(ch.name, s)) in heldout
          and "r" in heldout[n]]
    if not rs:
        return ch.regime
    r = float(np.mean(rs))
    return "strong" if r >= 0.8 else "moderate" if r >= 0.6 else "limited"


def _channel_doc(ch: ChannelSpec, joint: JointSpec, *, sign: Mapping[Side, int],
                 weights: tuple[float, float, float] | None, offset: float, component: int | None,
                 r: Mapping[Side, float] | None, heldout: Mapping[str, Mapping[str, float]] | None,
                 notes: str) -> dict[str, Any]:
    sides = joint.sides
    doc: dict[str, Any] = {"name": ch.name, "label": ch.label, "role": ch.role}
    if ch.source == "travel_yaw":
        doc["source"] = "travel_yaw"
    if component is not None:
        doc["component"] = component
    if weights is not None:
        doc["weights"] = [_r(w) for w in weights]
    doc["offset_deg"] = _r(offset)
    doc["sign"] = _per_side({s: int(sign[s]) for s in sides}, sides)
    doc["positive"] = ch.positive
    if ch.role == "clinical":
        doc["regime"] = _regime(ch, joint, heldout) or "limited"
    if r is not None:
        doc["in_sample_r"] = _per_side({s: _r(r[s], 4) for s in sides}, sides)
    if heldout is not None:
        held = {s: heldout[_out_name(ch.name, s)] for s in sides if _out_name(ch.name, s) in heldout}
        if len(held) == len(sides):
            keys = ("mae_deg", "cmae_deg", "r", "rmse_deg")
            cleaned = {s: {**{k: _r(float(v[k]), 4) for k in keys if k in v},
                           **({"r_unreliable": bool(v["r_unreliable"])} if "r_unreliable" in v else {})}
                       for s, v in held.items()}
            doc["heldout"] = _per_side(cleaned, sides)
    if notes:
        doc["notes"] = notes
    return doc


_COMPONENT_WORDS = ("twist", "swing·e2", "swing·e3")


def _raw_channel_doc(ch: ChannelSpec, joint: JointSpec, comp: int) -> dict[str, Any]:
    """An informational raw-component channel on component ``comp`` (renamed if it moved)."""
    if ch.component == comp:
        name, label, positive = ch.name, ch.label, ch.positive
    else:
        title = joint.name.capitalize()
        name = f"{joint.name}_c{comp}"
        label = f"{title} off-axis c{comp} ({_COMPONENT_WORDS[comp]})"
        positive = f"raw {_COMPONENT_WORDS[comp]} component, no clinical meaning"
    weights = [0.0, 0.0, 0.0]
    weights[comp] = 1.0
    return {"name": name, "label": label, "role": "informational", "component": comp,
            "weights": weights, "offset_deg": 0.0,
            "sign": _per_side(dict.fromkeys(joint.sides, 1), joint.sides),
            "positive": positive, "notes": "raw component the fitted channels of this joint do not use"}


def _joint_doc(joint: JointSpec, axes: tuple[Float, Float, Float],
               channels: list[dict[str, Any]]) -> dict[str, Any]:
    def seg(names: Mapping[Side, str | None]) -> Any:
        values = [names[s] for s in joint.sides]
        return values[0] if len(set(values)) == 1 else {str(s): names[s] for s in joint.sides}

    doc: dict[str, Any] = {"name": joint.name}
    if joint.sides != (None,):
        doc["sides"] = ["r", "l"]
    doc["parent"] = seg(joint.parent)
    doc["child"] = seg(joint.child)
    for key, e in zip(("e1", "e2", "e3"), axes, strict=True):
        doc[key] = [_r(float(v)) for v in e / np.linalg.norm(e)]
    doc["channels"] = channels
    return doc


def _document(tmpl: Table, skeleton: Skeleton, joints: list[dict[str, Any]], trials: Sequence[Trial],
              subjects: Sequence[str], shifts: Mapping[str, float], settings: FitSettings,
              skipped: list[dict[str, Any]], *, table_id: str, version: str, title: str,
              estimator: str, provenance: Mapping[str, Any] | None, status: str = "uncalibrated",
              acceptance: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The table document; ``status`` and ``acceptance`` (``provenance.acceptance``) come from
    ``acceptance.accept``, after the caller's ``provenance`` (which cannot override them)."""
    given = dict(provenance or {})
    values = np.array(list(shifts.values()))
    prov: dict[str, Any] = {
        "source": (f"fitted by jointangles core.calibration.fitting (three-phase calibration, "
                   f"Kardolus et al. "
                   f"section 2.3) with template {tmpl.id!r} {tmpl.version}"),
        "dataset": "unspecified",
        "date": "unspecified",  # the caller's (core reads no clock): provenance={"date": ...}
        "trials": [_trial_label(t) for t in trials],
        "subjects": list(subjects),
        "n_frames": int(sum(t.recording.n_frames for t in trials)),
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(settings).items()},
        "software": "jointangles core.calibration.fitting",
        "shifts_s": {"n": len(values), "mean": _r(float(values.mean()), 5),
                     "min": _r(float(values.min()), 5), "max": _r(float(values.max()), 5),
                     "max_abs": _r(float(np.abs(values).max()), 5)},
        "assumptions": [
            "twist-axis candidates: the world's anatomical axes at rest (from the skeleton's up "
            "axis, the rest pelvis's forward axis and the rest pose) and the parent frame's "
            f"principal axes, in the parent frame; tilts within {settings.max_tilt_deg:g} degrees",
            f"ridge penalty on the weights (components scaled by {settings.ridge_scale!r}), "
            "intercept free; one weight set and offset per bilateral pair, the side sign "
            "multiplied into the input",
            "bilateral joints share the first side's axes (the table format)",
        ],
    }
    if skipped:
        prov["skipped_channels"] = [{"channel": s["channel"], "reason": s["reason"]} for s in skipped]
    prov.update(given)
    if acceptance is not None:
        prov["acceptance"] = dict(acceptance)
    return {
        "format": TABLE_FORMAT,
        "format_version": FORMAT_VERSION,
        "id": table_id,
        "version": version,
        "title": title or f"{skeleton.body_model} table fitted to {prov['dataset']}",
        "body_model": skeleton.body_model,
        "estimator": estimator or (tmpl.estimator if tmpl.body_model == skeleton.body_model
                                   else "unspecified"),
        "status": status,
        "provenance": prov,
        "joints": joints,
    }


def write_table(path: str | Path, document: Mapping[str, Any]) -> None:
    """Write a table document as pretty JSON (short lists and objects on one line) + newline."""
    Path(path).write_text(_pretty(document, 0) + "\n", encoding="utf-8")


def _pretty(value: Any, level: int) -> str:
    flat = json.dumps(value, ensure_ascii=False)
    if len(flat) + 2 * level <= 100 or not isinstance(value, dict | list) or not value:
        return flat
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(value, dict):
        items = [f"{inner}{json.dumps(k, ensure_ascii=False)}: {_pretty(v, level + 1)}"
                 for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    return "[\n" + ",\n".join(f"{inner}{_pretty(v, level + 1)}" for v in value) + f"\n{pad}]"
