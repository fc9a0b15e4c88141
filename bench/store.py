"""Session write throughput of the store backends, through the real recorder, in one run.

    .venv/bin/python bench/store.py [--database postgresql://127.0.0.1:5432/test]
                                    [--sessions 1,8,32] [--seconds 3] [--rate 60]

For each backend (SQLite in a temporary directory; PostgreSQL in a throwaway schema of
``--database``, dropped afterwards) and each number of concurrent sessions S, S threads each
record one session through ``SessionRecorder`` (the service's own writer: frames are copied
into memory, a commit thread per session writes one batch every 0.5 s or every 240 frames):

- ``flat out``: each thread appends the squat example's frames (12 segments, 36 channels raw and
  filtered, root; the ONNX SOMA layout) as fast as it can for ``--seconds``, then closes its
  recorder (the last commit included in the time). Reported: frames committed per second over
  all sessions, and the commit time per batch (p50 / p99, ``append_frames`` on the commit thread).
- ``live``: each session gets ``--rate`` frames/s on time for ``--seconds``; reported: the commit
  time per batch (p50 / p99) and whether every frame was committed.

Durability differs and the table says so: SQLite commits with ``synchronous=NORMAL`` (no fsync
per commit, WAL), PostgreSQL with its server's ``synchronous_commit`` (default ``on``: the WAL is
flushed to disk at every commit). Run it on an otherwise idle machine: both the database server
and this process share its cores.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.extractor import extract_batch  # noqa: E402
from core.filters import FilterSpec  # noqa: E402
from core.io.recording import load_recording  # noqa: E402
from core.tables import load_table  # noqa: E402
from service.frames import StreamInfo  # noqa: E402
from service.store import FrameSeries, SessionRecorder, SqliteStore  # noqa: E402
from service.store.postgres import PostgresStore, describe_url  # noqa: E402

SQUAT = ROOT / "examples" / "squat_soma.npz"


class TimedStore:
    """Wraps a real store and times its ``append_frames`` calls (the batch commits)."""

    def __init__(self, store: Any) -> None:
        self.store, self.commit_s = store, []
        self._lock = threading.Lock()

    def append_frames(self, session_id: str, batch: FrameSeries) -> int:
        t0 = time.perf_counter()
        seq: int = self.store.append_frames(session_id, batch)
        with self._lock:
            self.commit_s.append(time.perf_counter() - t0)
        return seq

    def __getattr__(self, name: str) -> Any:
        return getattr(self.store, name)


def squat_frames() -> tuple[StreamInfo, list[str], dict[str, np.ndarray]]:
    rec = load_recording(SQUAT)
    table = load_table("soma_gemx")
    raw = extract_batch(table, rec.R, rec.t, segments=rec.segments, rest=rec.rest,
                        filter=FilterSpec(kind="none"))
    filt = extract_batch(table, rec.R, rec.t, segments=rec.segments, rest=rec.rest)
    info = StreamInfo(estimator="bench", skeleton="SOMA", table=table.id, segments=rec.segments,
                      rest=rec.rest)
    root = rec.root if rec.root is not None else np.zeros((rec.n_frames, 3))
    return info, [c.name for c in table.channels], {"R": rec.R, "raw": raw.angles, "filtered": filt.angles,
                                                    "root": root}


@contextmanager
def backend(kind: str, database: str) -> Iterator[Any]:
    if kind == "sqlite":
        with tempfile.TemporaryDirectory(prefix="bench-store-") as tmp, SqliteStore(tmp) as store:
            yield store
        return
    import psycopg

    from tests.stores import url_with_schema

    schema = f"bench_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(database, autocommit=True) as conn:
        conn.execute(f"CREATE SCHEMA {schema}")
    try:
        with tempfile.TemporaryDirectory(prefix="bench-store-") as tmp, \
                PostgresStore(url_with_schema(database, schema), data_dir=tmp, max_size=40) as store:
            yield store
    finally:
        with psycopg.connect(database, autocommit=True) as conn:
            conn.execute(f"DROP SCHEMA IF EXISTS {schema} CASCADE")


def record(store: Any, n_sessions: int, seconds: float, rate: float | None) -> dict[str, float]:
    info, channels, data = squat_frames()
    timed = TimedStore(store)
    sids = []
    for i in range(n_sessions):
        sid = store.create_session(subject=f"B{i}", consent={"bench": True}, provenance={}).id
        store.start_session(sid, stream=info, channels=channels)
        sids.append(sid)
    appended = [0] * n_sessions
    n = len(data["R"])

    def one(i: int, go: threading.Event, t_start: list[float]) -> None:
        # flat out, frames come far faster than capture time: no bound on what may wait
        rec = (SessionRecorder(timed, sids[i]) if rate is not None
               else SessionRecorder(timed, sids[i], max_pending=10**8, max_buffer_s=1e12))
        go.wait()
        t0 = t_start[0]
        k = 0
        while True:
            now = time.perf_counter()
            if now - t0 >= seconds:
                break
            if rate is not None:
                due = t0 + k / rate
                if due > now:
                    time.sleep(due - now)
            j = k % n
            rec.append(k / 60.0, valid=True, reason=None, raw=data["raw"][j], filtered=data["filtered"][j],
                       R=data["R"][j], root=data["root"][j])
            k += 1
        rec.close()
        appended[i] = k

    go, t_start = threading.Event(), [0.0]
    threads = [threading.Thread(target=one, args=(i, go, t_start)) for i in range(n_sessions)]
    for t in threads:
        t.start()
    time.sleep(0.2)
    t_start[0] = time.perf_counter()
    go.set()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t_start[0]
    stored = sum(store.get_session(s).n_frames for s in sids)
    ms = np.asarray(timed.commit_s) * 1e3
    return {"fps": stored / elapsed, "appended": float(sum(appended)), "stored": float(stored),
            "p50": float(np.percentile(ms, 50)) if ms.size else float("nan"),
            "p99": float(np.percentile(ms, 99)) if ms.size else float("nan"), "batches": float(ms.size)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--database", default=os.environ.get("JOINTANGLES_TEST_DATABASE")
                   or "postgresql://127.0.0.1:5432/test", help="PostgreSQL server (a throwaway schema in it)")
    p.add_argument("--sessions", default="1,8,32", help="concurrent sessions, comma-separated")
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--rate", type=float, default=60.0, help="frames/s per session in the live runs")
    args = p.parse_args(argv)
    counts = [int(x) for x in args.sessions.split(",") if x.strip()]
    print(f"# bench/store.py on {platform.node()} ({os.cpu_count()} cores), Python "
          f"{platform.python_version()}; PostgreSQL at {describe_url(args.database)}; "
          f"{args.seconds:g} s per run")
    print("| backend | sessions | mode | frames/s committed | stored / appended | commit ms p50 / p99 "
          "| batches |")
    print("|---|---|---|---|---|---|---|")
    for kind in ("sqlite", "postgres"):
        label = ("SQLite (WAL, synchronous=NORMAL)" if kind == "sqlite"
                 else "PostgreSQL (synchronous_commit on)")
        for s in counts:
            for mode, rate in (("flat out", None), (f"live {args.rate:g} Hz", args.rate)):
                with backend(kind, args.database) as store:
                    r = record(store, s, args.seconds, rate)
                print(f"| {label} | {s} | {mode} | {r['fps']:,.0f} | "
                      f"{r['stored']:.0f} / {r['appended']:.0f} | {r['p50']:.2f} / {r['p99']:.2f} | "
                      f"{r['batches']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
