"""The ingest pump's batched path against one stream at a time: landmark streams whose frames are
rigged and extracted together (``FramePump``, ``core.multistream``) give every stream the angle
frames its own decoder and ``LiveStream.process`` give it alone (within 1e-9 degrees), frames
with no person and refused ones included."""

from __future__ import annotations

import asyncio
import json
import math

import msgpack
import numpy as np
import pytest

from service.server.ingest.decoders import FrameError, LandmarkDecoder
from service.server.ingest.hello import parse_hello
from service.server.ingest.pump import FramePump, Slot
from service.server.live import LiveFrame, LiveStream, StreamExtractor
from tests.service.ingest_clients import landmark_frame
from tests.service.stick_figures import stick_figure
from tests.service.test_ingest_load import in_thread

RIG_HELLO = json.dumps({"type": "hello", "protocol": 1, "kind": "landmarks"})
STREAMS, FRAMES = 7, 90


def message(i: int, k: int) -> bytes:
    """Stream ``i``'s frame ``k``: a figure squatting and waving at its own pace, 30 Hz with a gap;
    now and then no person, or coincident landmarks (refused by the rig)."""
    t = 10.0 + k / 30 + (0.4 if k > 60 else 0.0) + 0.001 * i
    if (k + i) % 23 == 5:
        if i % 2:
            return landmark_frame(t, np.zeros((33, 3)))
        return msgpack.packb({"t": t, "world": None}, use_bin_type=True)  # type: ignore[no-any-return]
    phase = 2 * math.pi * (0.4 + 0.1 * i) * k / 30
    figure = stick_figure(15.0 * i, hip_flex_r=40 + 35 * math.sin(phase),
                          knee_flex_r=50 + 45 * math.sin(phase),
                          knee_flex_l=30 + 20 * math.cos(phase), elbow_flex_r=60 + 50 * math.sin(2 * phase),
                          shoulder_abd_l=30 + 25 * math.cos(phase), trunk_lean=10 * math.sin(phase))
    return landmark_frame(t, figure)


def stream() -> tuple[LandmarkDecoder, LiveStream]:
    setup = parse_hello(RIG_HELLO, max_segments=256)
    return LandmarkDecoder(setup.info), LiveStream("s", None, extractor=StreamExtractor())


def alone() -> list[list[LiveFrame | str]]:
    """Each stream's frames through its own decoder and ``LiveStream.process``."""
    out: list[list[LiveFrame | str]] = []
    for i in range(STREAMS):
        decoder, live = stream()
        frames: list[LiveFrame | str] = []
        for k in range(FRAMES):
            try:
                frames.append(live.process(decoder.decode(message(i, k))))
            except FrameError as exc:
                frames.append(str(exc))
        out.append(frames)
    return out


async def pumped() -> tuple[list[list[LiveFrame | str]], FramePump]:
    """The same frames offered to one pump, every stream's frame ``k`` at once."""
    pump = FramePump()
    out: list[list[LiveFrame | str]] = [[] for _ in range(STREAMS)]
    slots = []
    for i in range(STREAMS):
        decoder, live = stream()
        live.listeners.append(out[i].append)
        slot = pump.open(Slot(stream=live, fit=None, reject=lambda _s, reason, o=out[i]: o.append(reason),
                              processed=lambda _: None))
        slots.append((decoder, slot))
    for k in range(FRAMES):
        for i, (decoder, slot) in enumerate(slots):
            checked = decoder.check(message(i, k))
            pump.offer(slot, k, checked)
        for _ in range(400):  # every stream's frame k processed before frame k + 1 is offered
            await asyncio.sleep(0.005)
            if all(len(o) == k + 1 for o in out):
                break
        assert all(len(o) == k + 1 for o in out), f"frame {k} was not processed on every stream"
    return out, pump


def test_pumped_streams_get_the_frames_each_would_get_alone() -> None:
    want = alone()
    got, pump = in_thread(pumped())
    assert pump.batches >= FRAMES  # every frame k went as one batch of all streams (or more, on a slow loop)
    # every round is on record for admission's price: its frames and its stages' seconds
    rounds = pump.rounds_in(60.0)
    assert len(rounds) == pump.batches and sum(n for n, _ in rounds) == STREAMS * FRAMES
    assert all(spent > 0 for _, spent in rounds)
    assert sum(spent for _, spent in rounds) == pytest.approx(pump.work_s(), rel=1e-9)
    extracted = 0
    for g_stream, w_stream in zip(got, want, strict=True):
        assert len(g_stream) == len(w_stream) == FRAMES
        for g, w in zip(g_stream, w_stream, strict=True):
            if isinstance(w, str):
                assert g == w
                continue
            assert isinstance(g, LiveFrame)
            for a, b in ((g.raw, w.raw), (g.filtered, w.filtered)):
                assert (a.t, a.valid, a.reason, a.implausible) == (b.t, b.valid, b.reason, b.implausible)
                np.testing.assert_allclose(a.angles, b.angles, rtol=0, atol=1e-9, equal_nan=True)
            extracted += g.raw.valid
    assert extracted > STREAMS * FRAMES * 0.8
