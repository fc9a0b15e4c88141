"""Ingest under load: latest wins under a backlog (skipped frames counted, the newest always
processed), admission by measured headroom (1013 "at capacity" with a reason), and
``Broadcaster.cancel`` ending a task that swallowed a cancellation (the Python 3.11 ``wait_for``
flaw, CPython gh-86296).

The server tests run a real uvicorn on loopback; no figure here depends on the machine's speed
(bench/ingest.py measures that).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import threading
import time
from collections.abc import Coroutine, Iterator
from itertools import count
from pathlib import Path
from typing import Any, TypeVar

import msgpack
import numpy as np
import pytest
from fastapi import FastAPI
from websockets.sync.client import connect

from service.capture.worker import WorkerConfig
from service.frames import RotationFrame
from service.server.app import create_app
from service.server.broadcast import Broadcaster
from service.server.ingest.decoders import LandmarkDecoder
from service.server.ingest.headroom import Headroom, HeadroomConfig
from service.server.ingest.hello import parse_hello
from service.server.ingest.link import IngestConfig
from service.server.ingest.pump import MAX_AGE_S, QUEUE, WARM_FRAMES, FramePump, Slot
from service.server.live import LiveStream, StreamExtractor
from service.server.protocol import decode_frame
from service.server.settings import Settings
from service.store import SqliteStore
from tests.service.ingest_clients import SQUAT, closed_with, landmark_frame, next_text
from tests.service.serving import running, wait_for
from tests.service.stick_figures import stick_figure

T = TypeVar("T")
RIG_HELLO = {"type": "hello", "protocol": 1, "kind": "landmarks"}
_ids = count()


def in_thread(coro: Coroutine[Any, Any, T]) -> T:
    """Run ``coro`` on an event loop of its own thread (the main thread may hold Playwright's)."""
    out: list[Any] = []

    def run() -> None:
        try:
            out.append(asyncio.run(coro))
        except BaseException as exc:  # re-raised on the caller's thread
            out.append(exc)

    th = threading.Thread(target=run)
    th.start()
    th.join(60)
    assert out, "the coroutine did not finish within 60 s"
    if isinstance(out[0], BaseException):
        raise out[0]
    return out[0]  # type: ignore[no-any-return]


# -- latest wins (the pump, in process) ---------------------------------------------------------

def _landmark_stream() -> tuple[LandmarkDecoder, LiveStream]:
    setup = parse_hello(json.dumps(RIG_HELLO), max_segments=256)
    return LandmarkDecoder(setup.info), LiveStream("pumped", None, extractor=StreamExtractor())


def test_the_pump_skips_what_overflows_or_went_stale_and_processes_the_newest() -> None:
    async def scenario() -> tuple[list[list[float]], list[int], list[tuple[int, str]], list[float]]:
        decoder, stream = _landmark_stream()
        seen: list[float] = []
        stream.listeners.append(lambda live: seen.append(live.rotation.t))
        refused: list[tuple[int, str]] = []
        pump = FramePump()
        slot = pump.open(Slot(stream=stream, fit=None, reject=lambda s, r: refused.append((s, r)),
                              processed=lambda _: None))
        figure = stick_figure()
        rounds: list[list[float]] = []
        skipped: list[int] = []
        waited: list[float] = []
        seq = count()

        def offer(t: float, world: np.ndarray = figure) -> None:
            pump.offer(slot, next(seq), decoder.check(landmark_frame(t, world)))

        for k in range(QUEUE + 4):  # a burst over the queue: its oldest 4 go
            offer(1.0 + k / 30)
        await asyncio.sleep(0.2)
        rounds.append(seen[:])
        skipped.append(slot.skipped)
        seen.clear()
        offer(3.0)
        offer(3.1)
        time.sleep(MAX_AGE_S + 0.05)  # the loop blocked: both went stale before the pump ran
        offer(3.2)
        await asyncio.sleep(0.2)
        rounds.append(seen[:])
        skipped.append(slot.skipped)
        waited.append(pump.longest_wait_s(10.0))
        offer(4.0, np.zeros((33, 3)))  # degenerate: refused by the rig, after its checks
        await asyncio.sleep(0.2)
        return rounds, skipped, refused, waited

    rounds, skipped, refused, waited = in_thread(scenario())
    assert rounds[0] == pytest.approx([1.0 + k / 30 for k in range(4, QUEUE + 4)]) and skipped[0] == 4
    assert rounds[1] == pytest.approx([3.2]) and skipped[1] == 6
    assert [s for s, _ in refused] == [QUEUE + 7] and "degenerate landmarks" in refused[0][1]
    assert MAX_AGE_S + 0.05 <= waited[0] < 10.0  # the stale frame's time in the server counts


def test_one_batch_rigs_every_stream_as_one_at_a_time_would() -> None:
    async def scenario() -> tuple[list[RotationFrame], list[RotationFrame], int]:
        pump = FramePump()
        singles: list[RotationFrame] = []
        batched: list[RotationFrame] = []
        slots = []
        for i in range(6):
            decoder, stream = _landmark_stream()
            stream.listeners.append(lambda live: batched.append(live.rotation))
            slots.append((decoder, pump.open(Slot(stream=stream, fit=None, reject=lambda s, r: None,
                                                  processed=lambda _: None))))
            figure = stick_figure(10.0 * i, knee_flex_r=20.0 + 10 * i)
            singles.append(LandmarkDecoder(decoder.info).decode(landmark_frame(1.0, figure)))
            pump.offer(slots[-1][1], 0, decoder.check(landmark_frame(1.0, figure)))
        await asyncio.sleep(0.3)
        return singles, batched, pump.batches

    singles, batched, batches = in_thread(scenario())
    assert batches == 1 and len(batched) == 6
    for one, many in zip(singles, batched, strict=True):
        np.testing.assert_allclose(many.R, one.R, atol=1e-12)


def test_the_pumps_steady_clocks_leave_out_a_streams_first_frames_and_stop_when_it_closes() -> None:
    """``steady_work_s`` and ``steady_streams_s`` (admission's price of a started stream): nothing
    for a stream's first ``WARM_FRAMES`` frames (its start-up); then its frames' time and its
    stream-seconds, which grow with the wall clock while it is open and stop when it closes."""
    async def scenario() -> dict[str, float]:
        decoder, stream = _landmark_stream()
        pump = FramePump()
        slot = pump.open(Slot(stream=stream, fit=None, reject=lambda s, r: None, processed=lambda _: None))
        figure = stick_figure()
        out: dict[str, float] = {}
        for k in range(2 * WARM_FRAMES + 3):
            if k == WARM_FRAMES - 1:
                out["warm work"], out["warm streams"] = pump.steady_work_s(), pump.steady_streams_s()
            pump.offer(slot, k, decoder.check(landmark_frame(1.0 + k / 30, figure)))
            await asyncio.sleep(0.03)
        started = time.monotonic() - (WARM_FRAMES + 4) * 0.03  # about when the 5th frame was processed
        out["work"], out["streams"] = pump.steady_work_s(), pump.steady_streams_s()
        out["since"] = time.monotonic() - started
        pump.close(slot)
        out["closed"] = pump.steady_streams_s()
        await asyncio.sleep(0.1)
        out["later"] = pump.steady_streams_s()
        out["frames"] = pump.frames
        return out

    out = in_thread(scenario())
    assert out["frames"] == 2 * WARM_FRAMES + 3
    assert out["warm work"] == 0.0 and out["warm streams"] == 0.0
    assert 0.0 < out["work"] < sum((0.1,) * (WARM_FRAMES + 3))  # its last frames' time, each < 0.1 s
    assert 0.0 < out["streams"] <= out["since"] + 0.05
    assert out["later"] == out["closed"] >= out["streams"]


# -- over a real server ---------------------------------------------------------------------------

def make_app(data_dir: Path, config: IngestConfig) -> tuple[FastAPI, SqliteStore]:
    settings = Settings(instance=f"load{os.getpid()}-{next(_ids)}", no_auth=True)
    source = WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", replay_speed=1.0, loop=False)
    store = SqliteStore(data_dir)
    app = create_app(settings=settings, store=store, source=source, keys=None)
    app.state.ingest.config = config
    return app, store


@pytest.fixture
def served(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[str, FastAPI]]:
    config: IngestConfig = getattr(request, "param", IngestConfig(ack_interval_s=0.2))
    app, store = make_app(tmp_path, config)
    with running(app) as addr:
        yield addr, app
    store.close()


def test_a_backlog_is_skipped_to_its_newest_frame_and_the_count_reaches_the_client(
        served: tuple[str, FastAPI]) -> None:
    """A client that sends 300 frames at once (a browser tab that was frozen) gets angle frames
    for some of them, in order, the newest among them; the rest are counted as skipped in its
    acks and in /metrics. Latest wins: nothing queues behind the newest frame."""
    addr, app = served
    figure = stick_figure()
    times = [1.0 + k / 30 for k in range(300)]
    hub = app.state.ingest
    with connect(f"ws://{addr}/ws/ingest") as ws:
        ws.send(json.dumps(RIG_HELLO))
        ready = json.loads(ws.recv(timeout=30))
        assert ready["type"] == "ready", ready
        slot = hub.links[ready["stream"]].slot
        for t in times:
            ws.send(landmark_frame(t, figure))
        got: list[float] = []
        ack: dict[str, Any] = {}
        while not (got and got[-1] == times[-1] and ack.get("frames") == len(times)
                   and ack.get("skipped") == slot.skipped):
            message = ws.recv(timeout=30)
            if isinstance(message, bytes):
                doc = decode_frame(message)
                if doc["type"] == "frame":
                    got.append(doc["t"])
            elif json.loads(message)["type"] == "ack":
                ack = json.loads(message)
        skipped = slot.skipped
        assert skipped + hub.pump.frames == len(times)  # each frame processed or skipped, once
        # admission reads the pump's own clocks: its time on frames, and the backlog's wait
        assert hub.headroom.work_clock is not None and hub.headroom.work_clock() > 0
        assert hub.headroom.wait_probe is not None and hub.headroom.wait_probe(60.0) > 0
    assert got == sorted(got) and set(got) <= set(times) and got[-1] == times[-1]
    assert skipped > 0 and len(got) <= len(times) - skipped
    assert ack["rejected"] == 0
    wait_for(lambda: hub.skipped_closed == skipped, 10, "the closed stream's skipped frames in the hub")


def test_metrics_show_the_ingest_hub(served: tuple[str, FastAPI]) -> None:
    import urllib.request

    addr, _ = served
    with connect(f"ws://{addr}/ws/ingest") as ws:
        ws.send(json.dumps(RIG_HELLO))
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"
        with urllib.request.urlopen(f"http://{addr}/metrics", timeout=10) as r:
            text = r.read().decode()
    for name in ("jointangles_ingest_frames_skipped_total{stream=", "jointangles_ingest_loop_lag_ms",
                 "jointangles_ingest_refused_at_capacity_total", "jointangles_ingest_busy"):
        assert name in text, name


TIGHT = IngestConfig(ack_interval_s=0.2, min_ingest_streams=1,
                     headroom=HeadroomConfig(max_busy=1e-9, max_lag_ms=1e6, max_wait_ms=1e6))


@pytest.mark.parametrize("served", [TIGHT], indirect=True)
def test_without_headroom_a_new_stream_is_refused_at_capacity_and_the_first_keeps_going(
        served: tuple[str, FastAPI]) -> None:
    """Beyond ``min_ingest_streams`` a stream is admitted only with headroom: here none (any CPU
    use is over the limit), so the second is closed with 1013 and a reason; the first goes on."""
    addr, app = served
    figure = stick_figure()
    with connect(f"ws://{addr}/ws/ingest") as first:
        first.send(json.dumps(RIG_HELLO))
        assert json.loads(first.recv(timeout=30))["type"] == "ready"
        wait_for(lambda: app.state.ingest.headroom.busy() is not None, 10, "the headroom sampler")
        with connect(f"ws://{addr}/ws/ingest") as second:
            error = next_text(second, "error")
            code, reason = closed_with(second)
        assert code == 1013 and "at capacity" in reason and "busy" in reason, (code, reason)
        assert "at capacity" in error["reason"] and error["seq"] is None
        assert app.state.ingest.headroom.refused == 1
        first.send(landmark_frame(1.0, figure))
        while True:
            message = first.recv(timeout=10)
            if isinstance(message, bytes) and decode_frame(message)["type"] == "frame":
                break


FLOOR = IngestConfig(ack_interval_s=0.2,
                     headroom=HeadroomConfig(max_own=1e-6, max_lag_ms=1e6, max_wait_ms=1e6))


@pytest.mark.parametrize("served", [FLOOR], indirect=True)
def test_below_the_minimum_a_stream_is_refused_once_the_open_streams_own_price_fills_the_core(
        served: tuple[str, FastAPI]) -> None:
    """Below ``min_ingest_streams`` (8) only the streams' own measured price refuses: the first is
    admitted, and once its frames have priced it (any price is over this ceiling) the second is
    closed with 1013, the reason giving the price; the first goes on."""
    addr, app = served
    hub = app.state.ingest
    figure = stick_figure()
    with connect(f"ws://{addr}/ws/ingest") as first:
        first.send(json.dumps(RIG_HELLO))
        assert json.loads(first.recv(timeout=30))["type"] == "ready"
        k = 0

        def priced() -> bool:
            nonlocal k
            first.send(landmark_frame(1.0 + k / 30, figure))
            k += 1
            return hub.headroom.stream_price() is not None

        wait_for(priced, 20, "the first stream's price")
        with connect(f"ws://{addr}/ws/ingest") as second:
            error = next_text(second, "error")
            code, reason = closed_with(second)
        assert code == 1013 and "1 streams at" in reason and "with this stream" in reason, (code, reason)
        assert "at capacity" in error["reason"] and error["seq"] is None
        assert hub.headroom.refused == 1 and hub.pump.steady_work_s() > 0
        first.send(landmark_frame(1.0 + k / 30, figure))
        while True:
            message = first.recv(timeout=10)
            if isinstance(message, bytes) and decode_frame(message)["type"] == "frame":
                break


# -- units ------------------------------------------------------------------------------------

class FakeClocks:
    """Test double for the headroom's clocks: the loop's time (``record``'s and ``verdict``'s
    ``now``), the CPU (``time.process_time``), the pump's work (``FramePump.work_s``) and its
    steady clocks (``steady_work_s``, ``steady_streams_s``), advanced by the test at a set busy
    fraction, work rate, started streams and price per started stream."""

    def __init__(self) -> None:
        self.now = self.cpu_s = self.work_s = self.steady_work_s = self.steady_streams_s = 0.0

    def cpu(self) -> float:
        return self.cpu_s

    def work(self) -> float:
        return self.work_s

    def steady_work(self) -> float:
        return self.steady_work_s

    def steady_streams(self) -> float:
        return self.steady_streams_s

    def run(self, room: Headroom, seconds: float, busy: float, work: float, *, started: int = 0,
            price: float = 0.0, lag_ms: float = 0.0) -> None:
        """``seconds`` of samples, every ``interval_s``, at ``busy`` of a core and ``work`` s/s,
        with ``started`` streams past their start-up at ``price`` of a core each."""
        step = room.config.interval_s
        for _ in range(round(seconds / step)):
            self.now += step
            self.cpu_s += busy * step
            self.work_s += work * step
            self.steady_work_s += started * price * step
            self.steady_streams_s += started * step
            room.record(self.now, lag_ms)


def _admitted(room: Headroom, clocks: FakeClocks, streams: int, tries: int) -> list[str | None]:
    return [room.verdict(streams, now=clocks.now) for _ in range(tries)]


def test_headroom_projects_the_streams_admitted_before_their_load_shows() -> None:
    """Priced at the average (no work clock): 10 streams at 50 % busy cost 5 % each, so room for
    6 more under 82 %, not for 8 at once (busy alone, 50 % + 5 %, would admit them all); once the
    window has moved past them their share is in ``busy`` and no longer projected."""
    clocks = FakeClocks()
    room = Headroom(HeadroomConfig(max_busy=0.82, window_s=1.0, interval_s=0.05), cpu_clock=clocks.cpu)
    clocks.run(room, 1.0, busy=0.5, work=0.0)
    assert room.cost(10) == pytest.approx(0.05) and room.cost(0) == room.config.default_cost
    verdicts = _admitted(room, clocks, 10, 8)
    assert [v is None for v in verdicts] == [True] * 6 + [False] * 2, verdicts
    assert all(v is not None and "busy" in v and "limit 82 %" in v for v in verdicts[6:])
    assert room.refused == 2
    clocks.run(room, 1.1, busy=0.5, work=0.0)  # (their load not in busy: the test holds it at 50 %)
    assert room.verdict(10, now=clocks.now) is None


def test_headroom_prices_a_stream_at_the_pumps_marginal_cost() -> None:
    """10 streams at 50 % busy of which the pump's frames take 6 % (0.4 of a core is the replica's
    base load): a stream costs 1.5 x 0.6 % = 0.9 %, not the average 5 %, so 46 fit under 92 %
    (0.5 + 46 x 0.009 = 0.914) where the average would admit 8; the price never exceeds the
    average, and before the pump has timed a frame it is the average."""
    cfg = HeadroomConfig(max_busy=0.92, overhead=1.5)
    clocks, other = FakeClocks(), FakeClocks()
    marginal = Headroom(cfg, cpu_clock=clocks.cpu, work_clock=clocks.work)
    average = Headroom(cfg, cpu_clock=other.cpu)
    clocks.run(marginal, 1.0, busy=0.5, work=0.06)
    other.run(average, 1.0, busy=0.5, work=0.06)
    assert marginal.work() == pytest.approx(0.06) and average.work() is None
    assert marginal.cost(10) == pytest.approx(0.009) and average.cost(10) == pytest.approx(0.05)
    assert sum(v is None for v in _admitted(marginal, clocks, 10, 60)) == 46
    assert sum(v is None for v in _admitted(average, other, 10, 60)) == 8

    heavy = Headroom(cfg, cpu_clock=clocks.cpu, work_clock=clocks.work)  # the pump takes it all
    clocks.run(heavy, 1.0, busy=0.5, work=0.5)
    assert heavy.cost(10) == pytest.approx(0.05)  # 1.5 x 5 % capped at the average
    idle = Headroom(cfg, cpu_clock=clocks.cpu, work_clock=clocks.work)  # streams open, no frame yet
    clocks.run(idle, 1.0, busy=0.2, work=0.0)
    assert idle.cost(4) == pytest.approx(0.05) and idle.cost(0) == cfg.default_cost


def test_headroom_prices_a_frame_beyond_the_rounds_fixed_parts() -> None:
    """Rounds of 2-8 frames that cost 0.6 ms each plus 0.1 ms a frame (the rig's and the
    extraction's calls, then their per-frame part): the average frame costs 0.22 ms, a frame
    more 0.1 ms, so the pump's part of a stream's price is 0.1 / 0.22 of the average's, and a
    stream costs (1.5 - 1 + 0.45) x work / streams; rounds all of one size, or too few of them,
    give the average (ratio 1), and the ratio never falls under ``min_ratio``."""
    cfg = HeadroomConfig(max_busy=0.85, overhead=1.5)
    sizes = [2, 3, 4, 5, 6, 7, 8] * 5
    rounds = [(n, 0.0006 + 0.0001 * n) for n in sizes]
    clocks = FakeClocks()
    room = Headroom(cfg, cpu_clock=clocks.cpu, work_clock=clocks.work, round_probe=lambda window: rounds)
    plain = Headroom(cfg, cpu_clock=clocks.cpu, work_clock=clocks.work)
    clocks.run(room, 1.0, busy=0.4, work=0.1)
    average = sum(w for _, w in rounds) / sum(sizes)
    assert average == pytest.approx(0.00022)
    assert room.marginal_ratio() == pytest.approx(0.0001 / average)
    assert room.cost(20) == pytest.approx((0.5 + 0.0001 / average) * 0.1 / 20)
    clocks.run(plain, 1.0, busy=0.4, work=0.1)
    assert plain.marginal_ratio() == 1.0 and plain.cost(20) == pytest.approx(1.5 * 0.1 / 20)
    assert (sum(v is None for v in _admitted(room, clocks, 20, 80))
            > sum(v is None for v in _admitted(plain, clocks, 20, 80)))
    for few in ([(4, 0.001)] * 30, rounds[:cfg.min_rounds - 1]):
        assert Headroom(cfg, round_probe=lambda window, few=few: few).marginal_ratio() == 1.0
    flat = [(n, 0.001) for n in sizes]  # a round costs the same whatever its size
    assert Headroom(cfg, round_probe=lambda window: flat).marginal_ratio() == cfg.min_ratio


def _own_room(config: HeadroomConfig, clocks: FakeClocks) -> Headroom:
    return Headroom(config, cpu_clock=clocks.cpu, work_clock=clocks.work, wait_probe=lambda window: 0.0,
                    steady_work_clock=clocks.steady_work, steady_streams_clock=clocks.steady_streams)


def test_the_first_streams_are_refused_once_their_own_price_would_fill_the_core() -> None:
    """``own_verdict`` (below ``min_ingest_streams``): 3 body-model fit streams at 14 % of a core
    each; a 5th (4 open) fits under 75 % (70 %), a 6th (5 open, 84 %) does not, even though the
    process reads only 50 % busy; a stream that starts without a price (under 0.1 stream-seconds
    in the window) counts at ``unpriced_cost`` (the fit's 15 %: at most 5 start unmeasured), and
    the first always is admitted."""
    cfg = HeadroomConfig(max_busy=0.85, max_own=0.75)
    clocks = FakeClocks()
    room = _own_room(cfg, clocks)
    clocks.run(room, 0.3, busy=0.5, work=0.4, started=0)
    assert room.stream_price() is None  # not priced yet: a burst of streams counts at 15 % each
    assert [room.own_verdict(n, now=clocks.now) is None for n in range(7)] == [True] * 5 + [False] * 2
    reason = room.own_verdict(5, now=clocks.now)
    assert reason is not None and "5 streams at 15 % of a core each until one is measured" in reason, reason
    room.refused = 0
    clocks.run(room, 1.0, busy=0.5, work=0.45, started=3, price=0.14)
    assert room.stream_price() == pytest.approx(0.14)
    assert room.own_verdict(4, now=clocks.now) is None
    reason = room.own_verdict(5, now=clocks.now)
    assert reason is not None and "5 streams at 14 %" in reason and "84 % with this stream" in reason, reason
    assert "limit 75 %" in reason and room.refused == 1
    assert room.own_verdict(0, now=clocks.now) is None and room.refused == 1


def test_a_process_busy_for_other_reasons_still_admits_the_first_streams() -> None:
    """Another replica in the same process (or a start-up, a garbage collection) shows in ``busy``
    and the loop's lag, which refuse the full verdict; the first streams are priced by this hub's
    own pump only (rig streams, 1 % of a core each), so they are admitted."""
    clocks = FakeClocks()
    room = _own_room(HeadroomConfig(max_busy=0.85, max_own=0.75, max_lag_ms=50), clocks)
    clocks.run(room, 1.0, busy=0.98, work=0.02, started=2, price=0.01, lag_ms=120.0)
    assert room.verdict(2, now=clocks.now) is not None  # lag and busy: beyond the minimum, refused
    assert [room.own_verdict(n, now=clocks.now) for n in range(8)] == [None] * 8
    assert room.refused == 1


def test_headroom_refuses_while_frames_wait_too_long_in_the_server() -> None:
    """With CPU to spare, a stream is still refused while the pump's frames wait longer than
    ``max_wait_ms`` (a shared or slower core), and admitted again once they do not."""
    clocks = FakeClocks()
    waits = {"s": 0.12}
    room = Headroom(HeadroomConfig(max_busy=0.9, max_wait_ms=80), cpu_clock=clocks.cpu,
                    work_clock=clocks.work, wait_probe=lambda window: waits["s"])
    clocks.run(room, 1.0, busy=0.3, work=0.1)
    reason = room.verdict(20, now=clocks.now)
    assert reason is not None and "wait 120 ms" in reason and "limit 80 ms" in reason
    waits["s"] = 0.05
    assert room.verdict(20, now=clocks.now) is None and room.refused == 1


def test_headroom_refuses_while_the_loop_lags() -> None:
    async def scenario() -> str | None:
        room = Headroom(HeadroomConfig(max_lag_ms=20, interval_s=0.01, window_s=0.5))
        room.start()
        await asyncio.sleep(0.05)
        time.sleep(0.1)  # the loop blocked for 100 ms
        await asyncio.sleep(0.05)
        return room.verdict(50)

    reason = in_thread(scenario())
    assert reason is not None and "lags" in reason


def test_broadcaster_cancel_ends_a_task_that_swallowed_its_cancellation() -> None:
    """What ``asyncio.wait_for`` does on Python 3.11 when its awaitable completes as the cancel
    lands: the task runs on. ``Broadcaster.cancel`` cancels again until the task has ended."""
    async def scenario() -> tuple[bool, float]:
        async def stubborn() -> None:
            with contextlib.suppress(asyncio.CancelledError):  # swallowed, as wait_for does
                await asyncio.sleep(60)
            await asyncio.sleep(60)

        task = asyncio.create_task(stubborn())
        await asyncio.sleep(0.01)
        loop = asyncio.get_running_loop()
        start = loop.time()
        await asyncio.wait_for(Broadcaster.cancel(task), 20)
        return task.done(), loop.time() - start

    done, took = in_thread(scenario())
    assert done and took < 20


def test_frames_are_skipped_only_under_a_backlog_not_at_a_real_time_pace(served: tuple[str, FastAPI]) -> None:
    """Sent at 30 Hz (one at a time, waiting for its angle frame), every frame is processed."""
    addr, _ = served
    figure = stick_figure()
    with connect(f"ws://{addr}/ws/ingest") as ws:
        ws.send(json.dumps(RIG_HELLO))
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"
        got = []
        for k in range(20):
            ws.send(landmark_frame(1.0 + k / 30, figure))
            while True:
                message = ws.recv(timeout=10)
                if isinstance(message, bytes) and (doc := decode_frame(message))["type"] == "frame":
                    got.append(doc["t"])
                    break
        assert got == [1.0 + k / 30 for k in range(20)]
        ws.send(msgpack.packb({"t": 5.0, "world": None}))
