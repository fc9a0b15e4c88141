"""Cross-replica vs same-replica delivery: what the Redis hop adds to a viewer's latency.

    .venv/bin/python bench/replicas.py [--streams 50] [--rate 30] [--seconds 20] [--warmup 5]
                                       [--server-core 0] [--client-core 1] [--repeat 1]
                                       [--baseline DIR] [--probe]

In one run, on this machine:

1. a throwaway ``redis-server`` (no persistence) and two replicas, ``python -m service serve
   --source none --no-auth --redis ...`` (A and B, each its own data directory), all three
   pinned to ``--server-core``;
2. this process, pinned to ``--client-core``, opens ``--streams`` rotation ingest connections to
   A (``/ws/ingest``, the squat recording's SOMA rotations, looping), each sending ``--rate``
   frames a second on an absolute schedule, and for every stream one viewer on A (same replica)
   and one on B (``/ws/streams/<id>`` relayed through Redis);
3. after ``--warmup`` s it records, for ``--seconds`` s, each frame's receive wall time minus the
   ``sent_ms`` that A stamped when it encoded the frame (same machine, same clock; ``sent_ms`` is
   whole milliseconds, truncated: both paths read up to 1 ms high alike).

Reported: p50/p99 latency of each path over all frames received, the per-frame difference
(cross minus same, paired by stream and seq: the Redis hop and B's relay, which is what a
viewer on another replica pays), the ratio of the p99s, frames delivered on each path, and the
CPU (fraction of one core, utime + stime from /proc) of A, B and Redis over the window, plus
the load average (the machine may be shared: compare the two paths of one run, not runs).

Also reported, "ingest send -> viewer": each frame's receive wall time minus the time this process
sent the ingest message it came from (paired by stream and the message's ``t``), on both paths:
what a patient's frame waits in all, A's ingest pump and its rounds included. ``sent_ms`` is
stamped when A encodes the frame, so work that A does before it, such as Redis or B running on
A's core in the middle of a round, shows here and not in the latencies above.

``--probe``: a third subscriber, a process of its own on ``--client-core`` subscribed to every
frame channel in Redis itself, stamps when each frame leaves Redis; the added latency is then
split in two, paired by stream and seq: "A -> Redis" (probe minus same-replica viewer: A's
publisher and Redis, against A's direct send to its own viewer) and "Redis -> B's viewer" (cross
minus probe: B's relay, its broadcaster and the socket to the viewer).

``--slice-us N``: in the "after" runs (all runs without ``--baseline``; ``--baseline`` naming
this same checkout then compares the slice alone), Redis and the replicas ask the kernel for an
N us scheduler slice
(EEVDF's per-task slice, Linux 6.6+; x86-64): a shorter slice lets a woken Redis or B preempt
A on the shared core sooner.

``--baseline DIR`` (another checkout of the project, e.g. ``git worktree add /tmp/base HEAD~3``):
each repetition measures the baseline's replicas ("before") and then this checkout's ("after"),
so a change is compared with what it changed under the same load; a table of all runs ends it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
from websockets.asyncio.client import ClientConnection, connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.io.recording import load_recording  # noqa: E402

SQUAT = ROOT / "examples" / "squat_soma.npz"
REC = load_recording(SQUAT)
R32 = REC.R.astype("<f4")
HELLO = {"type": "hello", "protocol": 1, "kind": "rotations", "skeleton": "soma", "table": "soma_gemx",
         "segments": list(REC.segments), "rest": np.asarray(REC.rest).tolist(), "up": None,
         "estimator": "bench-replicas"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` (all its threads), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextmanager
def servers(core: int, tree: Path = ROOT, nice: int = 0,
            slice_us: int = 0) -> Iterator[tuple[str, str, dict[str, int], str]]:
    """Redis and replicas A and B (the service of checkout ``tree``) pinned to ``core``: (A's
    address, B's address, pids by name, Redis's URL); ``slice_us``: their scheduler slice."""
    redis_port, port_a, port_b = free_port(), free_port(), free_port()
    url = f"redis://127.0.0.1:{redis_port}"
    pin = ["taskset", "-c", str(core), *(["nice", "-n", str(nice)] if nice else [])]
    procs: dict[str, subprocess.Popen[bytes]] = {}
    env = {k: v for k, v in os.environ.items() if not k.startswith("JOINTANGLES_")}
    env["PYTHONPATH"] = str(tree)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            procs["redis"] = subprocess.Popen([*pin, shutil.which("redis-server") or "redis-server", "--port",
                                               str(redis_port), "--bind", "127.0.0.1", "--save", "",
                                               "--appendonly", "no"], stdout=subprocess.DEVNULL)
            for name, port in (("A", port_a), ("B", port_b)):
                procs[name] = subprocess.Popen(
                    [*pin, sys.executable, "-m", "service", "serve", "--port", str(port), "--no-auth",
                     "--source", "none", "--redis", url, "--redis-prefix", "bench:", "--instance",
                     f"bench{name}{os.getpid()}", "--data-dir", f"{tmp}/{name}", "--log-level", "warning",
                     "--max-camera-streams", "0"], cwd=tree, env=env, stdout=subprocess.DEVNULL)
            for port in (port_a, port_b):
                _wait_health(f"http://127.0.0.1:{port}")
            if slice_us:
                for proc in procs.values():
                    set_slice(proc.pid, slice_us, nice)
            yield f"127.0.0.1:{port_a}", f"127.0.0.1:{port_b}", {n: p.pid for n, p in procs.items()}, url
        finally:
            for proc in reversed(procs.values()):  # the replicas first, then Redis
                proc.terminate()
            for proc in reversed(procs.values()):
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()


def set_slice(pid: int, slice_us: int, nice: int) -> None:
    """Every thread of ``pid`` asks the kernel (EEVDF, Linux 6.6+) for a ``slice_us`` scheduler
    slice (``sched_setattr``'s ``sched_runtime`` under SCHED_OTHER; ``nice`` kept)."""
    import ctypes
    import struct

    libc = ctypes.CDLL(None, use_errno=True)
    attr = struct.pack("IIQiIQQQII", 56, 0, 0, nice, 0, slice_us * 1000, 0, 0, 0, 1024)
    for tid in os.listdir(f"/proc/{pid}/task"):
        if libc.syscall(314, int(tid), ctypes.create_string_buffer(attr, 56), 0) != 0:  # x86-64 sched_setattr
            raise OSError(ctypes.get_errno(), f"sched_setattr of thread {tid} of {pid}")


def _wait_health(base: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/health", timeout=5).json()["status"] == "ok":
                return
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    raise RuntimeError(f"{base} did not become healthy")


@dataclass
class Run:
    rate: float
    window: tuple[float, float] = (0.0, 0.0)  # wall ms
    received: dict[str, dict[tuple[int, int], float]] = field(
        default_factory=lambda: {"same": {}, "cross": {}})  # path -> (stream, seq) -> latency ms
    refused: int = 0
    sent: int = 0
    closed: dict[str, list[int | None]] = field(default_factory=lambda: {"same": [], "cross": []})
    sent_at: dict[tuple[int, int], float] = field(default_factory=dict)  # (stream, k) -> wall ms sent
    e2e: dict[str, dict[tuple[int, int], float]] = field(
        default_factory=lambda: {"same": {}, "cross": {}})  # path -> (stream, k) -> receive minus sent


async def ingest(addr: str, i: int, run: Run, stop: asyncio.Event) -> None:
    """Stream ``i``: a rotation ingest connection sending ``run.rate`` frames a second."""
    async with connect(f"ws://{addr}/ws/ingest", max_size=1 << 20, compression=None) as ws:
        await ws.send(json.dumps(HELLO | {"stream": f"bench-{i}"}))
        ready = json.loads(await ws.recv())
        if ready.get("type") != "ready":
            run.refused += 1
            return
        drain = asyncio.create_task(_drain(ws))
        period, start, k = 1.0 / run.rate, time.monotonic() + 0.001 * i, 0
        try:
            while not stop.is_set():
                delay = start + k * period - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                j = k % REC.n_frames
                frame = {"t": k * period, "R": R32[j].tobytes(), "root": None}
                run.sent_at[(i, k)] = time.time_ns() / 1e6
                await ws.send(msgpack.packb(frame, use_bin_type=True))
                if run.window[0] <= time.time_ns() / 1e6 <= run.window[1]:
                    run.sent += 1
                k += 1
        finally:
            drain.cancel()


async def _drain(ws: ClientConnection) -> None:
    async for _ in ws:
        pass


async def view(addr: str, i: int, path: str, run: Run, stop: asyncio.Event) -> None:
    """A viewer of stream ``i``: records (stream, seq) -> receive minus sent, in ms."""
    got, e2e, rate = run.received[path], run.e2e[path], run.rate
    for _ in range(200):  # the stream may not be listed on B yet
        try:
            async with connect(f"ws://{addr}/ws/streams/bench-{i}", max_size=1 << 20, compression=None) as ws:
                async for message in ws:
                    now = time.time_ns() / 1e6
                    if stop.is_set():
                        return
                    if isinstance(message, bytes) and run.window[0] <= now <= run.window[1]:
                        doc = msgpack.unpackb(message, raw=False)
                        got[(i, doc["seq"])] = now - doc["sent_ms"]
                        sent = run.sent_at.get((i, round(doc["t"] * rate)))
                        if sent is not None:
                            e2e[(i, doc["seq"])] = now - sent
                run.closed[path].append(ws.close_code)  # closed by the server (1013: too slow)
            return
        except Exception:  # refused before it was registered: try again shortly
            await asyncio.sleep(0.1)


async def load(addr_a: str, addr_b: str, streams: int, rate: float, warmup: float, seconds: float,
               pids: dict[str, int]) -> tuple[dict[str, Any], Run]:
    run, stop = Run(rate=rate), asyncio.Event()
    tasks = [asyncio.create_task(ingest(addr_a, i, run, stop)) for i in range(streams)]
    await asyncio.sleep(1.0)
    tasks += [asyncio.create_task(view(addr_a, i, "same", run, stop)) for i in range(streams)]
    tasks += [asyncio.create_task(view(addr_b, i, "cross", run, stop)) for i in range(streams)]
    await asyncio.sleep(warmup)
    now = time.time_ns() / 1e6
    run.window = (now, now + seconds * 1000)
    cpu0 = {n: cpu_s(p) for n, p in pids.items()}
    t0 = time.monotonic()
    await asyncio.sleep(seconds)
    cpu = {n: (cpu_s(p) - cpu0[n]) / (time.monotonic() - t0) for n, p in pids.items()}
    stop.set()
    await asyncio.sleep(0.5)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    return summary(run, streams, seconds, cpu), run


def summary(run: Run, streams: int, seconds: float, cpu: dict[str, float]) -> dict[str, Any]:
    same, cross = run.received["same"], run.received["cross"]
    both = sorted(set(same) & set(cross))
    added = np.array([cross[k] - same[k] for k in both]) if both else np.array([np.nan])

    def pct(values: Any, q: float) -> float:
        return float(np.percentile(np.asarray(list(values)), q)) if len(values) else float("nan")

    expected = streams * run.rate * seconds
    return {"streams": streams, "rate_hz": run.rate, "refused": run.refused, "sent": run.sent / expected,
            "same_p50_ms": pct(same.values(), 50), "same_p99_ms": pct(same.values(), 99),
            "cross_p50_ms": pct(cross.values(), 50), "cross_p99_ms": pct(cross.values(), 99),
            "added_p50_ms": float(np.percentile(added, 50)), "added_p99_ms": float(np.percentile(added, 99)),
            "p99_ratio": pct(cross.values(), 99) / pct(same.values(), 99),
            **{f"e2e_{path}_p{q}_ms": pct(run.e2e[path].values(), q)
               for path in ("same", "cross") for q in (50, 99)},
            "delivered_same": len(same) / expected, "delivered_cross": len(cross) / expected,
            "viewers_closed": {k: v for k, v in run.closed.items() if v},
            "cpu": {n: round(v, 3) for n, v in cpu.items()}, "loadavg": os.getloadavg()}


def probe_child(url: str, out: Path) -> None:
    """``--probe``'s subscriber (its own process): (stream, seq) -> receive minus sent, in ms, of
    every frame on the bench's channels, written to ``out`` as JSON when it is terminated."""
    import signal

    import redis

    got: dict[str, float] = {}
    stop = False

    def terminate(*_: Any) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, terminate)
    pubsub = redis.Redis.from_url(url).pubsub(ignore_subscribe_messages=True)
    pubsub.psubscribe("bench:frames:*")
    print("ready", flush=True)  # the load starts once the handler is in place and it is subscribed
    try:
        while not stop:
            message = pubsub.get_message(timeout=0.2)
            if message is None or message["type"] != "pmessage" or message["data"][:1] != b"f":
                continue
            now = time.time_ns() / 1e6
            doc = msgpack.unpackb(message["data"][1:], raw=False)
            stream = message["channel"].decode().rsplit("bench-", 1)[1]
            got[f"{stream},{doc['seq']}"] = now - doc["sent_ms"]
    finally:
        out.write_text(json.dumps(got))


def split(run: Run, probe: dict[tuple[int, int], float]) -> dict[str, float]:
    """``--probe``'s halves of the added latency, p50/p99 over the frames all three saw."""
    same, cross = run.received["same"], run.received["cross"]
    keys = sorted(set(same) & set(cross) & set(probe))
    if not keys:
        return {}
    to_redis = np.array([probe[k] - same[k] for k in keys])
    to_b = np.array([cross[k] - probe[k] for k in keys])
    return {"a_to_redis_p50_ms": float(np.percentile(to_redis, 50)),
            "a_to_redis_p99_ms": float(np.percentile(to_redis, 99)),
            "redis_to_b_p50_ms": float(np.percentile(to_b, 50)),
            "redis_to_b_p99_ms": float(np.percentile(to_b, 99)), "probed": len(keys)}


def measure(args: argparse.Namespace, tree: Path, slice_us: int = 0) -> dict[str, Any]:
    """One run with the replicas of checkout ``tree``."""
    with servers(args.server_core, tree, args.nice, slice_us) as (addr_a, addr_b, pids, url), \
            tempfile.TemporaryDirectory() as tmp:
        probe = None
        if args.probe:
            niced = ["nice", "-n", str(args.nice)] if args.nice else []
            pin = ["taskset", "-c", str(args.client_core), *niced, sys.executable, __file__]
            probe = subprocess.Popen([*pin, "--probe-child", url, f"{tmp}/probe.json"],
                                     stdout=subprocess.PIPE)
            assert probe.stdout is not None
            if probe.stdout.readline() != b"ready\n":
                raise RuntimeError(f"the probe did not start (exit status {probe.wait(30)})")
        os.sched_setaffinity(0, {args.client_core})
        if args.nice:
            os.setpriority(os.PRIO_PROCESS, 0, args.nice)
        try:
            import uvloop

            runner: Any = uvloop.run
        except ImportError:
            runner = asyncio.run
        result: dict[str, Any]
        result, run = runner(load(addr_a, addr_b, args.streams, args.rate, args.warmup, args.seconds, pids))
        if probe is not None:
            probe.terminate()
            result["probe_rc"] = probe.wait(30)
            written = Path(f"{tmp}/probe.json")
            seen = json.loads(written.read_text()) if written.exists() else {}
            result |= split(run, {(int(k.split(",")[0]), int(k.split(",")[1])): v for k, v in seen.items()})
    return result


def line(label: str, r: dict[str, Any]) -> str:
    """One markdown row of run ``r``."""
    cpu = r["cpu"]
    pair = "{:.1f} / {:.1f}".format
    return (f"| {label} | {r['streams']} x {r['rate_hz']:g} | {pair(r['same_p50_ms'], r['same_p99_ms'])} | "
            f"{pair(r['cross_p50_ms'], r['cross_p99_ms'])} | {pair(r['added_p50_ms'], r['added_p99_ms'])} | "
            f"{r['p99_ratio']:.2f} | {r['delivered_same']:.0%} / {r['delivered_cross']:.0%} | "
            f"{cpu.get('A', 0):.2f} / {cpu.get('B', 0):.2f} / {cpu.get('redis', 0):.2f} | "
            f"{r['loadavg'][0]:.1f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--streams", type=int, default=50)
    p.add_argument("--rate", type=float, default=30.0)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--warmup", type=float, default=5.0)
    p.add_argument("--server-core", type=int, default=0)
    p.add_argument("--client-core", type=int, default=1)
    p.add_argument("--slice-us", type=int, default=0,
                   help="scheduler slice of Redis and the replicas, e.g. 100, in the 'after' runs only "
                        "(module doc); 0: the kernel's default")
    p.add_argument("--nice", type=int, default=0,
                   help="niceness of Redis, the replicas and the load (e.g. -10 as root, on a machine shared "
                        "with other work; both checkouts alike)")
    p.add_argument("--repeat", type=int, default=1, help="runs (of each checkout, alternated)")
    p.add_argument("--baseline", type=Path,
                   help="another checkout, measured before this one in each repetition")
    p.add_argument("--json", type=Path, help="write every run's figures here")
    p.add_argument("--probe", action="store_true",
                   help="split the added latency at Redis with a subscriber of its own (module doc)")
    p.add_argument("--probe-child", nargs=2, metavar=("URL", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.probe_child:
        probe_child(args.probe_child[0], Path(args.probe_child[1]))
        return
    trees = [("before", args.baseline.resolve()), ("after", ROOT)] if args.baseline else [("this", ROOT)]
    rows: list[tuple[str, dict[str, Any]]] = []
    for _ in range(args.repeat):
        for label, tree in trees:
            result = measure(args, tree, args.slice_us if label == "after" or not args.baseline else 0)
            rows.append((label, result))
            print(json.dumps(result), flush=True)
            print(f"\n{label}: {result['streams']} streams x {result['rate_hz']:g} Hz: same replica p50/p99 "
                  f"{result['same_p50_ms']:.1f}/{result['same_p99_ms']:.1f} ms, across Redis "
                  f"{result['cross_p50_ms']:.1f}/{result['cross_p99_ms']:.1f} ms; added by the hop p50/p99 "
                  f"{result['added_p50_ms']:.1f}/{result['added_p99_ms']:.1f} ms; "
                  f"p99 ratio {result['p99_ratio']:.2f}; "
                  f"delivered {result['delivered_same']:.1%} / {result['delivered_cross']:.1%}", flush=True)
            if "probed" in result:
                print(f"  split at Redis ({result['probed']} frames): A -> Redis p50/p99 "
                      f"{result['a_to_redis_p50_ms']:.2f}/{result['a_to_redis_p99_ms']:.1f} ms, "
                      f"Redis -> B's viewer {result['redis_to_b_p50_ms']:.2f}/"
                      f"{result['redis_to_b_p99_ms']:.1f} ms", flush=True)
            print(f"  ingest send -> viewer p50/p99: same replica {result['e2e_same_p50_ms']:.1f}/"
                  f"{result['e2e_same_p99_ms']:.1f} ms, across Redis {result['e2e_cross_p50_ms']:.1f}/"
                  f"{result['e2e_cross_p99_ms']:.1f} ms", flush=True)
    print("\n| run | streams x Hz | same p50 / p99 | via Redis p50 / p99 | added p50 / p99 | p99 ratio | "
          "delivered | CPU A / B / Redis | load |\n|---|---|---|---|---|---|---|---|---|")
    for label, result in rows:
        print(line(label, result))
    if args.json:
        args.json.write_text(json.dumps([dict(r, run=label) for label, r in rows], indent=1))


if __name__ == "__main__":
    main()
