"""Angle series as OpenSim motion files (``.mot``/``.sto``) and CSV.

``.mot`` layout (OpenSim Storage, version 1; tab separated)::

    Coordinates
    version=1
    nRows=<T>
    nColumns=<K + 1, the time column counted>
    inDegrees=yes
    endheader
    time<TAB>pelvis_tilt<TAB>...
    0.000000<TAB>-6.094000<TAB>...

Undefined values (NaN: a frame without a usable pose, or a value blanked because it left its
joint limits, ``docs/conventions.md`` "Plausibility") are written ``NaN``: OpenSim 4's
``TimeSeriesTable`` reads them as NaN; the older ``Storage`` reader used by some GUI tools stops
at the first row holding one. CSV has a ``time,<names>`` header and leaves undefined cells
empty. The writers never blank anything themselves: they write what they are given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["MotionFileError", "MotionTable", "read_mot", "write_angles", "write_csv", "write_mot"]

Float = NDArray[np.float64]


class MotionFileError(ValueError):
    """A motion file could not be parsed; the message names the file and the line."""


@dataclass(frozen=True, slots=True)
class MotionTable:
    """A parsed motion file: ``time [T]``, ``data [T, K]`` in degrees, column ``labels``."""

    time: Float
    labels: tuple[str, ...]
    data: Float
    header: dict[str, str] = field(default_factory=dict)

    def column(self, name: str) -> Float:
        if name not in self.labels:
            raise KeyError(f"no column {name!r}; columns: {list(self.labels)}")
        out: Float = self.data[:, self.labels.index(name)]
        return out


def _check(t: Float, angles: Float, names: Sequence[str]) -> None:
    if angles.shape != (len(t), len(names)):
        raise ValueError(f"angles: expected shape [{len(t)}, {len(names)}] (T from t, K from "
                         f"names), got {list(angles.shape)}")


def write_mot(path: str | Path, t: Float, angles: Float, names: Sequence[str],
              *, title: str = "Coordinates") -> None:
    """Write an OpenSim motion file with angles in degrees."""
    _check(t, angles, names)
    lines = [title, "version=1", f"nRows={len(t)}", f"nColumns={len(names) + 1}",
             "inDegrees=yes", "endheader", "\t".join(["time", *names])]
    for ti, row in zip(t.tolist(), angles.tolist(), strict=True):
        lines.append("\t".join([f"{ti:.6f}", *("NaN" if math.isnan(v) else f"{v:.6f}" for v in row)]))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_angles(path: str | Path, t: Float, angles: Float, names: Sequence[str]) -> None:
    """``.mot``/``.sto`` (OpenSim) or ``.csv``, chosen by the file name's suffix."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        write_csv(path, t, angles, names)
    elif suffix in (".mot", ".sto"):
        write_mot(path, t, angles, names)
    else:
        raise ValueError(f"--out: expected a .mot or .csv file name, got {Path(path).name!r}")


def write_csv(path: str | Path, t: Float, angles: Float, names: Sequence[str]) -> None:
    """Write ``time,<names>`` CSV in degrees; undefined cells are empty."""
    _check(t, angles, names)
    lines = [",".join(["time", *names])]
    for ti, row in zip(t.tolist(), angles.tolist(), strict=True):
        lines.append(",".join([f"{ti:.6f}", *("" if math.isnan(v) else f"{v:.6f}" for v in row)]))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def read_mot(path: str | Path) -> MotionTable:
    """Read an OpenSim ``.mot``/``.sto`` file; angles in radians (``inDegrees=no``) are
    converted to degrees. Raises ``MotionFileError`` naming the line that is wrong."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MotionFileError(f"{p}: no such file") from None
    lines = text.splitlines()
    header: dict[str, str] = {}
    try:
        end = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader")
    except StopIteration:
        raise MotionFileError(f"{p.name}: no 'endheader' line") from None
    for line in lines[:end]:
        key, sep, value = line.partition("=")
        if sep:
            header[key.strip()] = value.strip()
    if end + 1 >= len(lines):
        raise MotionFileError(f"{p.name}: no column labels after endheader")
    labels = lines[end + 1].split("\t") if "\t" in lines[end + 1] else lines[end + 1].split()
    if not labels or labels[0].strip().lower() != "time":
        raise MotionFileError(f"{p.name}: line {end + 2}: expected the first column 'time', "
                              f"got {labels[:1]}")
    rows = []
    for n, line in enumerate(lines[end + 2 :], start=end + 3):
        if not line.strip():
            continue
        cells = line.split("\t") if "\t" in line else line.split()
        if len(cells) != len(labels):
            raise MotionFileError(f"{p.name}: line {n}: expected {len(labels)} values, "
                                  f"got {len(cells)}")
        try:
            rows.append([float(c) for c in cells])
        except ValueError as exc:
            raise MotionFileError(f"{p.name}: line {n}: {exc}") from None
    arr = np.array(rows, dtype=np.float64).reshape(-1, len(labels))
    data = arr[:, 1:]
    if header.get("inDegrees", "yes").strip().lower() == "no":
        data = np.degrees(data)
    return MotionTable(arr[:, 0], tuple(s.strip() for s in labels[1:]), data, header)
