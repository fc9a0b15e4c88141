"""Client-side helpers for ``WS /ws/ingest`` shared by the ingest tests and the security suite: a
valid SOMA rotations hello and its frames (from the shipped squat recording), a landmark frame, and
reading a socket until a message type or its close.

Conventions: frames are msgpack maps with ``bin`` float32 arrays, as docs/protocol.md "Ingest" says;
``t`` is float64 seconds.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection

from core.io.recording import load_recording

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
REC = load_recording(SQUAT)
R32 = REC.R.astype("<f4")


def soma_hello(**kw: Any) -> dict[str, Any]:
    """A valid ``rotations`` hello for the squat recording's segments; ``kw`` replaces fields."""
    doc = {"type": "hello", "protocol": 1, "kind": "rotations", "skeleton": "soma", "table": "soma_gemx",
           "segments": list(REC.segments), "rest": np.asarray(REC.rest).tolist(), "up": None,
           "estimator": "sam3d-test"}
    return doc | kw


def rot_frame(k: int, R: Any = None, **kw: Any) -> bytes:
    """Frame ``k`` of the squat recording (``R`` replaces its rotations, ``kw`` its keys)."""
    doc = {"t": float(REC.t[k]), "R": (R32[k] if R is None else R).tobytes(), "root": None} | kw
    return msgpack.packb(doc, use_bin_type=True)  # type: ignore[no-any-return]


def landmark_frame(t: float, world: np.ndarray, **kw: Any) -> bytes:
    """A ``landmarks`` frame: ``world`` [33, 3] metres, visibility 0.9 everywhere."""
    doc = {"t": t, "world": np.asarray(world, dtype="<f4").tobytes(),
           "visibility": np.full(33, 0.9, dtype="<f4").tobytes()} | kw
    return msgpack.packb(doc, use_bin_type=True)  # type: ignore[no-any-return]


def next_text(ws: ClientConnection, kind: str, timeout: float = 10.0) -> dict[str, Any]:
    """The next JSON message of type ``kind`` (acks and angle frames in between are skipped)."""
    deadline = time.monotonic() + timeout
    while True:
        message = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(message, str) and json.loads(message)["type"] == kind:
            return json.loads(message)  # type: ignore[no-any-return]


def closed_with(ws: ClientConnection, timeout: float = 10.0) -> tuple[int | None, str]:
    """Read until the server closes: (close code, reason); code None for a close without a frame
    (what a browser reports as 1006)."""
    try:
        while True:
            ws.recv(timeout=timeout)
    except ConnectionClosed as exc:
        return (exc.rcvd.code, exc.rcvd.reason) if exc.rcvd else (None, "")
