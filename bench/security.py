"""Handshake stall: live viewers while wrong secrets for a known key id arrive (issue 12, finding 6).

    .venv/bin/python bench/security.py [--viewers 5] [--flood 30] [--flood-seconds 1] [--repeat 3]

In one run, as bench/fanout.py does it (loopback only, bounded, self-stopping):

1. the service (``create_app``, a real SQLite store in a temporary directory, a replay source of
   ``examples/squat_soma.npz`` at 30 frames/s, uvicorn with uvloop and websockets-sansio) runs in its
   own process pinned to ``--server-core``; it makes two clinician keys and prints them;
2. this process, pinned to ``--client-core``, opens ``--viewers`` JSON viewers of ``/ws/live`` with
   the first key (from 127.0.0.1) and waits ``--warmup`` s;
3. then ``--flood`` handshakes with the second key's id and a wrong secret, spread evenly over
   ``--flood-seconds``, from 127.0.0.2 (one address); halfway through, the second key with its right
   secret connects from 127.0.0.3 (not cached: never used before);
4. it measures until ``--after`` s past the flood.

Reported: per run the largest gap between consecutive frames any viewer received (arrival times on
this process's clock) inside the flood window and its end + 0.5 s, the median gap (the 33 ms of 30 Hz),
how the flood's handshakes ended (refused with HTTP 403, other), the slowest refusal, and how long
the valid key took to open. The target: no gap over 100 ms, every wrong secret refused, the valid
key in. ``PYTHONPATH=<another checkout>`` runs the server of that checkout (e.g. before a change).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RECORDING = ROOT / "examples" / "squat_soma.npz"


def pin(core: int | None) -> bool:
    if core is None or not hasattr(os, "sched_setaffinity") or core not in os.sched_getaffinity(0):
        return False
    os.sched_setaffinity(0, {core})
    return True


def serve(spec: dict[str, Any]) -> None:
    """The server process: pin, make two keys, print ``READY <port> <viewer key> <target key>``, serve."""
    import socket

    import uvicorn

    from service.capture.worker import WorkerConfig
    from service.server.app import create_app
    from service.server.settings import Settings
    from service.store import Role, SqliteStore

    pin(spec["core"])
    store = SqliteStore(Path(spec["data_dir"]))
    viewer = store.create_api_key(name="screen", role=Role.CLINICIAN)[1]
    target = store.create_api_key(name="kiosk", role=Role.CLINICIAN)[1]
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    settings = Settings(instance=f"keys-{os.getpid()}", port=port, data_dir=Path(spec["data_dir"]))
    app = create_app(settings=settings,
                     store=store, source=WorkerConfig(source=f"replay:{RECORDING}", table="soma_gemx",
                                                      replay_speed=1.0, loop=True))
    config = uvicorn.Config(app, loop="uvloop", ws="websockets-sansio", ws_per_message_deflate=False,
                            ws_ping_interval=10.0, ws_ping_timeout=10.0, lifespan="on", log_level="warning",
                            timeout_graceful_shutdown=3)
    server = uvicorn.Server(config)

    async def announce() -> None:
        while not server.started:
            await asyncio.sleep(0.01)
        print(f"READY {port} {viewer} {target}", flush=True)

    async def main() -> None:
        task = asyncio.create_task(announce())
        await server.serve(sockets=[sock])
        task.cancel()

    asyncio.run(main())


def wrong_secret(key: str) -> str:
    prefix, ident, secret = key.split("_", 2)
    return f"{prefix}_{ident}_{('B' if secret[0] == 'A' else 'A') * len(secret)}"


async def load(port: int, viewer_key: str, target: str, args: argparse.Namespace) -> dict[str, Any]:
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    uri = f"ws://127.0.0.1:{port}/ws/live?format=json"
    arrivals: list[list[float]] = [[] for _ in range(args.viewers)]

    async def view(i: int) -> None:
        async with connect(uri, additional_headers={"Authorization": f"Bearer {viewer_key}"},
                           open_timeout=30, compression=None) as ws:
            async for message in ws:
                if json.loads(message)["type"] == "frame":
                    arrivals[i].append(time.monotonic())

    async def attempt(key: str, source: str) -> tuple[str, float]:
        began = time.monotonic()
        try:
            async with connect(uri, additional_headers={"Authorization": f"Bearer {key}"}, open_timeout=30,
                               compression=None, local_addr=(source, 0)) as ws:
                await ws.recv()
                outcome = "open"
        except InvalidStatus as exc:
            outcome = str(exc.response.status_code)
        except Exception as exc:  # reported, not raised: the run goes on
            outcome = type(exc).__name__
        return outcome, time.monotonic() - began

    viewers = [asyncio.create_task(view(i)) for i in range(args.viewers)]
    deadline = time.monotonic() + 30
    while min(len(a) for a in arrivals) < 5:
        if time.monotonic() > deadline:
            raise SystemExit("viewers got no frames within 30 s")
        await asyncio.sleep(0.05)
    await asyncio.sleep(args.warmup)
    bad = wrong_secret(target)
    start = time.monotonic()

    async def later(delay: float, key: str, source: str) -> tuple[str, float]:
        await asyncio.sleep(delay)
        return await attempt(key, source)

    flood = [asyncio.create_task(later(i * args.flood_seconds / args.flood, bad, "127.0.0.2"))
             for i in range(args.flood)]
    valid = asyncio.create_task(later(args.flood_seconds / 2, target, "127.0.0.3"))
    outcomes = await asyncio.gather(*flood)
    valid_outcome = await valid
    end = time.monotonic()
    await asyncio.sleep(args.after)
    for v in viewers:
        v.cancel()
    await asyncio.gather(*viewers, return_exceptions=True)
    gaps = []
    for a in arrivals:
        t = np.array([x for x in a if start <= x <= end + 0.5])
        if t.size >= 2:
            gaps.append(np.diff(t))
    allgaps = np.concatenate(gaps) if gaps else np.array([np.nan])
    return {"max_gap_ms": float(allgaps.max() * 1e3), "median_gap_ms": float(np.median(allgaps) * 1e3),
            "flood_outcomes": {o: sum(1 for x, _ in outcomes if x == o) for o in {x for x, _ in outcomes}},
            "slowest_refusal_ms": max(d for _, d in outcomes) * 1e3,
            "flood_s": end - start, "valid": valid_outcome[0], "valid_ms": valid_outcome[1] * 1e3}


def run_one(args: argparse.Namespace) -> dict[str, Any]:
    path = os.pathsep.join(p for p in (os.environ.get("PYTHONPATH", ""), str(ROOT)) if p)
    env = dict(os.environ, PYTHONPATH=path)
    with tempfile.TemporaryDirectory(prefix="keys-bench-") as data:
        spec = {"core": args.server_core, "data_dir": data}
        srv = subprocess.Popen([sys.executable, __file__, "--role", "server", "--spec", json.dumps(spec)],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
        try:
            assert srv.stdout is not None
            line = srv.stdout.readline().split()
            if not line or line[0] != "READY":
                raise SystemExit("the server did not start")
            return asyncio.run(asyncio.wait_for(load(int(line[1]), line[2], line[3], args), 120))
        finally:
            srv.terminate()
            try:
                srv.wait(20)
            except subprocess.TimeoutExpired:
                srv.kill()
                srv.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--viewers", type=int, default=5)
    ap.add_argument("--flood", type=int, default=30, help="wrong-secret handshakes")
    ap.add_argument("--flood-seconds", type=float, default=1.0)
    ap.add_argument("--warmup", type=float, default=2.0)
    ap.add_argument("--after", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--server-core", type=int, default=0)
    ap.add_argument("--client-core", type=int, default=1)
    ap.add_argument("--role", choices=("server",), help=argparse.SUPPRESS)
    ap.add_argument("--spec", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "server":
        serve(json.loads(args.spec))
        return
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if args.server_core not in cores or args.client_core not in cores or args.server_core == args.client_core:
        print(f"warning: cores {cores}: cannot pin server and load apart; running unpinned", file=sys.stderr)
        args.server_core = args.client_core = None
    pin(args.client_core)
    print(f"server on core {args.server_core}, load on core {args.client_core}; {args.viewers} viewers at "
          f"30 Hz; {args.flood} wrong secrets in {args.flood_seconds:g} s from one address; server from "
          f"{os.environ.get('PYTHONPATH') or ROOT}; load average {os.getloadavg()[0]:.2f}", flush=True)
    for i in range(args.repeat):
        r = run_one(args)
        print(f"run {i + 1}: largest frame gap {r['max_gap_ms']:.0f} ms (median {r['median_gap_ms']:.0f} "
              f"ms); flood {r['flood_outcomes']} over {r['flood_s']:.2f} s, slowest refusal "
              f"{r['slowest_refusal_ms']:.0f} ms; valid key {r['valid']} in {r['valid_ms']:.0f} ms",
              flush=True)


if __name__ == "__main__":
    main()
