"""``GET /metrics``: Prometheus text, read from the runtime at scrape time.

``RuntimeCollector`` yields each family once (one HELP and TYPE line); the worker's families
have no labels, each stream's samples carry ``stream="<id>"`` (the service's own ``live`` and
every ingest or camera stream), and the timing gauges a ``quantile`` label. ``create_app``
registers one collector per app in its own ``CollectorRegistry`` (``app.state.metrics``), never
in the process-global one, so two apps in one process do not collide. ``IngestCollector`` adds the
ingest hub's (``app.state.ingest``) degradation figures: frames skipped per stream (latest wins),
streams refused for want of headroom, the event-loop lag and CPU busy fraction admission reads.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from fastapi import APIRouter, Request, Response
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4, generate_latest
from prometheus_client.registry import Collector, CollectorRegistry

from service.server.ingest.link import IngestHub
from service.server.runtime import Runtime

__all__ = ["IngestCollector", "RuntimeCollector", "metrics_registry", "router"]

router = APIRouter(tags=["service"])
_P = "jointangles_"


class RuntimeCollector(Collector):
    """The worker's counters and every live stream's, as Prometheus families (see module docstring)."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime

    def collect(self) -> Iterator[Metric]:
        rt = self.runtime
        h = None if rt.supervisor is None else rt.supervisor.health()
        r = None if h is None else h.report
        for name, help_, value in (
            ("worker_frames_in", "Frames the source delivered to the worker.", r.frames_in if r else 0),
            ("worker_frames_out", "Frames the worker wrote to the ring.", r.frames_out if r else 0),
            ("worker_frames_dropped", "Frames skipped by the newest-frame policy.", r.dropped if r else 0),
            ("worker_restarts", "Worker restarts.", h.restarts if h else 0),
        ):
            yield CounterMetricFamily(_P + name, help_, value=value)
        est = r.estimate_ms if r and r.estimate_ms else (float("nan"), float("nan"))
        estimator = GaugeMetricFamily(_P + "estimator_ms", "Estimator time per frame over the last 300 "
                                      "frames.", labels=["quantile"])
        estimator.add_metric(["0.5"], est[0])
        estimator.add_metric(["0.99"], est[1])
        yield estimator

        frames = CounterMetricFamily(_P + "stream_frames", "Angle frames produced.", labels=["stream"])
        missed = CounterMetricFamily(_P + "stream_ring_missed", "Frames overwritten before the stream read "
                                     "them.", labels=["stream"])
        processing = GaugeMetricFamily(_P + "stream_processing_ms", "Extraction + encoding per frame "
                                       "(last 600).", labels=["stream", "quantile"])
        clients = GaugeMetricFamily(_P + "stream_clients", "Connected WebSocket clients.", labels=["stream"])
        drops = GaugeMetricFamily(_P + "stream_send_drops", "Frames dropped for the connected clients "
                                  "(latest wins).", labels=["stream"])
        depth = GaugeMetricFamily(_P + "stream_queue_depth_max", "Deepest client queue.", labels=["stream"])
        slow = CounterMetricFamily(_P + "stream_clients_closed_slow", "Clients closed with 1013.",
                                   labels=["stream"])
        for sid, s in list(rt.streams.items()):
            subs = list(s.broadcaster.subscribers)
            proc = np.asarray(s.process_s) * 1e3 if s.process_s else np.array([np.nan])
            frames.add_metric([sid], s.frames_in)
            missed.add_metric([sid], s.missed)
            processing.add_metric([sid, "0.5"], float(np.percentile(proc, 50)))
            processing.add_metric([sid, "0.99"], float(np.percentile(proc, 99)))
            clients.add_metric([sid], len(subs))
            drops.add_metric([sid], sum(sub.stats.dropped for sub in subs))
            depth.add_metric([sid], max((len(sub.queue) for sub in subs), default=0))
            slow.add_metric([sid], s.broadcaster.closed_slow)
        yield from (frames, missed, processing, clients, drops, depth, slow)


class IngestCollector(Collector):
    """The ingest hub's skipped frames, refusals and headroom (see module docstring)."""

    def __init__(self, hub: IngestHub) -> None:
        self.hub = hub

    def collect(self) -> Iterator[Metric]:
        hub = self.hub
        skipped = CounterMetricFamily(_P + "ingest_frames_skipped", "Ingest frames replaced by a newer one "
                                      "before they were processed (latest wins).", labels=["stream"])
        for sid, link in list(hub.links.items()):
            if link.slot is not None:
                skipped.add_metric([sid], link.slot.skipped)
        yield skipped
        yield CounterMetricFamily(_P + "ingest_frames_skipped_closed", "Frames skipped on ingest connections "
                                  "that have closed.", value=hub.skipped_closed)
        yield CounterMetricFamily(_P + "ingest_refused_at_capacity", "Ingest streams refused with 1013 for "
                                  "want of headroom (loop lag or CPU).", value=hub.headroom.refused)
        yield CounterMetricFamily(_P + "ingest_frames_processed", "Ingest frames processed by the pump.",
                                  value=hub.pump.frames)
        yield CounterMetricFamily(_P + "ingest_batches", "Batches the ingest pump processed.",
                                  value=hub.pump.batches)
        yield GaugeMetricFamily(_P + "ingest_loop_lag_ms", "Largest event-loop lag over the last window "
                                "(ms).", value=hub.headroom.lag_ms())
        busy = hub.headroom.busy()
        yield GaugeMetricFamily(_P + "ingest_busy", "Process CPU seconds per second over the last window.",
                                value=float("nan") if busy is None else busy)


def metrics_registry(runtime: Runtime) -> CollectorRegistry:
    """A registry of its own holding ``runtime``'s collector."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(RuntimeCollector(runtime))
    return registry


@router.get("/metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_PLAIN_0_0_4: {}}, "description": "Prometheus text"}})
def metrics(request: Request) -> Response:
    """Prometheus text format (version 0.0.4)."""
    registry: CollectorRegistry = request.app.state.metrics
    text = generate_latest(registry)
    hub: IngestHub | None = getattr(request.app.state, "ingest", None)
    if hub is not None:  # the hub is built after the registry (create_app): collected per scrape
        ingest = CollectorRegistry(auto_describe=False)
        ingest.register(IngestCollector(hub))
        text += generate_latest(ingest)
    return Response(text, media_type=CONTENT_TYPE_PLAIN_0_0_4)
