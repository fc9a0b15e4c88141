"""Rotation recordings on disk: the ``.npz`` format every estimator path can write.

Keys (``numpy.savez``; loaded with ``allow_pickle=False``):

========== ============ ========================================================================
key        shape        meaning
========== ============ ========================================================================
R          [T, J, 3, 3] world rotation of each segment (seg2world, float32 or float64); NaN for a
                        segment or frame the estimator did not produce
t          [T]          capture time in seconds (float64), strictly increasing
segments   [J]          segment names (unicode strings), the stream's layout of ``R``
root       [T, 3]       optional: root / centre-of-mass position in metres, world frame
rest       [J, 3, 3]    optional: the body model's rest pose as world rotations
up         [3]          optional: the world up axis, when it differs from the skeleton's
body_model []           optional: body model name (e.g. ``SOMA``), to pick a table
table      []           optional: id of the calibration table the estimator is meant for
source     []           optional: free text on where the recording came from
keypoints  [T, K, 3]    optional: the estimator's 2D image keypoints (x, y pixels, confidence)
kp_names   [K]          required with ``keypoints``: their names
confidence [T, J]       optional: the estimator's per-segment confidence, 0..1
========== ============ ========================================================================

Errors raise ``RecordingError`` naming the file and key. ``load_recording(path, max_bytes=N)``
reads only the archive's directory and each member's ``.npy`` header before loading anything: a
recording whose members declare more than ``N`` bytes in all (uncompressed, ``shape x itemsize``),
a member whose header declares more than the member holds, or an unknown member is refused
(``RecordingTooLarge`` for the sizes) without decompressing it (a small zip can inflate to
gigabytes).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["Recording", "RecordingError", "RecordingTooLarge", "check_members", "load_recording",
           "save_recording"]

Float = NDArray[np.float64]
_KEYS = ("R", "t", "segments", "root", "rest", "up", "body_model", "table", "source",
         "keypoints", "kp_names", "confidence")


class RecordingError(ValueError):
    """A recording file is unreadable or does not follow the format; names file and key."""


class RecordingTooLarge(RecordingError):
    """A recording's members declare more bytes than the caller allows (nothing was decompressed)."""


@dataclass(frozen=True, slots=True)
class Recording:
    """A rotation recording in memory (see the module docstring for shapes and units)."""

    R: Float
    t: Float
    segments: tuple[str, ...]
    root: Float | None = None
    rest: Float | None = None
    up: Float | None = None
    body_model: str | None = None
    source: str = ""
    table: str | None = None
    keypoints: Float | None = None
    kp_names: tuple[str, ...] = ()
    confidence: Float | None = None

    def __post_init__(self) -> None:
        _validate(self, "recording")

    @property
    def n_frames(self) -> int:
        return len(self.t)


def _fail(doc: str, key: str, message: str) -> RecordingError:
    return RecordingError(f"{doc}: {key}: {message}")


def _validate(rec: Recording, doc: str) -> None:
    T = len(rec.t)
    J = len(rec.segments)
    if rec.t.ndim != 1:
        raise _fail(doc, "t", f"expected shape [T], got {list(rec.t.shape)}")
    if rec.R.shape != (T, J, 3, 3):
        raise _fail(doc, "R", f"expected shape [T, J, 3, 3] = [{T}, {J}, 3, 3] "
                    f"(T from t, J from segments), got {list(rec.R.shape)}")
    if len(set(rec.segments)) != J:
        dup = sorted({s for s in rec.segments if rec.segments.count(s) > 1})
        raise _fail(doc, "segments", f"duplicate names {dup}")
    if rec.root is not None and rec.root.shape != (T, 3):
        raise _fail(doc, "root", f"expected shape [{T}, 3], got {list(rec.root.shape)}")
    if rec.rest is not None and rec.rest.shape != (J, 3, 3):
        raise _fail(doc, "rest", f"expected shape [{J}, 3, 3], got {list(rec.rest.shape)}")
    if rec.up is not None and rec.up.shape != (3,):
        raise _fail(doc, "up", f"expected shape [3], got {list(rec.up.shape)}")
    K = len(rec.kp_names)
    if rec.keypoints is not None and rec.keypoints.shape != (T, K, 3):
        raise _fail(doc, "keypoints", f"expected shape [T, K, 3] = [{T}, {K}, 3] (K from kp_names), "
                    f"got {list(rec.keypoints.shape)}")
    if rec.keypoints is None and K:
        raise _fail(doc, "kp_names", "given without keypoints")
    if rec.confidence is not None and rec.confidence.shape != (T, J):
        raise _fail(doc, "confidence", f"expected shape [{T}, {J}], got {list(rec.confidence.shape)}")


def check_members(path: str | Path, max_bytes: int) -> None:
    """Refuse ``path`` unless its members are known keys whose ``.npy`` headers declare at most
    ``max_bytes`` in all, each no more than its member holds; reads the zip directory and the
    headers only (``RecordingTooLarge`` for sizes, ``RecordingError`` otherwise)."""
    p = Path(path)
    total = 0
    try:
        with zipfile.ZipFile(p) as z:
            infos = z.infolist()
            names = [i.filename.removesuffix(".npy") for i in infos]
            unknown = sorted({n for n, i in zip(names, infos, strict=True)
                              if n not in _KEYS or not i.filename.endswith(".npy")})
            if unknown:
                raise RecordingError(f"{p.name}: unknown key(s) {unknown}; known: {list(_KEYS)}")
            if len(set(names)) != len(names):
                raise RecordingError(f"{p.name}: a key appears more than once in the archive")
            for key, info in zip(names, infos, strict=True):
                total += info.file_size
                if total > max_bytes:
                    raise RecordingTooLarge(f"{p.name}: {key}: declares {info.file_size} bytes uncompressed "
                                            f"({total} so far); the limit is {max_bytes} bytes in all")
                with z.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(f)
                    elif version == (2, 0):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(f)
                    else:
                        raise _fail(p.name, key, f"expected .npy format 1.0 or 2.0, got {version}")
                declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if declared > info.file_size:
                    raise RecordingTooLarge(f"{p.name}: {key}: shape {list(shape)} of {dtype} declares "
                                            f"{declared} bytes, more than its member holds "
                                            f"({info.file_size} bytes; the limit is {max_bytes} in all)")
    except FileNotFoundError:
        raise RecordingError(f"{p}: no such file") from None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f"{p.name}: not a readable .npz recording ({exc})") from None


def load_recording(path: str | Path, *, max_bytes: int | None = None) -> Recording:
    """Read and validate a recording (``allow_pickle=False``: no code runs on load); with
    ``max_bytes``, ``check_members`` first (for files from elsewhere: uploads)."""
    p = Path(path)
    if max_bytes is not None:
        check_members(p, max_bytes)
    try:
        with np.load(p, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise RecordingError(f"{p}: no such file") from None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise RecordingError(f"{p.name}: not a readable .npz recording ({exc})") from None
    doc = p.name
    unknown = sorted(set(arrays) - set(_KEYS))
    if unknown:
        raise RecordingError(f"{doc}: unknown key(s) {unknown}; known: {list(_KEYS)}")
    for key in ("R", "t", "segments"):
        if key not in arrays:
            raise _fail(doc, key, "required key is missing")

    def floats(key: str) -> Float | None:
        if key not in arrays:
            return None
        a = arrays[key]
        if not np.issubdtype(a.dtype, np.number):
            raise _fail(doc, key, f"expected numbers, got dtype {a.dtype}")
        out: Float = a.astype(np.float64)
        return out

    def text(key: str) -> str | None:
        if key not in arrays:
            return None
        a = arrays[key]
        if a.dtype.kind != "U" or a.ndim != 0:
            raise _fail(doc, key, f"expected a string, got dtype {a.dtype} shape {list(a.shape)}")
        return str(a)

    def names(key: str) -> tuple[str, ...]:  # segments [J] / kp_names [K]
        if key not in arrays:
            return ()
        a = arrays[key]
        if a.dtype.kind != "U" or a.ndim != 1:
            n = "J" if key == "segments" else "K"
            raise _fail(doc, key, f"expected [{n}] strings, got dtype {a.dtype} shape {list(a.shape)}")
        return tuple(str(s) for s in a)

    rec_R, rec_t = floats("R"), floats("t")
    assert rec_R is not None and rec_t is not None
    try:
        return Recording(R=rec_R, t=rec_t, segments=names("segments"),
                         root=floats("root"), rest=floats("rest"), up=floats("up"),
                         body_model=text("body_model"), source=text("source") or "",
                         table=text("table"), keypoints=floats("keypoints"),
                         kp_names=names("kp_names"), confidence=floats("confidence"))
    except RecordingError as exc:
        raise RecordingError(str(exc).replace("recording:", f"{doc}:", 1)) from None


def save_recording(path: str | Path, rec: Recording, *, float32: bool = False) -> None:
    """Write ``rec`` as a compressed ``.npz``; ``float32`` halves the size of ``R``."""
    arrays: dict[str, np.ndarray] = {
        "R": rec.R.astype(np.float32 if float32 else np.float64),
        "t": rec.t.astype(np.float64),
        "segments": np.array(rec.segments, dtype=np.str_),
    }
    for key in ("root", "rest", "up", "confidence"):
        value = getattr(rec, key)
        if value is not None:
            arrays[key] = np.asarray(value, dtype=np.float64)
    if rec.keypoints is not None:
        arrays["keypoints"] = rec.keypoints.astype(np.float32 if float32 else np.float64)
        arrays["kp_names"] = np.array(rec.kp_names, dtype=np.str_)
    for key in ("body_model", "table", "source"):
        value = getattr(rec, key)
        if value:
            arrays[key] = np.array(value, dtype=np.str_)
    np.savez_compressed(Path(path), **arrays)  # type: ignore[arg-type]
