"""The service's overhead per frame beyond the estimator: ring read, extraction, encoding, recording.

    .venv/bin/python bench/service_overhead.py [--frames 6000] [--paced-seconds 10]

In one process pinned to one core (Linux), what the service does with each estimator frame
after the worker wrote it into the shared-memory ring, with the service's own objects:

- ring read: ``RingReader.read_new()`` (seqlock copy, CRC, float64 copies) of one new frame;
- extraction: the stream's raw and filtered ``AngleExtractor`` (``StreamExtractor.update``; the
  filter is the service's default, Butterworth 6 Hz);
- encoding + publish: the rest of ``LiveStream.process`` (msgpack encoding once, publishing to
  the broadcaster with ``--subscribers`` queues, listener dispatch, bookkeeping);
- recording: the session recorder's listener (``SessionRecorder.record``: copies into memory;
  a background thread commits batches to SQLite every 0.5 s, on the same core).

The input is a replay (``ReplayProducer``, speed 0) of a synthetic squat recording with the layout
each estimator puts in the ring:

- ``mediapipe``: table mediapipe_landmarks, the landmark rig's 12 segments, 33 keypoints with
  confidence, no root (26 channels);
- ``soma``: table soma_gemx as the ONNX estimator sends it (the 12 segments the table uses),
  77 keypoints, root path (36 channels);
- ``soma78``: the same with all 78 SOMA segments in the stream (12 used + 66 others): what a
  stream that does not trim its segments costs to read and record.

Each is run unpaced (``--frames`` frames back to back: warm caches) and paced at ``--rate``
(``--paced-seconds``: one frame every 1/60 s, as live, cold caches between frames). The worker's
ring write is done in this process too but timed apart (it is the worker's cost, not the
service's). Prints p50 / p99 per frame in milliseconds, and the CPU time of the whole process
per frame (all threads, the recorder's commit thread included) less the replay and the ring
writes; then the raw extractor's share of the extraction, and the recorder's commits (wall and
CPU time on the commit thread) with how many frames over 1 ms overlapped one (the GIL is shared).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core.io.recording import Recording
from core.rig.landmark_rig import LANDMARKS, SEGMENTS
from core.synthetic import pose_from_angles, squat_angles, walking_path
from core.tables import load_table
from service.capture.replay import ReplayProducer
from service.frames import RotationFrame
from service.server.broadcast import Broadcaster
from service.server.live import LiveFrame, LiveStream, StreamExtractor
from service.server.settings import Settings
from service.shm.ring_buffer import RingReader, RingWriter, RotationRing
from service.store import FrameSeries, SessionRecorder, SqliteStore

SOMA_KEYPOINTS = 77
SOMA_SEGMENTS = 78


def recording(layout: str, n: int, fs: float = 30.0) -> tuple[Recording, str]:
    """A synthetic squat recording with ``layout``'s stream shape, and its table id."""
    rng = np.random.default_rng(7)
    t = np.arange(n) / fs
    angles = squat_angles(t, reps=max(1, n // 90), duration_s=n / fs)
    if layout == "mediapipe":
        table = load_table("mediapipe_landmarks")
        segments = SEGMENTS
        R = pose_from_angles(table, angles, segments=segments)
        kp = rng.uniform(0, 640, (n, len(LANDMARKS), 3))
        return Recording(R=R, t=t, segments=segments, keypoints=kp, kp_names=LANDMARKS,
                         confidence=rng.uniform(0.5, 1.0, (n, len(segments))), table=table.id,
                         body_model=table.body_model), table.id
    table = load_table("soma_gemx")
    used = tuple(table.skeleton.roles.values())
    segments = used if layout == "soma" else used + tuple(
        f"Other{i:02d}" for i in range(SOMA_SEGMENTS - len(used)))
    R = pose_from_angles(table, angles, segments=segments)
    root, _ = walking_path(t, speed=1.2)
    names = tuple(f"joint{i:02d}" for i in range(SOMA_KEYPOINTS))
    return Recording(R=R, t=t, segments=segments, root=root,
                     rest=np.broadcast_to(np.eye(3), (len(segments), 3, 3)).copy(),
                     keypoints=rng.normal(size=(n, SOMA_KEYPOINTS, 3)), kp_names=names,
                     confidence=rng.uniform(0.5, 1.0, (n, len(segments))), table=table.id,
                     body_model=table.body_model), table.id


class Timed:
    """Wraps a callable and keeps the duration of each call (seconds), since ``reset``."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.times: list[float] = []

    def __call__(self, *a: Any, **k: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.times.append(time.perf_counter() - t0)

    def reset(self) -> None:
        self.times = []


def run(layout: str, *, frames: int, paced_s: float, rate: float, subscribers: int, record: bool,
        data_dir: Path) -> dict[str, dict[str, np.ndarray | float | int]]:
    rec, table_id = recording(layout, 900)
    replay = ReplayProducer(rec, speed=0, loop=True, table=table_id)

    def next_frame() -> RotationFrame:
        frame = replay.next()
        assert frame is not None  # a looping replay never ends
        return frame

    instance = f"ovh-{os.getpid()}-{layout}"
    ring = RotationRing.create(instance, slots=64, max_segments=128, max_keypoints=128)
    writer, reader = RingWriter.attach(ring.name), RingReader.attach(ring.name)
    writer.set_stream(replay.info)
    settings = Settings()
    stream = LiveStream("live", reader, extractor=StreamExtractor(filter=settings.filter_spec(),
                                                                 table=settings.table),
                        broadcaster=Broadcaster())
    for _ in range(subscribers):
        stream.broadcaster.subscribe("msgpack")
    store = SqliteStore(data_dir / layout)
    commits: list[tuple[float, float, float, int]] = []  # start, end (perf_counter), thread CPU, frames
    append_frames = store.append_frames

    def timed_append(session_id: str, series: FrameSeries) -> int:  # the recorder's commit (its thread)
        c0, t0 = time.thread_time(), time.perf_counter()
        try:
            return append_frames(session_id, series)
        finally:
            commits.append((t0, time.perf_counter(), time.thread_time() - c0, len(series.t)))

    store.append_frames = timed_append  # type: ignore[method-assign,assignment]
    recorder: SessionRecorder | None = None
    out: dict[str, dict[str, np.ndarray | float | int]] = {}
    try:
        writer.write(next_frame())  # the first frame builds the extractors and the hello
        stream.step()
        ex = stream.extractor
        assert ex.info is not None and ex.filtered is not None
        extract = Timed(ex.update)
        ex.update = extract  # type: ignore[method-assign]
        assert ex.raw is not None
        raw_only = Timed(ex.raw.update)  # the unfiltered extractor's share of the extraction
        ex.raw.update = raw_only  # type: ignore[method-assign]
        listener: Timed | None = None
        if record:
            sid = store.create_session(subject="BENCH", exercise="squat", consent={"given": True},
                                       provenance={"source": "bench/service_overhead.py"}).id
            store.start_session(sid, stream=ex.info, channels=[c.name for c in ex.filtered.channels])
            recorder = SessionRecorder(store, sid)
            rec_ = recorder

            def record_frame(frame: LiveFrame) -> None:  # what service/server/sessions/recording.py attaches
                rec_.record(frame.rotation, frame.raw, frame.filtered)

            listener = Timed(record_frame)
            stream.listeners.append(listener)
        process = Timed(stream.process)
        stream.process = process  # type: ignore[method-assign]
        channels = len(ex.filtered.channels)
        for mode, n, period in (("unpaced", frames, 0.0), ("paced", int(paced_s * rate), 1.0 / rate)):
            if n <= 0:
                continue
            for _ in range(min(300, n)):  # warm-up
                writer.write(next_frame())
                stream.step()
            extract.reset()
            raw_only.reset()
            process.reset()
            if listener is not None:
                listener.reset()
            read, write, begin, gen = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
            commits.clear()
            got = 0
            cpu0, start = time.process_time(), time.monotonic()
            for i in range(n):
                if period:
                    delay = start + i * period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                g0 = time.perf_counter()
                frame = next_frame()
                t0 = time.perf_counter()
                writer.write(frame)
                t1 = time.perf_counter()
                new, missed = reader.read_new()
                t2 = time.perf_counter()
                assert len(new) == 1 and missed == 0
                for f in new:
                    stream.process(f)
                got += len(new)
                write[i], read[i], begin[i], gen[i] = t1 - t0, t2 - t1, t1, t0 - g0
            cpu = time.process_time() - cpu0 - float(write.sum() + gen.sum())  # less the worker's part
            proc = np.asarray(process.times)
            ext = np.asarray(extract.times)  # one call: the raw and the filtered extractor
            rec_t = np.asarray(listener.times) if listener is not None else np.zeros(n)
            total = read + proc
            slow = total > 1e-3
            during = np.zeros(n, bool)  # the frame overlapped a commit (the GIL is shared)
            for c_start, c_end, _, _ in commits:
                during |= (begin < c_end) & (begin + total > c_start)
            out[mode] = {"commits": len(commits),
                         "commit_ms": np.array([(e - b) * 1e3 for b, e, _, _ in commits]),
                         "commit_cpu_ms": np.array([c * 1e3 for _, _, c, _ in commits]),
                         "commit_frames": np.array([k for *_, k in commits]),
                         "slow": int(slow.sum()), "slow_during_commit": int((slow & during).sum()),
                         "during_commit": int(during.sum()),
                         "raw_extractor": np.asarray(raw_only.times),
                         "read": read, "extract": ext, "encode_publish": proc - ext - rec_t,
                         "record": rec_t, "total": total, "write": write, "cpu_per_frame": cpu / n,
                         "frames": got, "channels": channels, "segments": len(rec.segments),
                         "keypoints": len(rec.kp_names)}
    finally:
        if recorder is not None:
            recorder.close()
        store.close()
        reader.close()
        writer.close()
        ring.close()
    return out


def ms(a: np.ndarray | float | int) -> str:
    a = np.asarray(a) * 1e3
    return f"{np.percentile(a, 50):6.3f} / {np.percentile(a, 99):6.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layouts", nargs="+", choices=("mediapipe", "soma", "soma78"),
                    default=["mediapipe", "soma", "soma78"])
    ap.add_argument("--frames", type=int, default=6000, help="unpaced frames per layout")
    ap.add_argument("--paced-seconds", type=float, default=10.0, help="paced run per layout (0: skip)")
    ap.add_argument("--rate", type=float, default=60.0, help="frames per second of the paced run")
    ap.add_argument("--subscribers", type=int, default=0, help="broadcaster queues to publish into")
    ap.add_argument("--no-record", action="store_true", help="no session recorder attached")
    ap.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    ap.add_argument("--switch-interval", type=float,
                    help="sys.setswitchinterval (s): how long the recorder's commit thread may hold the "
                         "GIL before the main thread gets it back (Python's default: 0.005)")
    args = ap.parse_args()
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    core = None
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, pinned to core {core}, "
          f"Python {platform.python_version()}, GIL switch interval {sys.getswitchinterval() * 1e3:g} ms; "
          f"{args.subscribers} subscribers; recording "
          f"{'off' if args.no_record else 'on (SQLite, commit thread on the same core)'}")
    print("ms per frame, p50 / p99        ring read         extraction       encode+publish   "
          "recording        TOTAL            CPU/frame  (ring write, worker)")
    with tempfile.TemporaryDirectory(prefix="overhead-") as tmp:
        for layout in args.layouts:
            res = run(layout, frames=args.frames, paced_s=args.paced_seconds, rate=args.rate,
                      subscribers=args.subscribers, record=not args.no_record, data_dir=Path(tmp))
            for mode, r in res.items():
                label = f"{layout} J={r['segments']} K={r['keypoints']} C={r['channels']} {mode}"
                print(f"{label:30s} {ms(r['read'])}  {ms(r['extract'])}  {ms(r['encode_publish'])}  "
                      f"{ms(r['record'])}  {ms(r['total'])}  {float(r['cpu_per_frame']) * 1e3:6.3f}     "
                      f"({ms(r['write'])})")
            for mode, r in res.items():
                share = np.median(np.asarray(r["raw_extractor"])) / np.median(np.asarray(r["extract"]))
                print(f"  {layout} {mode}: of the extraction, the raw (unfiltered) extractor: "
                      f"{ms(r['raw_extractor'])} ms ({100 * share:.0f}% of the median)")
                if r["commits"]:
                    c, cc, k = (np.asarray(r[x]) for x in ("commit_ms", "commit_cpu_ms", "commit_frames"))
                    print(f"  {layout} {mode}: {r['commits']} commits of {np.median(k):.0f} frames (median): "
                          f"{np.median(c):.2f} ms wall ({np.max(c):.2f} max), {np.median(cc):.2f} ms CPU on "
                          f"the commit thread; frames over 1 ms: {r['slow']}, of which "
                          f"{r['slow_during_commit']} overlapped a commit ({r['during_commit']} of "
                          f"{r['frames']} frames did)")


if __name__ == "__main__":
    main()
