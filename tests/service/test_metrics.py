"""``GET /metrics`` is valid Prometheus text with several live streams: each family once (one HELP
and TYPE), every stream's samples in it under its own ``stream`` label, read by prometheus_client's
own parser."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np
from prometheus_client.parser import text_string_to_metric_families
from websockets.sync.client import connect

from core.io.recording import load_recording
from service.capture.worker import WorkerConfig
from service.server.app import create_app
from service.server.settings import Settings
from service.store import SqliteStore
from tests.service.serving import running

SQUAT = Path(__file__).resolve().parents[2] / "examples" / "squat_soma.npz"
STREAM_FAMILIES = ("stream_frames", "stream_ring_missed", "stream_processing_ms", "stream_clients",
                   "stream_send_drops", "stream_queue_depth_max", "stream_clients_closed_slow")


def test_metrics_parse_with_two_streams_each_family_once(store: SqliteStore) -> None:
    rec = load_recording(SQUAT)
    app = create_app(settings=Settings(instance=f"met{os.getpid()}", no_auth=True), store=store,
                     source=WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", loop=True))
    hello = {"type": "hello", "protocol": 1, "kind": "rotations", "table": "soma_gemx", "stream": "squat",
             "segments": list(rec.segments), "rest": np.asarray(rec.rest).tolist()}
    with running(app) as addr, httpx.Client(base_url=f"http://{addr}") as http, \
            connect(f"ws://{addr}/ws/ingest") as ws:
        ws.send(json.dumps(hello))
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"
        for k in range(5):
            ws.send(msgpack.packb({"t": float(rec.t[k]), "R": rec.R[k].astype("<f4").tobytes()}))
        deadline = time.monotonic() + 30
        streams = app.state.runtime.streams
        while not (streams["squat"].frames_in >= 5 and streams["live"].frames_in > 0):
            assert time.monotonic() < deadline, "both streams should have frames"
            time.sleep(0.05)
        response = http.get("/metrics")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    families = list(text_string_to_metric_families(response.text))
    names = [f.name for f in families]
    assert len(names) == len(set(names)), f"a family repeated: {sorted(names)}"
    by_name = {f.name.removeprefix("jointangles_"): f for f in families}
    for name in STREAM_FAMILIES:
        labelled = {s.labels["stream"] for s in by_name[name].samples}
        assert labelled == {"live", "squat"}, f"{name}: {labelled}"
    frames = {s.labels["stream"]: s.value for s in by_name["stream_frames"].samples}
    assert by_name["stream_frames"].type == "counter" and frames["squat"] == 5 and frames["live"] > 0
    quantiles = {(s.labels["stream"], s.labels["quantile"]) for s in by_name["stream_processing_ms"].samples}
    assert quantiles == {(sid, q) for sid in ("live", "squat") for q in ("0.5", "0.99")}
    assert {"worker_frames_in", "worker_frames_out", "worker_frames_dropped", "worker_restarts",
            "estimator_ms"} <= set(by_name)
    assert [s.name for s in by_name["worker_frames_out"].samples] == ["jointangles_worker_frames_out_total"]
