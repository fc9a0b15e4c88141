"""The ingest pump's server time per landmark frame, in one process, no sockets (``FramePump``).

    .venv/bin/python bench/ingest_pump.py [--streams 100] [--batch 26] [--rounds 300] [--profile FILE]
        [--baseline DIR] [--passes 1] [--nice -19]

``--streams`` rig-path landmark streams (the real MediaPipe world landmarks of bench/ingest.py's
cache, each stream from its own offset in the clip, 30 Hz), each with one viewer whose socket
takes every message at once (a send coroutine that completes without suspending, as a writable
socket's does). Each round offers ``--batch`` streams' next frame (round robin) and runs one
``FramePump._process`` over them, as the pump's task does for a batch. Printed: the wall-clock
microseconds per frame of the whole round and of each stage (``FramePump.stage_s``), and
``decode``: the thread CPU of ``LandmarkDecoder.check`` per message (done before the rounds, not
in ``cpu``); each figure the best of ``--repeat`` passes (the machine is shared: read ratios
measured in the same run, note the load average printed). ``--baseline DIR``: the same
measurement on another checkout first, in a child process, so both figures come from one run.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def measure(args: argparse.Namespace) -> dict[str, Any]:
    import msgpack

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ingest import landmarks, renice

    from service.server.broadcast import Broadcaster
    from service.server.ingest.decoders import FrameError, LandmarkDecoder
    from service.server.ingest.hello import parse_hello
    from service.server.ingest.pump import FramePump, Slot
    from service.server.live import LiveStream, StreamExtractor

    renice(args.nice)
    lm = landmarks(args.cache)
    n_clip = len(lm["found"])
    hello = json.dumps({"type": "hello", "protocol": 1, "kind": "landmarks", "estimator": "bench"})

    async def sink(_message: bytes | str) -> None:
        return None

    async def run() -> dict[str, Any]:
        pump = FramePump()
        setup = parse_hello(hello, max_segments=256)
        streams = []
        senders = []
        for i in range(args.streams):
            live = LiveStream(f"s{i}", None, extractor=StreamExtractor(), broadcaster=Broadcaster(),
                              monotonic_clock=True)
            sub = live.broadcaster.subscribe("msgpack")
            senders.append(asyncio.create_task(live.broadcaster.send_loop(sub, sink)))  # idle: direct sends
            slot = pump.open(Slot(stream=live, fit=None, reject=lambda _s, _r: None,
                                  processed=lambda _: None))
            streams.append((LandmarkDecoder(setup.info), slot))
        t0 = time.monotonic()
        k = [0] * args.streams

        def message(i: int) -> bytes:
            j = (i * 37 + k[i]) % n_clip
            t = t0 + k[i] / 30.0 + i * 1e-4
            k[i] += 1
            if not lm["found"][j]:
                return bytes(msgpack.packb({"t": t, "world": None}, use_bin_type=True))
            return bytes(msgpack.packb({"t": t, "world": lm["world"][j].tobytes(),
                                        "visibility": lm["visibility"][j].tobytes()}, use_bin_type=True))

        nxt = 0

        def messages() -> list[tuple[LandmarkDecoder, Slot, int, bytes]]:
            nonlocal nxt
            out = []
            for _ in range(args.batch):
                i = nxt % args.streams
                nxt += 1
                decoder, slot = streams[i]
                out.append((decoder, slot, k[i], message(i)))
            return out

        def checked(round_: list[tuple[LandmarkDecoder, Slot, int, bytes]]) -> list[tuple[Slot, int, Any]]:
            taken = []
            for decoder, slot, seq, msg in round_:
                with contextlib.suppress(FrameError):  # a frame the decoder refuses: not offered
                    taken.append((slot, seq, decoder.check(msg)))
            return taken

        for _ in range(-(-40 * args.streams // args.batch)):  # every stream built, its filter settled
            await pump._process(checked(messages()))
        best: dict[str, float] | None = None
        for _ in range(args.repeat):
            sent = [messages() for _ in range(args.rounds)]
            decode = time.thread_time()
            rounds = [checked(r) for r in sent]
            decode = time.thread_time() - decode
            frames = sum(len(r) for r in rounds)
            before = dict(pump.stage_s)
            f0 = pump.frames
            if prof is not None:
                prof.enable()
            start, cpu = time.perf_counter(), time.thread_time()
            for taken in rounds:
                await pump._process(taken)
            total, cpu = time.perf_counter() - start, time.thread_time() - cpu
            if prof is not None:
                prof.disable()
            done = pump.frames - f0
            got = {"cpu": cpu / done * 1e6, "total": total / done * 1e6,
                   **{s: (pump.stage_s[s] - before[s]) / done * 1e6 for s in pump.stage_s},
                   "decode": decode / sum(len(r) for r in sent) * 1e6}
            assert done == frames, (done, frames)
            # each figure's best pass (the machine is shared: a pass's load shows in its stages)
            best = got if best is None else {key: min(v, got[key]) for key, v in best.items()}
        assert best is not None
        for task in senders:
            task.cancel()
        return best

    prof = None
    if args.profile:  # the measured rounds only
        import cProfile

        prof = cProfile.Profile()
    out = asyncio.run(run())
    if prof is not None:
        prof.dump_stats(args.profile)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--batch", type=int, default=26, help="frames per round (the pump's batch)")
    ap.add_argument("--rounds", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--baseline", type=Path, default=None)
    ap.add_argument("--profile", default="")
    ap.add_argument("--nice", type=int, default=0, help="as bench/ingest.py's (e.g. -19 as root)")
    ap.add_argument("--passes", type=int, default=1, help="before and after in turn, this many times")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cache", type=Path, default=Path("/tmp") / "jointangles-bench")
    args = ap.parse_args()
    if args.json:
        print("RESULT " + json.dumps(measure(args)), flush=True)
        return
    print(f"{args.streams} streams, {args.batch} frames a round, {args.rounds} rounds, best of "
          f"{args.repeat}; load average {os.getloadavg()[0]:.2f}")
    trees = [("before", args.baseline.resolve()), ("after", ROOT)] if args.baseline else [("this", ROOT)]
    for code, tree in trees * args.passes:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--json", "--streams", str(args.streams),
               "--batch", str(args.batch), "--rounds", str(args.rounds), "--repeat", str(args.repeat),
               "--cache", str(args.cache), "--nice", str(args.nice)]
        if args.profile and code != "before":
            cmd += ["--profile", args.profile]
        env = dict(os.environ, PYTHONPATH=str(tree))
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=tree, env=env, check=False)
        lines = [x for x in done.stdout.splitlines() if x.startswith("RESULT ")]
        if not lines:
            raise SystemExit(f"{code}: failed\n{done.stderr[-3000:]}")
        r = json.loads(lines[-1][7:])
        parts = "  ".join(f"{k} {v:6.1f}" for k, v in r.items())
        print(f"{code:6s}  us per frame: {parts}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
