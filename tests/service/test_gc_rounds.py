"""The garbage collector's young threshold once the service has started (``app.GC_YOUNG``): a round
of the ingest pump over 150 landmark streams holds more short-lived objects than CPython's
default threshold (700), so that every round set off a collection; with ``GC_YOUNG`` none does."""

from __future__ import annotations

import asyncio
import gc
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.capture.supervisor import WorkerConfig
from service.server.app import GC_YOUNG, create_app
from service.server.broadcast import Broadcaster, websocket_send
from service.server.ingest.decoders import LandmarkDecoder
from service.server.ingest.hello import parse_hello
from service.server.ingest.pump import FramePump, Slot
from service.server.live import LiveStream, StreamExtractor
from service.server.settings import Settings
from service.source_spec import NO_SOURCE
from service.store import SqliteStore
from tests.service.ingest_clients import landmark_frame
from tests.service.serving import instance, running
from tests.service.stick_figures import stick_figure
from tests.service.test_ingest_load import in_thread

STREAMS, ROUNDS = 150, 12
HELLO = json.dumps({"type": "hello", "protocol": 1, "kind": "landmarks"})


@pytest.fixture
def thresholds() -> Iterator[None]:
    before = gc.get_threshold()
    try:
        yield
    finally:
        gc.set_threshold(*before)


class _Socket:
    async def send_bytes(self, data: bytes) -> None:
        return None

    async def send_text(self, data: str) -> None:
        return None


async def _young_collections(threshold: int) -> int:
    """Young collections during ``ROUNDS`` pump rounds of ``STREAMS`` rig streams (one frame each
    a round, each stream with one viewer), after two rounds that build the extractors."""
    pump = FramePump()
    setup = parse_hello(HELLO, max_segments=256)
    figures = [stick_figure(2.0 * i, knee_flex_r=40 + 20 * math.sin(i)) for i in range(STREAMS)]
    slots, decoders, senders = [], [], []
    for i in range(STREAMS):
        live = LiveStream(f"s{i}", None, extractor=StreamExtractor(), broadcaster=Broadcaster())
        sub = live.broadcaster.subscribe("msgpack")
        senders.append(asyncio.create_task(live.broadcaster.send_loop(sub, websocket_send(_Socket()))))
        slots.append(pump.open(Slot(stream=live, fit=None, reject=lambda seq, reason: None,
                                    processed=lambda s: None)))
        decoders.append(LandmarkDecoder(setup.info))
    await asyncio.sleep(0)  # the senders wait: publish sends directly
    counted: list[int] = []

    def count(phase: str, info: dict[str, Any]) -> None:
        if phase == "start" and info["generation"] == 0:
            counted.append(1)

    gc.collect()
    gc.set_threshold(threshold, *gc.get_threshold()[1:])
    try:
        for k in range(ROUNDS + 2):
            if k == 2:
                gc.callbacks.append(count)
            taken = []
            for i, (slot, decoder) in enumerate(zip(slots, decoders, strict=True)):
                world = figures[i] + 0.01 * np.sin(0.3 * k)
                checked = decoder.check(landmark_frame(10.0 + k / 30, world))
                taken.append((slot, k, checked))
            await pump._process(taken)  # type: ignore[arg-type]
    finally:
        if count in gc.callbacks:
            gc.callbacks.remove(count)
        for task in senders:
            task.cancel()
    assert pump.frames == STREAMS * (ROUNDS + 2)
    return len(counted)


def test_a_round_of_150_streams_sets_off_collections_at_the_default_but_none_at_gc_young(
        thresholds: None) -> None:
    at_default = in_thread(_young_collections(700))
    at_ours = in_thread(_young_collections(GC_YOUNG))
    assert at_default >= ROUNDS // 2, f"{at_default} young collections in {ROUNDS} rounds at 700"
    assert at_ours == 0, f"{at_ours} young collections in {ROUNDS} rounds at {GC_YOUNG}"


def test_the_started_service_raises_the_threshold(tmp_path: Path, thresholds: None) -> None:
    gc.set_threshold(700, *gc.get_threshold()[1:])
    store = SqliteStore(tmp_path / "store.db")
    settings = Settings(instance=instance(), no_auth=True, source=NO_SOURCE, data_dir=tmp_path)
    app = create_app(settings=settings, store=store, source=WorkerConfig(source=NO_SOURCE))
    try:
        with running(app):
            assert gc.get_threshold()[0] == GC_YOUNG
    finally:
        store.close()
