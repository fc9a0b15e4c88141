"""WS /ws/ingest (rotations, landmarks) and WS /ws/camera over a real uvicorn on loopback.

Every bad hello is refused with an error and 1008; every bad frame gets an error with its seq and
the stream goes on; an oversize message closes with 1009; a second camera stream at capacity is
refused with 1013 while the first keeps being served.
"""

from __future__ import annotations

import itertools
import json
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest
from fastapi import FastAPI
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from core.extractor import extract_batch
from core.rig.landmark_rig import SEGMENTS
from core.tables import load_table
from service.capture.worker import WorkerConfig
from service.server.access import Role
from service.server.app import create_app
from service.server.ingest import hello as hello_module
from service.server.ingest.hello import HelloError, parse_hello
from service.server.ingest.link import IngestConfig, IngestHub
from service.server.protocol import decode_frame
from service.server.settings import Settings
from service.store import InviteScope, SqliteStore
from tests.service.ingest_clients import (
    R32,
    REC,
    SQUAT,
    closed_with,
    landmark_frame,
    next_text,
    rot_frame,
    soma_hello,
)
from tests.service.serving import running
from tests.service.stick_figures import stick_figure

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "service" / "assets" / "demo_walk.mp4"
_count = itertools.count()


class FixedKeys:
    """Test double for the store's key verifier: a fixed key -> role map."""

    def verify_key(self, key: str) -> Role | None:
        return {"clin-key": "clinician", "dev-key": "device"}.get(key)  # type: ignore[return-value]


def make_app(data_dir: Path, **kw: Any) -> tuple[FastAPI, SqliteStore]:
    settings = Settings(instance=f"ing{os.getpid()}-{next(_count)}", max_camera_streams=1, **kw)
    source = WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", replay_speed=1.0, loop=False)
    store = SqliteStore(data_dir)
    app = create_app(settings=settings, store=store, source=source, keys=FixedKeys())
    app.state.ingest.config = IngestConfig(ack_interval_s=0.2)  # acks often, for the tests
    return app, store


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, FastAPI]]:
    app, store = make_app(tmp_path_factory.mktemp("data"), no_auth=True)
    with running(app) as addr:
        yield addr, app
    store.close()


@contextmanager
def open_ingest(addr: str, hello: dict[str, Any], path: str = "/ws/ingest",
                ) -> Iterator[tuple[ClientConnection, dict[str, Any]]]:
    with connect(f"ws://{addr}{path}") as ws:
        ws.send(json.dumps(hello))
        # a camera's ready waits for its worker process and MediaPipe (~2.5 s idle, far more on
        # a loaded 2-core machine)
        yield ws, json.loads(ws.recv(timeout=120))


def next_frame(ws: ClientConnection, timeout: float = 30.0) -> dict[str, Any]:
    """The next binary angle frame (text messages in between are skipped)."""
    while True:
        message = ws.recv(timeout=timeout)
        if isinstance(message, bytes):
            return decode_frame(message)


def wait_for(condition: Any, timeout: float = 30.0) -> bool:
    """Whether ``condition()`` came true within ``timeout`` s (a loaded machine's server may take
    seconds to wind a closed connection down: the wait ends as soon as it is true)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_rotations_ingest_is_the_offline_extraction(server: tuple[str, FastAPI]) -> None:
    addr, app = server
    with open_ingest(addr, soma_hello(stream="squat")) as (ws, ready):
        _rotations_match_offline(addr, app, ws, ready)
    assert wait_for(lambda: "squat" not in app.state.runtime.streams)


def _rotations_match_offline(addr: str, app: FastAPI, ws: ClientConnection, ready: dict[str, Any]) -> None:
    table = load_table("soma_gemx")
    assert ready["type"] == "ready" and ready["stream"] == "squat" and ready["kind"] == "rotations"
    assert [c["name"] for c in ready["channels"]] == [c.name for c in table.channels]
    with connect(f"ws://{addr}/ws/streams/squat") as viewer:
        assert wait_for(lambda: app.state.runtime.streams["squat"].broadcaster.subscribers)
        frames = []
        for k in range(REC.n_frames):
            ws.send(rot_frame(k))
            frames.append(next_frame(viewer))
        offline = extract_batch(table, R32.astype(np.float64), REC.t, segments=REC.segments, rest=REC.rest)
        assert [f["seq"] for f in frames] == list(range(REC.n_frames))
        assert all(f["valid"] for f in frames)
        np.testing.assert_allclose([f["t"] for f in frames], REC.t)
        np.testing.assert_allclose(np.stack([f["angles"] for f in frames]), offline.angles, atol=1e-3,
                                   equal_nan=True)
        # the ingest socket gets acks (the latest counters), not angle frames
        final = {"type": "ack", "frames": REC.n_frames, "rejected": 0, "repaired": 0, "skipped": 0}
        assert wait_for(lambda: next_text(ws, "ack") == final)
        ws.close()
        assert next_text(viewer, "end")["stream"] == "squat"  # viewers are told,
        assert closed_with(viewer)[0] == 1001  # then closed: the stream has gone away


BAD_FRAMES: list[tuple[str, Any, str]] = [
    ("malformed msgpack", b"\xc1\x00\x01", "not msgpack"),
    ("truncated msgpack", rot_frame(0)[:-7], "not msgpack"),
    ("not a map", msgpack.packb([1.0, 2.0]), "expected a msgpack map"),
    ("missing R", msgpack.packb({"t": 99.0}), "missing key(s) ['R']"),
    ("text frame", "{\"t\": 1}", "expected a binary msgpack message"),
    ("wrong R length", lambda k: rot_frame(k, R=R32[k][:-1]), "expected 432 bytes"),
    ("R as a list", lambda k: msgpack.packb({"t": float(REC.t[k]), "R": R32[k].ravel().tolist()}),
     "expected bin"),
    ("NaN in R", lambda k: rot_frame(k, R=np.where(np.arange(108).reshape(12, 3, 3) == 40, np.nan,
                                                    R32[k]).astype("<f4")), "non-finite"),
    ("a reflection", lambda k: rot_frame(k, R=_with_row(k, 3, np.diag([1.0, 1.0, -1.0]))),
     "segment 'RightLeg' (row 3): not a rotation (det"),
    ("not a rotation", lambda k: rot_frame(k, R=_with_row(k, 0, 1.3 * np.eye(3))), "not orthonormal"),
    ("t NaN", lambda k: rot_frame(k, t=float("nan")), "finite"),
    ("t as text", lambda k: rot_frame(k, t="now"), "expected seconds"),
    ("t not increasing", lambda k: rot_frame(k - 1), "is not after the previous frame"),
    ("bad root", lambda k: rot_frame(k, root=[0.0, 1.0]), "root"),
]


def _with_row(k: int, row: int, M: np.ndarray) -> np.ndarray:
    R = R32[k].copy()
    R[row] = M
    return R


def test_bad_frames_are_rejected_and_the_stream_goes_on(server: tuple[str, FastAPI]) -> None:
    addr, app = server
    with open_ingest(addr, soma_hello()) as (ws, ready):
        _bad_frames(addr, app, ws, ready)


def _bad_frames(addr: str, app: FastAPI, ws: ClientConnection, ready: dict[str, Any]) -> None:
    sid = ready["stream"]
    assert sid.startswith("ingest-")
    with connect(f"ws://{addr}/ws/streams/{sid}") as viewer:
        assert wait_for(lambda: app.state.runtime.streams[sid].broadcaster.subscribers)
        ws.send(rot_frame(0))
        assert next_frame(viewer)["seq"] == 0
        seq, k = 1, 1
        for what, bad, reason in BAD_FRAMES:
            ws.send(bad(k) if callable(bad) else bad)
            error = next_text(ws, "error")
            assert error["seq"] == seq and reason in error["reason"], (what, error)
            ws.send(rot_frame(k))  # the next good frame goes through
            frame = next_frame(viewer)
            assert frame["valid"] and frame["t"] == pytest.approx(REC.t[k]), what
            seq, k = seq + 2, k + 1
        # a near-rotation is repaired, not refused; a frame without a pose goes on as invalid
        noise = 2e-3 * np.random.default_rng(1).standard_normal((12, 3, 3))
        ws.send(rot_frame(k, R=(R32[k] + noise).astype("<f4")))
        assert next_frame(viewer)["valid"]
        ws.send(msgpack.packb({"t": float(REC.t[k + 1]), "R": None, "reason": "no person"}))
        frame = next_frame(viewer)
        assert not frame["valid"] and "missing" in frame["reason"]
        ws.send(rot_frame(k + 2, root=[0.1, 0.9, 2.0]))
        assert next_frame(viewer)["valid"]
        link = app.state.ingest.links[sid]
        assert (link.rejected, link.accepted, link.repaired) == (len(BAD_FRAMES), len(BAD_FRAMES) + 4, 1)
        assert wait_for(lambda: next_text(ws, "ack")["rejected"] == len(BAD_FRAMES))


BAD_HELLOS: list[tuple[str, Any, str]] = [
    ("unknown segment name", soma_hello(segments=["Hipz", *REC.segments[1:]]), "lacks segment(s) ['Hips']"),
    ("segments do not cover the table", soma_hello(segments=list(SEGMENTS), skeleton=None,
                                                          rest=[np.eye(3).tolist()] * len(SEGMENTS)),
     "lacks segment(s)"),
    ("no such table", soma_hello(table="nope"), "no table 'nope'"),
    ("a table path", soma_hello(table="/etc/passwd"), "no table"),
    ("rest of the wrong shape", soma_hello(rest=np.eye(3).tolist()), "rest: expected shape [12, 3, 3]"),
    ("rest missing", soma_hello(rest=None), "rest pose"),
    ("rest not rotations", soma_hello(rest=(2 * np.asarray(REC.rest)).tolist()), "not orthonormal"),
    ("up not a unit vector", soma_hello(up=[0.0, 2.0, 0.0]), "unit vector"),
    ("up not three numbers", soma_hello(up=[0, 1]), "up: expected"),
    ("skeleton of another table", soma_hello(skeleton="mhr"), "does not match table"),
    ("duplicate segments", soma_hello(segments=["Hips", *REC.segments[:-1]]), "unique"),
    ("another protocol", soma_hello(protocol=2), "protocol"),
    ("another kind", soma_hello(kind="video"), "kind"),
    ("a misspelt field", soma_hello(segment=["Hips"]), "unknown field(s) ['segment']"),
    ("landmarks with segments", {"type": "hello", "protocol": 1, "kind": "landmarks", "segments": ["a"]},
     "unknown field"),
    ("landmarks for a body-model table", {"type": "hello", "protocol": 1, "kind": "landmarks",
                                          "table": "soma_gemx"}, "landmark rig"),
    ("the fit's table without an image size", {"type": "hello", "protocol": 1, "kind": "landmarks",
                                               "table": "mediapipe_fit"}, "needs image_size"),
    ("a bad stream name", soma_hello(stream="../x"), "stream:"),
    ("not JSON", "{hello", "not JSON"),
    ("binary", b"\x81\xa4type\xa5hello", "as a text message"),
]


@pytest.mark.parametrize(("hello", "reason"), [(h, r) for _, h, r in BAD_HELLOS],
                         ids=[w for w, _, _ in BAD_HELLOS])
def test_bad_hellos_are_refused_with_1008(server: tuple[str, FastAPI], hello: Any, reason: str) -> None:
    addr, _ = server
    with connect(f"ws://{addr}/ws/ingest") as ws:
        ws.send(hello if isinstance(hello, str | bytes) else json.dumps(hello))
        error = json.loads(ws.recv(timeout=10))
        assert error["type"] == "error" and error["seq"] is None and reason in error["reason"], error
        assert closed_with(ws)[0] == 1008


def test_a_layout_checked_once_is_not_rebuilt_and_a_bad_one_is_refused_every_time(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``parse_hello``'s layout check builds an extractor once per layout and table; a layout
    that fails is never remembered, so it fails after a good one of the same table too."""
    good, bad = soma_hello(), soma_hello(segments=["Hipz", *REC.segments[1:]])
    first = parse_hello(json.dumps(good))
    built: list[int] = []
    real = hello_module.AngleExtractor
    monkeypatch.setattr(hello_module, "AngleExtractor", lambda *a, **k: built.append(1) or real(*a, **k))
    again = parse_hello(json.dumps(good))
    for _ in range(2):
        with pytest.raises(HelloError, match=r"lacks segment\(s\) \['Hips'\]"):
            parse_hello(json.dumps(bad))
    assert again.table is first.table and len(built) == 2  # the good one's check was not rebuilt


def test_oversize_messages_close_with_1009_and_a_taken_name_with_1013(server: tuple[str, FastAPI]) -> None:
    addr, app = server
    with open_ingest(addr, soma_hello(stream="big")) as (ws, ready):
        with open_ingest(addr, soma_hello(stream="big")) as (second, refused):
            assert "already live" in refused["reason"] and closed_with(second)[0] == 1013
        ws.send(rot_frame(0))
        ws.send(b"\x00" * (64 * 1024 + 1))
        code, reason = closed_with(ws)
    assert code == 1009 and "65537 bytes exceeds the 65536-byte limit" in reason
    assert wait_for(lambda: "big" not in app.state.runtime.streams)
    with connect(f"ws://{addr}/ws/ingest") as ws2:  # an oversize hello too
        ws2.send("x" * (70 * 1024))
        assert closed_with(ws2)[0] == 1009
    with open_ingest(addr, soma_hello(stream="big")) as (_, ready):  # the name is free again
        assert ready["type"] == "ready"


IMAGE_SIZE = (640, 480)


def image_of(world: np.ndarray, size: tuple[int, int] = IMAGE_SIZE, visibility: float = 0.9) -> bytes:
    """The ``image`` of a frame consistent with ``world`` [33, 3] (hip-centred, MediaPipe's camera
    axes): the figure 3 m in front of a pinhole camera (the fit's default intrinsics, ``f`` 0.9 x
    the longer side), normalised by ``size``, with ``visibility`` as the third column."""
    w, h = size
    f = 0.9 * max(w, h)
    at = np.asarray(world, dtype=np.float64) + np.array([0.0, 0.1, 3.0])
    pixels = f * at[:, :2] / at[:, 2:] + np.array([w / 2, h / 2])
    return np.column_stack([pixels / np.array([w, h]), np.full(len(at), visibility)]).astype("<f4").tobytes()


LANDMARK_METHODS = {  # method -> (hello, image of a figure, table)
    "rig": ({"type": "hello", "protocol": 1, "kind": "landmarks"},
            lambda world: np.full(99, 0.5, dtype="<f4").tobytes(), "mediapipe_landmarks"),
    "fit": ({"type": "hello", "protocol": 1, "kind": "landmarks", "image_size": list(IMAGE_SIZE)},
            image_of, "mediapipe_fit"),
}


@pytest.mark.parametrize("method", sorted(LANDMARK_METHODS))
def test_landmarks_ingest_returns_the_posed_angles(server: tuple[str, FastAPI], method: str) -> None:
    """Without ``image_size`` the landmark rig (the ready says why), with it the body-model fit:
    both read the stick figure's angles (the rig exactly, the fit within a degree)."""
    addr, _ = server
    hello, image, table = LANDMARK_METHODS[method]
    with open_ingest(addr, hello) as (ws, ready):
        assert ready["table"]["id"] == table and ready["method"] == method
        if method == "rig":
            assert "no image_size" in ready["method_reason"] and "no image_size" in ready["warning"]
            assert ready["estimator"] == "browser-mediapipe"
        else:
            assert "image_size given" in ready["method_reason"] and "no image_size" not in ready["warning"]
            assert ready["estimator"] == "browser-mediapipe-fit"
        _landmarks(ws, ready, image)


def _landmarks(ws: ClientConnection, ready: dict[str, Any], image: Any) -> None:
    assert ready["type"] == "ready"
    assert "NOT VALIDATED" in ready["warning"]
    names = [c["name"] for c in ready["channels"]]
    poses = [({"hip_flex_r": 35.0, "knee_flex_r": 50.0}, {"hip_flexion_r": 35.0, "knee_angle_r": 50.0}),
             ({"shoulder_flex_l": 40.0, "elbow_flex_l": 100.0}, {"arm_flex_l": 40.0, "elbow_flex_l": 100.0})]
    t, last = 0.0, {}
    for i, (pose, expected) in enumerate(poses):
        figure = stick_figure(30.0, **pose)
        for k in range(30):
            t += 1 / 30
            ws.send(landmark_frame(t, figure, image=image(figure)))
            if i == k == 0:  # its own stream's hello first, as a viewer gets it
                assert json.loads(ws.recv(timeout=10))["stream"] == ready["stream"]
            last = next_frame(ws)
            assert last["valid"], last["reason"]
        for name, value in expected.items():
            assert last["angles"][names.index(name)] == pytest.approx(value, abs=1.0), name
    neutral = stick_figure()
    bad = [(landmark_frame(t + 1, neutral * np.nan, image=image(neutral)), "non-finite"),
           (landmark_frame(t + 1, neutral * 500, image=image(neutral)), "not pixels"),
           (landmark_frame(t + 1, neutral[:32], image=image(neutral)), "expected 396 bytes"),
           (landmark_frame(t + 1, neutral, visibility=b"\x00" * 12, image=image(neutral)), "visibility"),
           (landmark_frame(t, neutral, image=image(neutral)), "not after")]
    if ready["method"] == "rig":  # the fit judges degenerate world landmarks itself (a missing frame)
        bad.append((landmark_frame(t + 1, np.zeros((33, 3))), "degenerate landmarks"))
    for message, reason in bad:
        ws.send(message)
        assert reason in next_text(ws, "error")["reason"]
    # the rig's refusal comes after the checks: that frame's t counts (the next is 1 ms later)
    ws.send(landmark_frame(t + 1.5, neutral, image=image(neutral)))
    assert next_frame(ws)["valid"]
    ws.send(msgpack.packb({"t": t + 2, "world": None}))  # the browser found nobody
    assert not next_frame(ws)["valid"]


def demo_jpegs(n: int, skip: int = 20) -> list[bytes]:
    """``n`` JPEGs of the demo clip after its first ``skip`` frames (nobody is in view before)."""
    cap = cv2.VideoCapture(str(DEMO))
    out = []
    for i in range(skip + n):
        ok, image = cap.read()
        assert ok
        if i >= skip:
            out.append(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes())
    cap.release()
    return out


def camera_frame(t: float, jpeg: bytes) -> bytes:
    return msgpack.packb({"t": t, "jpeg": jpeg}, use_bin_type=True)  # type: ignore[no-any-return]


def test_browser_camera_is_served_and_a_second_one_refused_at_capacity(server: tuple[str, FastAPI]) -> None:
    addr, app = server
    hub: IngestHub = app.state.ingest
    jpegs = demo_jpegs(90)
    hello = {"type": "hello", "protocol": 1, "stream": "cam"}
    with open_ingest(addr, hello, path="/ws/camera") as (ws, ready):
        _camera(addr, ws, ready, jpegs)
    assert wait_for(lambda: hub.camera_active == 0 and "cam" not in app.state.runtime.streams)
    with open_ingest(addr, {"type": "hello", "protocol": 1}, path="/ws/camera") as (_, ready):
        assert ready["type"] == "ready"  # a slot again


def _camera(addr: str, ws: ClientConnection, ready: dict[str, Any], jpegs: list[bytes]) -> None:
    assert ready["type"] == "ready" and ready["stream"] == "cam" and ready["kind"] == "camera"
    stop = threading.Event()

    def send() -> None:  # a webcam: 30 frames/s whatever the server does
        for i, jpeg in enumerate(itertools.cycle(jpegs)):
            if stop.is_set():
                return
            ws.send(camera_frame(1000.0 + i / 30, jpeg))
            time.sleep(1 / 30)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    try:
        hello = next_text(ws, "hello", timeout=120)
        assert hello["stream"] == "cam" and hello["estimator"] == "mediapipe-fit-full"
        frames = [next_frame(ws) for _ in range(30)]
        with connect(f"ws://{addr}/ws/camera") as second:
            error = json.loads(second.recv(timeout=30))
            assert error["reason"] == "camera streams are at capacity (1); try again later"
            assert closed_with(second, timeout=30) == (1013, error["reason"])
        frames += [next_frame(ws) for _ in range(30)]  # the first goes on being served
    finally:
        stop.set()
        sender.join()
    knee = [c["name"] for c in hello["channels"]].index("knee_angle_r")
    valid = [f for f in frames if f["valid"]]
    # Latest wins: the worker estimates the newest frame when it is free, so how far apart the
    # estimated frames are depends on the machine's load, and so does how often MediaPipe finds
    # the walker (its tracker keeps them from frame to frame; a frame 20+ webcam frames after the
    # last is a fresh detection, which misses this clip's walker about half the time: 60 of 60
    # found 1 frame apart, 51 4 apart, 22 23 apart, offline). So: every frame is answered; a
    # frame without a pose says its segments are missing (not a defect); a sixth at least (10 of
    # 60) has one, with plausible angles.
    seen = [(round(f["t"] - 1000.0, 2), f["valid"], f["reason"]) for f in frames]
    assert all("missing" in (f["reason"] or "") for f in frames if not f["valid"]), seen
    assert len(valid) >= len(frames) / 6, seen
    assert all(-10 < f["angles"][knee] < 120 for f in valid), seen
    ts = [f["t"] for f in frames]
    assert ts == sorted(ts) and len(set(ts)) == len(ts)
    sof = b"\xff\xc0\x00\x11\x08\x00\x10\x00\x10\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01"  # 16x16
    ws.send(camera_frame(5000.0, b"\xff\xd8" + sof + b"\x00" * 100 + b"\xff\xd9"))  # passes the header checks
    assert "do not decode" in next_text(ws, "error", timeout=60)["reason"]  # the worker's verdict
    ws.send(camera_frame(5001.0, b"GIF89a" + b"\x00" * 100))
    assert "not a JPEG" in next_text(ws, "error")["reason"]
    # an error is sent ahead of an ack already queued: the ack read next may predate the refusal
    acks = [next_text(ws, "ack")]
    while acks[-1]["rejected"] < 2 and len(acks) < 10:
        acks.append(next_text(ws, "ack"))
    ack = acks[-1]
    assert ack["processed"] >= 60 and ack["rejected"] == 2 and ack["estimate_ms"] > 0, acks


def test_ingest_and_camera_need_a_device_or_admin_key(tmp_path: Path) -> None:
    """A clinician may open /ws/ingest only for a preview (tests/security/test_preview_stream.py)."""
    app, store = make_app(tmp_path)
    with running(app) as addr:
        for path in ("/ws/ingest", "/ws/camera"):
            with pytest.raises(InvalidStatus) as refused:
                connect(f"ws://{addr}{path}").close()
            assert refused.value.response.status_code == 403
        with pytest.raises(InvalidStatus):  # a clinician watches; it does not feed the camera
            connect(f"ws://{addr}/ws/camera", additional_headers={"X-API-Key": "clin-key"}).close()
        with connect(f"ws://{addr}/ws/ingest", additional_headers={"X-API-Key": "dev-key"}) as ws:
            ws.send(json.dumps(soma_hello()))
            assert json.loads(ws.recv(timeout=10))["type"] == "ready"
        assert wait_for(lambda: not app.state.ingest.links)
    store.close()


def test_a_patient_invite_records_its_own_session_from_landmarks(tmp_path: Path) -> None:
    """The telerehab path: MediaPipe runs in the patient's browser, only landmarks travel."""
    app, store = make_app(tmp_path / "data")
    try:
        # created on the clinic's stream (as POST /api/sessions does); recorded from the patient's
        session = store.create_session(subject="P7", exercise="squats", consent={"given": True},
                                       provenance={"stream": "live", "created_by": "key:abc",
                                                   "table": {"id": "soma_gemx", "status": "published"}})
        _, token = store.create_invite(session.id, ttl_s=600,
                                       scopes=frozenset({InviteScope.INGEST, InviteScope.FINISH}))
        figure = stick_figure(0.0, knee_flex_r=40.0, hip_flex_r=20.0)
        hello = {"type": "hello", "protocol": 1, "kind": "landmarks"}
        with running(app) as addr:
            with open_ingest(addr, hello, path=f"/ws/ingest?invite={token}") as (ws, ready):
                assert ready["type"] == "ready"
                for k in range(90):  # paced, as a browser sends: a burst would be skipped to its newest
                    ws.send(landmark_frame(k / 30, figure))
                    time.sleep(1 / 60)
                next_frame(ws)
                assert wait_for(lambda: store.get_session(session.id).n_frames >= 60, timeout=60)
                ws.send(json.dumps({"type": "finish"}))  # "Finish": a bare close waits to resume
            assert wait_for(lambda: store.get_session(session.id).state.value == "stopped", timeout=60)
            with pytest.raises(InvalidStatus):  # an invite cannot watch the clinic's camera
                connect(f"ws://{addr}/ws/live?invite={token}").close()
            hub: IngestHub = app.state.ingest
            assert wait_for(lambda: not hub.links)  # the connection's skipped frames are in the hub
        stored = store.get_session(session.id)
        summary = store.get_summary(session.id)
    finally:
        store.close()
    # every frame recorded but those a loaded machine skipped (stale: the recording shows the gap)
    assert stored.n_frames + hub.skipped_closed == 90 and stored.n_frames >= 60
    assert stored.channels[0] == "pelvis_tilt"
    # the provenance is the recorded stream's: the browser's MediaPipe table, not the clinic's
    assert stored.provenance["table"]["id"] == "mediapipe_landmarks"
    assert stored.provenance["table"]["status"] == "geometric"
    assert stored.provenance["stream"] != "live" and stored.provenance["created_by"] == "key:abc"
    assert summary is not None
    knee = next(c for c in summary.data["channels"] if c["name"] == "knee_angle_r")
    assert knee["mean_deg"] == pytest.approx(40.0, abs=1.0)
