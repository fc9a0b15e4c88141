"""``WS /ws/camera`` costs what a webcam frame costs, against a real uvicorn (a server subprocess,
as in tests/service/test_camera.py: real worker processes) (issue 12, findings 5 and 10):

- a JPEG whose header declares more pixels than the limit (1920 x 1080, either orientation) is
  refused from its header, never decoded, with a reason in the frame's ``error``, and the stream
  goes on;
- an admitted camera that sends no frame gives its slot back after ``CAMERA_IDLE_S`` (10 s).

Both failed on the code before the fix (the 4096 x 4096 frame was decoded and estimated with no
error; the idle connection held the only slot).
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import cv2
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection

from tests.service.test_camera import (
    Server,
    camera_frame,
    demo_jpegs,
    next_frame,
    next_text,
    open_camera,
)

IDLE_S = 10.0  # what the issue asks for: an idle slot is released after 10 s without a frame


def flat_jpeg(width: int, height: int, **params: int) -> bytes:
    """A real JPEG of one flat colour: a few hundred KB however large it declares itself."""
    flags = [int(v) for kv in params.items() for v in (getattr(cv2, kv[0]), kv[1])]
    ok, buf = cv2.imencode(".jpg", np.full((height, width, 3), 128, np.uint8), flags)
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = Server(tmp_path_factory.mktemp("data"))
    try:
        yield srv
    finally:
        srv.stop()


def closed_with(ws: ClientConnection, timeout: float) -> tuple[int | None, str]:
    """The close code and reason the server ends ``ws`` with, reading whatever comes before."""
    deadline = time.monotonic() + timeout
    try:
        while True:
            ws.recv(timeout=max(0.01, deadline - time.monotonic()))
    except ConnectionClosed as exc:
        return (exc.rcvd.code, exc.rcvd.reason) if exc.rcvd else (None, "")


def test_the_header_gives_the_size_of_baseline_and_progressive_jpegs() -> None:
    from service.capture.push import MAX_PIXELS, check_jpeg, jpeg_size

    for width, height, params in ((640, 480, {}), (1080, 1920, {"IMWRITE_JPEG_PROGRESSIVE": 1}),
                                  (1920, 1080, {"IMWRITE_JPEG_OPTIMIZE": 1})):
        jpeg = flat_jpeg(width, height, **params)
        assert jpeg_size(jpeg) == (width, height)
        assert check_jpeg(jpeg) == "", "1920 x 1080 in either orientation is within the limit"
    assert MAX_PIXELS == 1920 * 1080
    reason = check_jpeg(flat_jpeg(1921, 1080))
    assert "1921x1080" in reason and str(MAX_PIXELS) in reason


def test_the_pixel_limit_is_a_setting_the_camera_endpoint_applies() -> None:
    from service.server.ingest.camera import CameraDecoder
    from service.server.ingest.decoders import FrameError
    from service.server.settings import Settings, SettingsError, settings_from

    assert Settings().max_camera_pixels == 1920 * 1080
    vga = settings_from(env={"JOINTANGLES_MAX_CAMERA_PIXELS": str(640 * 480)}).max_camera_pixels
    decoder = CameraDecoder(1 << 20, vga)
    assert decoder.decode(camera_frame(1.0, flat_jpeg(480, 640)))[1] == 1.0
    with pytest.raises(FrameError, match=f"1280x720 = 921600 pixels exceeds the {vga}-pixel limit"):
        decoder.decode(camera_frame(2.0, flat_jpeg(1280, 720)))
    with pytest.raises(SettingsError, match="max_camera_pixels"):
        Settings(max_camera_pixels=0)


def test_a_jpeg_declaring_too_many_pixels_is_refused_and_the_stream_goes_on(server: Server) -> None:
    bomb = flat_jpeg(4096, 4096)
    assert len(bomb) < 1 << 20, "small enough to be a camera message"
    with open_camera(server, "bomb") as (ws, _):
        ws.send(camera_frame(1000.0, bomb))
        error = next_text(ws, "error", timeout=20)
        assert error["seq"] == 0 and "4096x4096" in error["reason"], error
        for i, jpeg in enumerate(demo_jpegs(10)):
            ws.send(camera_frame(1001.0 + i / 30, jpeg))
        frame = next_frame(ws, timeout=30)
        assert frame["t"] == pytest.approx(1001.0, abs=1.0)


def test_an_idle_camera_gives_its_slot_back(server: Server) -> None:
    with open_camera(server, "idle") as (ws, _):
        opened = time.monotonic()
        code, reason = closed_with(ws, timeout=IDLE_S + 10)
        waited = time.monotonic() - opened
    assert code == 1013 and "no frame" in reason, (code, reason)
    assert IDLE_S - 0.5 < waited < IDLE_S + 5, waited
    with open_camera(server, "next") as (ws, ready):  # the only slot (max_camera_streams=1) is free
        assert ready["type"] == "ready"
