"""Benchmark: the server's memory while clients that never read stay connected.

    .venv/bin/python bench/stalled_memory.py [--seconds 30] [--stalled 20]

Runs ``python -m service serve`` as production runs it (its own process, the listening socket's
32 KiB send buffer, ``SEND_BUFFER_BYTES`` in service/__main__.py; no auth, loopback, a temporary
data directory) on a 60 frames/s source: ``replay:`` of examples/squat_soma.npz (30 Hz) with its
timestamps halved, written to a temporary .npz (the squats at double speed, looping). Then it
connects ``--stalled`` clients that read the handshake and never read again (SO_RCVBUF 4 KiB)
and one healthy client that reads every frame, and samples the resident memory (VmRSS, MB) of
the server process and of its capture worker every second for ``--seconds``.

Prints the server's RSS series; the server's own counts from ``/metrics`` (stream "live"):
``stream_clients_closed_slow_total``, the clients it closed with 1013 as too slow, and
``stream_clients``, those still connected; the close codes the stalled clients find when they
finally read; and the healthy client's frames against the ``seq`` range the server published
while it listened (a frame missing from that range is counted as missed).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections import Counter
from pathlib import Path

import msgpack
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.io.recording import load_recording, save_recording  # noqa: E402
from tests.service.serving import free_port  # noqa: E402

RECORDING = ROOT / "examples" / "squat_soma.npz"
RATE_HZ = 60.0


def rss_mb(pid: int | None) -> float:
    """VmRSS of ``pid`` in MB; NaN when it is unknown or gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def source_at(rate_hz: float, folder: Path) -> Path:
    """examples/squat_soma.npz re-timed to ``rate_hz`` (same frames, timestamps scaled)."""
    rec = load_recording(RECORDING)
    t = rec.t - rec.t[0]
    scale = (1.0 / rate_hz) / float(t[1] - t[0])
    path = folder / f"squat_soma_{rate_hz:g}hz.npz"
    save_recording(path, dataclasses.replace(rec, t=rec.t[0] + t * scale))
    return path


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as answer:
        return dict(json.load(answer))


def live_counts(port: int) -> dict[str, float]:
    """The server's ``jointangles_stream_*`` samples for stream "live" (Prometheus text)."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as answer:
        text = answer.read().decode()
    out: dict[str, float] = {}
    for line in text.splitlines():
        name, _, value = line.rpartition(" ")
        if line.startswith("jointangles_stream_") and 'stream="live"' in name and "quantile" not in name:
            out[name.split("{", 1)[0].removeprefix("jointangles_")] = float(value)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="how long the stalled clients stay")
    ap.add_argument("--stalled", type=int, default=20, help="clients that never read")
    args = ap.parse_args()
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as connections:
        source = source_at(RATE_HZ, Path(tmp))
        data = Path(tmp) / "data"
        server = subprocess.Popen(
            [sys.executable, "-m", "service", "serve", "--source", f"replay:{source}", "--table", "soma_gemx",
             "--no-auth", "--port", str(port), "--data-dir", str(data), "--instance", f"mem{port}",
             "--log-level", "warning"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 60
            while True:  # up, and frames flow
                try:
                    health = get_json(f"http://127.0.0.1:{port}/health")
                    if health["streams"]["live"]["frames"] > 0:
                        break
                except OSError:
                    pass
                if time.monotonic() > deadline:
                    raise SystemExit("stalled_memory: the service published no frame within 60 s")
                time.sleep(0.2)
            worker_pid = (health.get("worker") or {}).get("pid")
            url = f"ws://127.0.0.1:{port}/ws/live"
            stalled = []
            for _ in range(args.stalled):
                sock = socket.create_connection(("127.0.0.1", port))
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                # max_queue=1: the client's reader stops at the first queued message, so the
                # server's frames pile up in the kernel buffers and then in the server
                stalled.append(connections.enter_context(
                    connect(url, sock=sock, max_queue=1, ping_interval=None, close_timeout=1)))
            seqs: list[int] = []
            stop = threading.Event()

            def healthy() -> None:
                with connect(url) as ws:
                    ws.recv(timeout=30)  # hello
                    while not stop.is_set():
                        msg = ws.recv(timeout=10)
                        if isinstance(msg, bytes):
                            seqs.append(int(msgpack.unpackb(msg)["seq"]))

            reader = threading.Thread(target=healthy, daemon=True)
            reader.start()
            start = time.monotonic()
            samples: list[tuple[int, float]] = []
            worker_mb: list[float] = []
            while time.monotonic() - start < args.seconds:
                samples.append((round(time.monotonic() - start), round(rss_mb(server.pid), 1)))
                worker_mb.append(round(rss_mb(worker_pid), 1))
                time.sleep(1.0)
            stop.set()
            reader.join(15)
            counts = live_counts(port)
            seen: Counter[str] = Counter()
            for ws in stalled:
                try:
                    while True:
                        ws.recv(timeout=0.5)
                except ConnectionClosed as exc:
                    seen[str(exc.rcvd.code) if exc.rcvd is not None else "no close frame"] += 1
                except TimeoutError:
                    seen["open, nothing more to read"] += 1
            first, last = (min(seqs), max(seqs)) if seqs else (0, -1)
            published = last - first + 1
            print("server RSS (MB) by second:", json.dumps(samples))
            print(f"server RSS first {samples[0][1]} MB, peak {max(s[1] for s in samples)} MB, "
                  f"last {samples[-1][1]} MB; worker RSS {worker_mb[0]} -> {worker_mb[-1]} MB")
            print(f"server's count (/metrics, stream live): closed as too slow (1013) "
                  f"{counts.get('stream_clients_closed_slow_total', float('nan')):.0f} of {args.stalled} "
                  f"stalled; clients still connected {counts.get('stream_clients', float('nan')):.0f}")
            print(f"stalled clients' own view when they finally read: {dict(seen)}")
            rate = len(seqs) / args.seconds
            print(f"healthy client: {len(seqs)} frames in {args.seconds:.0f} s ({rate:.1f}/s; source "
                  f"{RATE_HZ:g}/s), {published - len(set(seqs))} missed of the {published} "
                  f"the server published meanwhile (seq {first}..{last})")
        finally:
            server.terminate()
            server.wait(20)


if __name__ == "__main__":
    main()
