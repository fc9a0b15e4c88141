"""The server's CPU per ingest connection that starts and ends: handshake, hello, ``ready``, close.

    .venv/bin/python bench/ingest_connect.py [--connections 100] [--source none|replay]
        [--baseline DIR] [--nice -19]

A stream's start is paid on the core that admits it: a ramp of new patients, or every patient of
a restarted replica reconnecting at once, costs this much per patient before any frame (the
first frames, which build the stream's extractors, come on top; bench/ingest.py measures them
with the load). The service runs as bench/ingest.py's (``--role server``, uvicorn on loopback,
``--no-auth``, pinned to ``--server-core``); this process, pinned to the other core, opens
``--connections`` landmark-rig ingest connections one after the other (each waits for
``ready``, closes, then 20 ms pass) and reads the server's CPU (/proc, utime + stime) before
and one second after, less its idle CPU over the same time (measured next, with nothing
connecting). ``--baseline DIR``: the same on another checkout first, in the same run.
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ingest as bench  # the server role and the patient protocol
from fanout import pin, proc_cpu

ROOT = Path(__file__).resolve().parents[1]


async def _connect_all(port: int, server_pid: int, n: int) -> tuple[float, float]:
    """``(CPU s of the server over the connections, its CPU s per s when idle)``."""
    from service.server.protocol import PROTOCOL_VERSION

    hello = {"type": "hello", "protocol": PROTOCOL_VERSION, "kind": "landmarks", "estimator": "bench"}
    loop = asyncio.get_running_loop()
    c0, t0 = proc_cpu(server_pid), time.monotonic()
    for _ in range(n):
        _, p = await loop.create_connection(lambda: bench.Patient("127.0.0.1", port, hello),
                                            "127.0.0.1", port)
        await asyncio.wait_for(p.ready, 10)
        assert p.transport is not None
        p.transport.close()
        await asyncio.sleep(0.02)
    await asyncio.sleep(1.0)
    used, wall = proc_cpu(server_pid) - c0, time.monotonic() - t0
    i0 = proc_cpu(server_pid)
    await asyncio.sleep(3.0)
    idle = (proc_cpu(server_pid) - i0) / 3.0
    return used - idle * wall, idle


def measure(args: argparse.Namespace, tree: Path) -> tuple[float, float]:
    """``(ms of server CPU per connection, idle % of a core)`` on the service of ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory(prefix="ingest-connect-") as data:
        spec = {"core": args.server_core, "nice": args.nice, "data_dir": data, "source": args.source,
                "max_streams": 1000, "profile": ""}
        command = [sys.executable, bench.__file__, "--role", "server", "--spec", json.dumps(spec)]
        srv = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                               env=env, cwd=tree)
        try:
            assert srv.stdout is not None
            line = srv.stdout.readline().split()
            if not line or line[0] != "READY":
                raise SystemExit("the service did not start")
            time.sleep(2.0)  # its start-up (imports, the replay worker) is not a connection's
            used, idle = asyncio.run(_connect_all(int(line[1]), srv.pid, args.connections))
        finally:
            srv.terminate()
            srv.wait(20)
    return used / args.connections * 1e3, 100 * idle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connections", type=int, default=100)
    ap.add_argument("--source", choices=("none", "replay"), default="none")
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout, measured first")
    ap.add_argument("--server-core", type=int, default=0)
    ap.add_argument("--client-core", type=int, default=1)
    ap.add_argument("--nice", type=int, default=0)
    args = ap.parse_args()
    pin(args.client_core)
    bench.renice(args.nice)
    trees = [("before", args.baseline.resolve()), ("after", ROOT)] if args.baseline else [("this", ROOT)]
    print(f"{args.connections} landmark-rig ingest connections, one at a time (source {args.source}); "
          f"server on core {args.server_core}")
    for name, tree in trees:
        per, idle = measure(args, tree)
        print(f"{name:6s}  {per:6.2f} ms of server CPU per connection (its idle CPU, {idle:.1f} % of a "
              f"core, taken out)")


if __name__ == "__main__":
    main()
