"""Browser landmarks through the body-model fit (``WS /ws/ingest``, kind ``landmarks`` with
``image_size``): the decoder on its own (sans-I/O) and over a real uvicorn on loopback.

The stick figures (``tests/service/stick_figures.py``) are seen by a pinhole camera 3 m away
(``test_ingest.image_of``), so the image landmarks agree with the world landmarks as MediaPipe's
do; the fit needs both.
"""

from __future__ import annotations

import json
from typing import Any

import msgpack
import numpy as np
import pytest
from fastapi import FastAPI

from core.bodyfit import BodyFitter
from service.server.ingest.decoders import FrameError, LandmarkDecoder
from service.server.ingest.hello import HelloError, parse_hello
from tests.service.ingest_clients import landmark_frame, next_text
from tests.service.stick_figures import stick_figure
from tests.service.test_ingest import IMAGE_SIZE, image_of, next_frame, open_ingest, server, wait_for

__all__ = ["server"]  # the module's uvicorn fixture, shared with test_ingest

FIT_HELLO = {"type": "hello", "protocol": 1, "kind": "landmarks", "image_size": list(IMAGE_SIZE)}


def fit_decoder(**hello: Any) -> LandmarkDecoder:
    setup = parse_hello(json.dumps(FIT_HELLO | hello))
    assert setup.method == "fit"
    return LandmarkDecoder(setup.info, fit=True)


def fit_frame(t: float, figure: np.ndarray, **kw: Any) -> bytes:
    """A landmarks frame of ``figure`` with its projected image landmarks (``kw`` replaces keys)."""
    return landmark_frame(t, figure, **({"image": image_of(figure)} | kw))


def test_the_hello_with_an_image_size_selects_the_fit() -> None:
    setup = parse_hello(json.dumps(FIT_HELLO))
    assert (setup.method, setup.table.id, setup.notice) == ("fit", "mediapipe_fit", None)
    assert (setup.info.estimator, setup.info.skeleton, setup.info.table) == (
        "browser-mediapipe-fit", "mediapipe_fit", "mediapipe_fit")
    assert setup.info.image_size == IMAGE_SIZE
    # the client's own estimator name is kept, with the fit marked (once)
    assert parse_hello(json.dumps(FIT_HELLO | {"estimator": "phone-mp"})).info.estimator == "phone-mp-fit"
    assert parse_hello(json.dumps(FIT_HELLO | {"estimator": "x-fit"})).info.estimator == "x-fit"
    # a landmark-rig table named explicitly keeps the rig, image size or not
    rig = parse_hello(json.dumps(FIT_HELLO | {"table": "mediapipe_landmarks"}))
    assert (rig.method, rig.info.estimator, rig.notice) == ("rig", "browser-mediapipe", None)
    assert "named in the hello" in (rig.method_reason or "")
    bare_hello = {k: v for k, v in FIT_HELLO.items() if k != "image_size"}
    bare = parse_hello(json.dumps(bare_hello))
    assert bare.method == "rig" and bare.table.id == "mediapipe_landmarks"
    assert bare.notice is not None and "no image_size" in bare.notice
    with pytest.raises(HelloError, match="needs image_size"):
        parse_hello(json.dumps(bare_hello | {"table": "mediapipe_fit"}))


def test_the_decoder_fits_consistent_landmarks_with_a_finite_root() -> None:
    decoder = fit_decoder()
    frames = [decoder.decode(fit_frame(k / 30, stick_figure(30.0, knee_flex_r=40.0 + k, hip_flex_r=20.0)))
              for k in range(30)]
    assert all(f.valid for f in frames), [f.reason for f in frames if not f.valid]
    last = frames[-1]
    assert last.R.shape == (12, 3, 3) and last.root is not None and np.isfinite(last.root).all()
    # the hip centre, 3 m in front of the camera and 0.1 m below its axis, in rig-world axes
    np.testing.assert_allclose(last.root, [-3.0, -0.1, 0.0], atol=0.05)
    assert last.keypoints is not None and last.keypoints.shape == (33, 3)
    assert 0 < last.keypoints[0, 0] < IMAGE_SIZE[0]  # pixels, not normalised
    assert last.confidence is not None and last.info.table == "mediapipe_fit"


def test_a_frame_without_image_is_refused_and_the_next_good_one_accepted() -> None:
    decoder = fit_decoder()
    figure = stick_figure(30.0)
    assert decoder.decode(fit_frame(0.0, figure)).valid
    with pytest.raises(FrameError, match=r"image: required with world in this stream: the body-model fit"):
        decoder.decode(landmark_frame(1 / 30, figure))
    assert decoder.last_t == 0.0  # a refused frame does not count
    assert decoder.decode(fit_frame(1 / 30, figure)).valid


def test_without_visibility_the_image_column_is_the_visibility() -> None:
    decoder = fit_decoder()
    figure = stick_figure(30.0)
    frame = decoder.decode(fit_frame(0.0, figure, visibility=None))
    assert frame.valid and frame.confidence is not None
    with pytest.raises(FrameError, match="third column"):
        decoder.decode(fit_frame(0.1, figure, visibility=None, image=image_of(figure, visibility=1.5)))


def test_a_failed_fit_is_a_missing_frame_and_no_person_resets_the_fitter() -> None:
    decoder = fit_decoder()
    figure = stick_figure(30.0)
    # image landmarks that contradict the world landmarks: the figure seen upside down
    failed = decoder.decode(fit_frame(0.0, figure, image=image_of(figure * np.array([1.0, -1.0, 1.0]))))
    assert not failed.valid and "did not converge" in failed.reason
    assert decoder.decode(fit_frame(0.1, figure)).valid
    resets = []
    fitter = decoder.fitter
    assert isinstance(fitter, BodyFitter)
    original = fitter.reset
    fitter.reset = lambda: (resets.append(1), original())[-1]  # type: ignore[method-assign]
    nobody = decoder.decode(msgpack.packb({"t": 0.2, "world": None}))
    assert not nobody.valid and nobody.reason == "no person found" and resets == [1]
    assert decoder.decode(fit_frame(0.3, figure)).valid


def test_a_fit_stream_over_the_socket(server: tuple[str, FastAPI]) -> None:
    """The page's path: the ready names the fit's table; frames come back valid; a frame without
    image is answered with an error saying why, and the stream goes on."""
    addr, app = server
    with open_ingest(addr, FIT_HELLO | {"stream": "fit-1"}) as (ws, ready):
        assert ready["type"] == "ready" and ready["table"]["id"] == "mediapipe_fit"
        assert ready["method"] == "fit" and ready["estimator"] == "browser-mediapipe-fit"
        assert "no image_size" not in ready["warning"] and "NOT VALIDATED" in ready["warning"]
        names = [c["name"] for c in ready["channels"]]
        figure = stick_figure(30.0, knee_flex_r=60.0, hip_flex_r=30.0)
        for k in range(20):
            ws.send(fit_frame(k / 30, figure))
            frame = next_frame(ws)
            assert frame["valid"], frame["reason"]
        assert frame["angles"][names.index("knee_angle_r")] == pytest.approx(60.0, abs=1.0)
        info = app.state.runtime.streams["fit-1"].extractor.info
        assert (info.skeleton, info.table) == ("mediapipe_fit", "mediapipe_fit")
        ws.send(landmark_frame(20 / 30, figure))  # world but no image
        error = next_text(ws, "error")
        assert error["seq"] == 20 and "image: required" in error["reason"], error
        ws.send(fit_frame(21 / 30, figure))
        assert next_frame(ws)["valid"]
        assert wait_for(lambda: next_text(ws, "ack")["frames"] == 21)
