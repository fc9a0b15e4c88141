"""Ingest load: N simulated patients push MediaPipe world landmarks at 30 Hz to ``WS /ws/ingest``.

    .venv/bin/python bench/ingest.py [--patients 0 20 50 100 150] [--fit 5 10] [--seconds 10] [--nice -19]
        [--source replay|none] [--baseline DIR] [--profile DIR] [--json FILE]

The landmarks are real: MediaPipe Pose (``service.capture.estimators.mediapipe``, model ``full``)
run once over the bundled clip ``service/assets/demo_walk.mp4`` and cached in
``--cache`` (``/tmp/jointangles-bench``; 161 frames, about 60 KB). Each patient loops over the
clip from its own offset (a frame where MediaPipe found nobody is sent as ``world: null``).

For each patient count, in this one run:

1. the service (``create_app``, its replay source at 60 frames/s as ``python -m service serve``
   has one, no session recording, ``--no-auth``) runs under uvicorn (uvloop, websockets-sansio,
   deflate off, as bench/fanout.py) in its own process pinned to ``--server-core``; the replay
   worker inherits that core (``--source none``: no replay stream and no worker, an API replica
   as deploy/compose.yaml runs them);
2. a load process pinned to ``--client-core`` (uvloop) opens the patients at ``--ramp`` per
   second, each sending its hello (the landmark rig: no ``image_size``; ``--fit``: the
   body-model fit, with image landmarks and the clip's image size) and, once ``ready``, one
   frame every 1/30 s (the patients' phases spread over the period), reading back its own angle
   frames. It waits ``--warmup`` s after the last one opened, then measures ``--seconds`` s.

``t`` of each frame is the load process's ``time.monotonic()`` when it is sent (one clock for
both processes), and the server echoes it in the angle frame, so send -> angle latency is the
receive ``time.monotonic()`` minus ``t``, taken in the protocol's ``data_received``. Delivered:
the fraction of frames sent inside the window (by admitted patients) whose angle frame came back
(within 2 s after the window). Admitted: patients answered ``ready``; refused: closed before or
after it (the close codes are counted; the last three refusals' reasons are printed with their
figures). Skipped: the server's own count of frames it did not
process (``skipped`` in the acks; 0 where the server does not report it). CPU: utime + stime from
/proc over the window as a fraction of one core: the server process (all threads), its children
(the replay worker), the load process. ``ms/frame``: the server's CPU over the window less its
CPU with no patient (the same server's, over ``--idle`` s before the patients open), per frame
sent ("-" for 0 patients). ``other``: the server core's busy time (/proc/stat) less the server's
and its children's, so what else ran on that core; ``steal``: the time the hypervisor ran
another machine instead of that core (a shared virtual machine: the server's latency grows while
its own CPU reads low). A row with either over a few per cent measured a contended core.
Stages (the line under each row): the server's own seconds per frame in the window, by stage:
the landmark checks (``decode``, timed around ``LandmarkDecoder.check``), the rig, the fit, the
extraction and the rest of publishing (``FramePump.stage_s``; absent in older code), the garbage
collector's time (``gc``, anywhere in the server: it overlaps the others), and the frames per
batch; wall-clock inside the server, so they include its share of a busy machine.
``--profile DIR`` writes each server's cProfile statistics (it slows the server: read shares).
``--nice -19`` (as root) on a shared machine: the two processes start sessions of their own and
take the highest priority, so that other work on the machine does not starve them (``renice``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from array import array
from collections import Counter
from pathlib import Path
from typing import Any, cast

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from fanout import descendants, loadavg, pin, proc_cpu  # noqa: E402

RATE_HZ = 30.0
RECORDING = ROOT / "examples" / "squat_soma.npz"


# -- the landmarks (cached) ----------------------------------------------------------------
def landmarks(cache: Path) -> dict[str, np.ndarray]:
    """The clip's MediaPipe landmarks: ``world [F, 33, 3]`` m, ``visibility [F, 33]``, ``image [F, 33, 3]``
    (normalised x, y, visibility), ``found [F]``, ``size [2]`` (width, height px)."""
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / "demo_walk_landmarks.npz"
    if path.is_file():
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    import cv2

    from service.assets import DEMO_CLIP
    from service.capture.estimators.mediapipe import MediaPipeLandmarker

    cap = cv2.VideoCapture(str(DEMO_CLIP))
    det = MediaPipeLandmarker(model="full")
    world, vis, image, found = [], [], [], []
    size = (0, 0)
    while True:
        ok, img = cap.read()
        if not ok:
            break
        lm = det.detect(img)
        size = (img.shape[1], img.shape[0])
        if lm is None:
            world.append(np.zeros((33, 3)))
            vis.append(np.zeros(33))
            image.append(np.zeros((33, 3)))
            found.append(False)
            continue
        world.append(lm.world[:, :3])
        vis.append(np.clip(lm.world[:, 3], 0, 1))
        image.append(np.stack([lm.image[:, 0] / size[0], lm.image[:, 1] / size[1],
                               np.clip(lm.image[:, 2], 0, 1)], axis=-1))
        found.append(True)
    det.close()
    cap.release()
    out = {"world": np.asarray(world, "<f4"), "visibility": np.asarray(vis, "<f4"),
           "image": np.asarray(image, "<f4"), "found": np.asarray(found), "size": np.asarray(size)}
    np.savez_compressed(path, **out)
    return out


def renice(nice: int) -> None:
    """This process's priority (``--nice``; below 0 needs root): on a shared machine the bench's two
    processes then get their cores as if the machine were theirs. With the kernel's autogroups
    (``/proc/sys/kernel/sched_autogroup_enabled``) a nice value counts only within a session, so
    the process starts a session of its own (``setsid``) and gives its autogroup the value too."""
    if not nice:
        return
    with contextlib.suppress(OSError):
        os.setsid()
    with contextlib.suppress(OSError), open("/proc/self/autogroup", "w") as f:
        f.write(str(nice))
    os.setpriority(os.PRIO_PROCESS, 0, nice)


# -- the server (child process) ------------------------------------------------------------
def serve(spec: dict[str, Any]) -> None:
    """The service on ``spec["core"]``: bind 127.0.0.1:0, print ``READY <port> <pinned>``, serve."""
    import uvicorn

    from service.capture.worker import WorkerConfig
    from service.server.app import create_app
    from service.server.ingest.link import IngestConfig
    from service.server.settings import Settings
    from service.store import SqliteStore

    pinned = pin(spec["core"])
    renice(spec["nice"])
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    data = Path(spec["data_dir"])
    app = create_app(settings=Settings(no_auth=True, instance=f"ingest-bench-{os.getpid()}", port=port,
                                       data_dir=data),
                     source=(WorkerConfig(source="none") if spec.get("source") == "none" else
                             WorkerConfig(source=f"replay:{RECORDING}", table="soma_gemx", replay_speed=2.0,
                                          loop=True)), keys=None, store=SqliteStore(data))
    hub = app.state.ingest
    if hub.config.max_ingest_streams < spec["max_streams"]:  # today's fixed cap would refuse the load
        hub.config = IngestConfig(max_ingest_streams=spec["max_streams"])
    stages(app, hub)
    config = uvicorn.Config(app, loop="uvloop", ws="websockets-sansio", ws_per_message_deflate=False,
                            ws_max_size=1 << 20, ws_ping_interval=10.0, ws_ping_timeout=10.0, lifespan="on",
                            log_level="warning", timeout_graceful_shutdown=3, backlog=4096)
    server = uvicorn.Server(config)

    def ready() -> None:
        while not server.started:
            time.sleep(0.01)
        print(f"READY {port} {int(pinned)}", flush=True)

    threading.Thread(target=ready, daemon=True).start()
    if not spec.get("profile"):
        server.run(sockets=[sock])
        return
    import cProfile  # --profile: the server's own profile, written when it stops
    import signal

    # uvicorn raises the SIGTERM it caught again once it has stopped: let it return instead
    signal.signal(signal.SIGTERM, lambda *_: None)
    prof = cProfile.Profile()
    prof.enable()
    try:
        server.run(sockets=[sock])
    finally:
        prof.disable()
        prof.dump_stats(spec["profile"])


def stages(app: Any, hub: Any) -> None:
    """``GET /bench/stages``: the server's seconds per stage so far: the landmark checks (timed
    here, around ``LandmarkDecoder.check``) and the pump's own counters (``FramePump.stage_s``:
    rig, fit, extraction, publishing; absent in older code), with its frame and batch counts."""
    from service.server.ingest import decoders

    decode = [0.0, 0]
    check = decoders.LandmarkDecoder.check
    collected = [0.0, 0.0]  # seconds in the garbage collector, start of the current collection

    def gc_timer(phase: str, _info: dict[str, int]) -> None:
        if phase == "start":
            collected[1] = time.perf_counter()
        else:
            collected[0] += time.perf_counter() - collected[1]

    gc.callbacks.append(gc_timer)

    def timed(self: Any, message: bytes | str) -> Any:
        t0 = time.perf_counter()
        try:
            return check(self, message)
        finally:
            decode[0] += time.perf_counter() - t0
            decode[1] += 1

    decoders.LandmarkDecoder.check = timed  # type: ignore[method-assign]

    def read() -> dict[str, Any]:
        pump = hub.pump
        return {"decode": decode[0], "checked": decode[1], "frames": pump.frames, "batches": pump.batches,
                "gc": collected[0], **dict(getattr(pump, "stage_s", {}))}

    app.add_api_route("/bench/stages", read, methods=["GET"])


def fetch_stages(port: int) -> dict[str, Any]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/bench/stages", timeout=10) as r:
        return cast(dict[str, Any], json.load(r))


# -- the load (child process) --------------------------------------------------------------
def _frame(opcode: int, payload: bytes) -> bytes:
    """A masked client frame (mask key 0: the payload is sent as is)."""
    n = len(payload)
    if n < 126:
        head = bytes((0x80 | opcode, 0x80 | n))
    elif n < 65536:
        head = bytes((0x80 | opcode, 0x80 | 126)) + n.to_bytes(2, "big")
    else:
        head = bytes((0x80 | opcode, 0x80 | 127)) + n.to_bytes(8, "big")
    return head + b"\0\0\0\0" + payload


class Patient(asyncio.Protocol):
    """One patient's socket: hello, then frames; angle frames timestamped as their bytes arrive."""

    def __init__(self, host: str, port: int, hello: dict[str, Any]) -> None:
        import base64

        import msgpack

        key = base64.b64encode(os.urandom(16)).decode()
        self.request = (f"GET /ws/ingest HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                        f"Sec-WebSocket-Version: 13\r\n\r\n").encode()
        self.hello = json.dumps(hello).encode()
        self.unpackb = msgpack.unpackb
        self.buf = bytearray()
        loop = asyncio.get_running_loop()
        self.ready: asyncio.Future[dict[str, Any]] = loop.create_future()
        self.transport: asyncio.Transport | None = None
        self.upgraded = False
        self.close_code: int | None = None
        self.close_reason = ""
        self.last_t = -1.0
        self.got_t = array("d")  # echoed t of each angle frame
        self.got_at = array("d")  # receive time.monotonic()
        self.sent_t = array("d")
        self.acks: list[dict[str, Any]] = []
        self.errors = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)
        self.transport.write(self.request)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.ready.done():
            self.ready.set_exception(ConnectionError(f"closed before ready ({self.close_code})"))
        self.transport = None

    def send(self, payload: bytes, t: float) -> None:
        if self.transport is not None and self.close_code is None:
            self.transport.write(_frame(2, payload))
            self.sent_t.append(t)

    def data_received(self, data: bytes) -> None:
        mono = time.monotonic()
        buf = self.buf
        buf += data
        if not self.upgraded:
            end = buf.find(b"\r\n\r\n")
            if end < 0:
                return
            head = bytes(buf[:end])
            del buf[:end + 4]
            if b" 101 " not in head.split(b"\r\n", 1)[0]:
                self.ready.set_exception(ConnectionError(head.split(b"\r\n", 1)[0].decode()))
                return
            self.upgraded = True
            assert self.transport is not None
            self.transport.write(_frame(1, self.hello))
        while len(buf) >= 2:
            opcode, n, off = buf[0] & 0x0F, buf[1] & 0x7F, 2
            if n == 126:
                if len(buf) < 4:
                    return
                n, off = int.from_bytes(buf[2:4], "big"), 4
            elif n == 127:
                if len(buf) < 10:
                    return
                n, off = int.from_bytes(buf[2:10], "big"), 10
            if len(buf) < off + n:
                return
            payload = bytes(buf[off:off + n])
            del buf[:off + n]
            self._message(opcode, payload, mono)

    def _message(self, opcode: int, payload: bytes, mono: float) -> None:
        if opcode == 2:
            doc = self.unpackb(payload, raw=False)
            if doc.get("type") == "frame":
                self.got_t.append(doc["t"])
                self.got_at.append(mono)
        elif opcode == 1:
            doc = json.loads(payload)
            kind = doc.get("type")
            if kind == "ready" and not self.ready.done():
                self.ready.set_result(doc)
            elif kind == "ack":
                self.acks.append(doc)
            elif kind == "error":
                self.errors += 1
                self.close_reason = self.close_reason or str(doc.get("reason"))
        elif opcode == 9 and self.transport is not None:
            self.transport.write(_frame(0xA, payload))
        elif opcode == 8:
            self.close_code = int.from_bytes(payload[:2], "big") if len(payload) >= 2 else 1005
            if self.transport is not None:
                self.transport.write(_frame(0x8, payload[:2]))
                self.transport.close()
            if not self.ready.done():
                self.ready.set_exception(ConnectionError(f"closed with {self.close_code}"))


def _payload(lm: dict[str, np.ndarray], k: int, t: float, fit: bool, packb: Any) -> bytes:
    if not lm["found"][k]:
        return cast(bytes, packb({"t": t, "world": None}, use_bin_type=True))
    doc: dict[str, Any] = {"t": t, "world": lm["world"][k].tobytes(),
                           "visibility": lm["visibility"][k].tobytes()}
    if fit:
        doc["image"] = lm["image"][k].tobytes()
    return cast(bytes, packb(doc, use_bin_type=True))


async def load(spec: dict[str, Any]) -> dict[str, Any]:
    import msgpack

    lm = landmarks(Path(spec["cache"]))
    frames = len(lm["found"])
    loop = asyncio.get_running_loop()
    n, fit = spec["patients"], spec["fit"]
    hello: dict[str, Any] = {"type": "hello", "protocol": 1, "kind": "landmarks",
                             "estimator": "mediapipe-bench"}
    if fit:
        hello["image_size"] = [int(v) for v in lm["size"]]
    patients: list[Patient] = []
    admitted: list[tuple[int, Patient]] = []  # (clip offset, patient)
    refused: Counter[str] = Counter()
    reasons: list[str] = []  # the refused patients' last reasons, figures kept
    period = 1.0 / RATE_HZ
    stop = asyncio.Event()

    retry_until = time.monotonic() + n / spec["ramp"] + spec["warmup"] / 2

    async def open_one(i: int) -> None:  # a refused patient tries again (0.5 s doubling) for a while
        backoff = 0.5
        while True:
            _, p = await loop.create_connection(lambda: Patient("127.0.0.1", spec["port"], hello),
                                                "127.0.0.1", spec["port"])
            patients.append(p)
            try:
                await asyncio.wait_for(p.ready, 30)
            except (ConnectionError, TimeoutError) as exc:
                if time.monotonic() + backoff < retry_until:
                    await asyncio.sleep(backoff)
                    backoff = min(5.0, 2 * backoff)
                    continue
                refused[re.sub(r"\d+", "N", f"{p.close_code}: {p.close_reason or exc}")[:100]] += 1
                reasons.append(f"{p.close_reason or exc}")
                return
            admitted.append(((i * 37) % frames, p))
            return

    async def sender() -> None:  # every patient one frame per period, phases spread
        start = time.monotonic()
        tick = 0
        while not stop.is_set():
            due = start + tick * period
            now = time.monotonic()
            if due > now:
                await asyncio.sleep(due - now)
            group = list(admitted)
            for j, (offset, p) in enumerate(group):
                at = due + period * j / max(1, len(group))
                now = time.monotonic()
                if at > now + 0.002:
                    await asyncio.sleep(at - now)
                t = time.monotonic()
                if t <= p.last_t + 0.0015:
                    continue
                p.last_t = t
                p.send(_payload(lm, (offset + tick) % frames, t, fit, msgpack.packb), t)
            tick += 1

    server_pid = spec["server_pid"]
    i0, idle0 = time.monotonic(), proc_cpu(server_pid)  # the server's own CPU before any patient
    await asyncio.sleep(spec["idle"])
    idle_cpu = (proc_cpu(server_pid) - idle0) / (time.monotonic() - i0)
    send_task = asyncio.create_task(sender())
    opened = time.monotonic()
    tasks = []
    for i in range(n):
        tasks.append(asyncio.create_task(open_one(i)))
        await asyncio.sleep(1.0 / spec["ramp"])
    await asyncio.gather(*tasks)
    ramp_s = time.monotonic() - opened
    await asyncio.sleep(spec["warmup"])
    kids = descendants(server_pid)
    me = os.getpid()
    m0 = time.monotonic()
    cpu0 = proc_cpu(server_pid), {c: proc_cpu(c) for c in kids}, proc_cpu(me)
    core0 = core_times(spec["server_core"])
    load0 = loadavg()
    st0 = await asyncio.to_thread(fetch_stages, spec["port"])
    await asyncio.sleep(spec["seconds"])
    m1 = time.monotonic()
    cpu1 = proc_cpu(server_pid), {c: proc_cpu(c) for c in kids}, proc_cpu(me)
    core1 = core_times(spec["server_core"])
    st1 = await asyncio.to_thread(fetch_stages, spec["port"])
    done = max(1, st1["frames"] - st0["frames"])
    stage_ms = {k: (st1[k] - st0[k]) / done * 1e3 for k in ("rig", "fit", "extract", "publish", "gc")
                if k in st1}
    stage_ms["decode"] = (st1["decode"] - st0["decode"]) / max(1, st1["checked"] - st0["checked"]) * 1e3
    per_batch = done / max(1, st1["batches"] - st0["batches"])
    await asyncio.sleep(2.0)  # the window's last frames come back
    stop.set()
    await send_task
    wall = m1 - m0
    lat: list[np.ndarray] = []
    sent = answered = 0
    for _, p in admitted:
        st = np.frombuffer(p.sent_t, dtype=np.float64)
        inside = st[(st >= m0) & (st < m1)]
        gt = np.frombuffer(p.got_t, dtype=np.float64)
        ga = np.frombuffer(p.got_at, dtype=np.float64)
        keep = (gt >= m0) & (gt < m1)
        sent += inside.size
        answered += int(np.isin(gt[keep], inside).sum())
        lat.append((ga[keep] - gt[keep]) * 1e3)
    all_lat = np.concatenate(lat) if lat else np.array([])
    skipped = sum(int(p.acks[-1].get("skipped", 0)) for _, p in admitted if p.acks)
    closed_later = Counter(str(p.close_code) for _, p in admitted if p.close_code is not None)
    for p in patients:
        if p.transport is not None:
            p.transport.close()
    return {"patients": n, "fit": fit, "admitted": len(admitted), "refused": dict(refused),
            "refused_last": reasons[-3:], "closed_after_ready": dict(closed_later), "sent": sent,
            "answered": answered,
            "delivered": answered / sent if sent else float("nan"),
            "p50": float(np.percentile(all_lat, 50)) if all_lat.size else float("nan"),
            "p99": float(np.percentile(all_lat, 99)) if all_lat.size else float("nan"),
            "max": float(all_lat.max()) if all_lat.size else float("nan"),
            "server_cpu": (cpu1[0] - cpu0[0]) / wall,
            "children_cpu": sum(cpu1[1].get(c, 0.0) - v for c, v in cpu0[1].items()) / wall,
            "client_cpu": (cpu1[2] - cpu0[2]) / wall, "server_cpu_s": cpu1[0] - cpu0[0],
            "idle_cpu": idle_cpu, "window_s": wall,
            "frames_per_s": sent / wall, "skipped": skipped,
            "errors": sum(p.errors for _, p in admitted),
            "first_error": next((p.close_reason for _, p in admitted if p.close_reason), ""),
            "ramp_s": ramp_s, "loadavg": load0, "stage_ms": stage_ms, "frames_per_batch": per_batch,
            "core_busy": (core1[0] - core0[0]) / wall, "core_steal": (core1[1] - core0[1]) / wall}


def core_times(core: int) -> tuple[float, float]:
    """``(busy, steal)`` seconds so far of CPU ``core`` (/proc/stat: busy is every state but idle,
    iowait and steal; steal is time the hypervisor gave another machine while this one had work)."""
    tick = os.sysconf("SC_CLK_TCK")
    with open("/proc/stat") as f:
        for line in f:
            name, *fields = line.split()
            if name == f"cpu{core}":
                v = [int(x) for x in fields]
                return (sum(v[:8]) - v[3] - v[4] - v[7]) / tick, v[7] / tick
    return math.nan, math.nan


def run_load(spec: dict[str, Any]) -> None:
    import uvloop

    pin(spec["core"])
    renice(spec["nice"])
    print("RESULT " + json.dumps(uvloop.run(load(spec))), flush=True)


# -- the orchestration (this process) ------------------------------------------------------
def run_one(args: argparse.Namespace, patients: int, fit: bool, tree: Path = ROOT) -> dict[str, Any]:
    """One count on the service of ``tree`` (this checkout, or ``--baseline``)."""
    env = dict(os.environ, PYTHONPATH=str(tree) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory(prefix="ingest-bench-") as data:
        spec = {"core": args.server_core, "nice": args.nice, "data_dir": data, "source": args.source,
                "max_streams": max(1000, patients),
                "profile": str(Path(args.profile).resolve() / f"server-{patients}{'-fit' if fit else ''}-"
                               f"{tree.name}.prof") if args.profile else ""}
        log: Any = subprocess.DEVNULL
        if args.logs:
            log = open(Path(args.logs) / f"server-{patients}{'-fit' if fit else ''}.log", "w")  # noqa: SIM115
        srv = subprocess.Popen([sys.executable, __file__, "--role", "server", "--spec", json.dumps(spec)],
                               stdout=subprocess.PIPE, stderr=log, text=True, env=env, cwd=tree)
        try:
            assert srv.stdout is not None
            line = srv.stdout.readline().split()
            if not line or line[0] != "READY":
                raise SystemExit("the service did not start (see --logs)")
            port = int(line[1])
            deadline = time.monotonic() + 60
            while args.source == "replay":  # the replay worker is up and frames flow
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5) as r:
                    if json.load(r)["streams"]["live"]["frames"] > 0:
                        break
                if time.monotonic() > deadline:
                    raise SystemExit("service: no frames after 60 s")
                time.sleep(0.1)
            lspec = {"core": args.client_core, "nice": args.nice, "port": port, "patients": patients,
                     "fit": fit, "ramp": args.ramp, "warmup": args.warmup, "seconds": args.seconds,
                     "server_pid": srv.pid, "server_core": args.server_core, "cache": str(args.cache),
                     "idle": args.idle}
            ld = subprocess.run([sys.executable, __file__, "--role", "load", "--spec", json.dumps(lspec)],
                                capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
            lines = [x for x in ld.stdout.splitlines() if x.startswith("RESULT ")]
            if ld.returncode != 0 or not lines:
                raise SystemExit(f"load client failed ({ld.returncode}): {ld.stderr[-2000:]}")
            return cast(dict[str, Any], json.loads(lines[-1][7:]))
        finally:
            srv.terminate()
            try:
                srv.wait(20)
            except subprocess.TimeoutExpired:
                srv.kill()
                srv.wait()
            if log is not subprocess.DEVNULL:
                log.close()


HEADER = ("code    path  offered admitted refused  srvCPU worker client  delivered  p50 ms  p99 ms   max ms  "
          "skipped  ms/frame  load  other steal")


def row(r: dict[str, Any], code: str) -> str:
    """One count's line; ``ms/frame``: the server's CPU in the window less its idle CPU (measured
    by the same server before the patients opened) per frame sent ("-" with no frame)."""
    per = "-"
    if r["sent"]:
        per = f"{(r['server_cpu_s'] - r['idle_cpu'] * r['window_s']) / r['sent'] * 1e3:.3f}"
    refused = sum(r["refused"].values())
    path = "fit" if r["fit"] else "rig"
    r["other_cpu"] = r["core_busy"] - r["server_cpu"] - r["children_cpu"]  # anything else on the core
    return (f"{code:6s}  {path:4s}  {r['patients']:7d} {r['admitted']:8d} {refused:7d}  "
            f"{100 * r['server_cpu']:5.1f}% {100 * r['children_cpu']:5.1f}% {100 * r['client_cpu']:5.1f}%  "
            f"{100 * r['delivered']:8.1f}%  {r['p50']:6.1f}  {r['p99']:6.1f}  {r['max']:7.1f}  "
            f"{r['skipped']:7d}  {per:>8s}  {r['loadavg']:4.1f}  {100 * r['other_cpu']:4.1f}% "
            f"{100 * r['core_steal']:4.1f}%")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", choices=("main", "server", "load"), default="main", help=argparse.SUPPRESS)
    ap.add_argument("--spec", default="{}", help=argparse.SUPPRESS)
    ap.add_argument("--patients", type=int, nargs="*", default=[0, 20, 50, 100, 150],
                    help="rig-path patient counts")
    ap.add_argument("--fit", type=int, nargs="*", default=[5, 10], help="body-model fit patient counts")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--idle", type=float, default=2.0, help="seconds of the server's CPU with no patient, "
                    "measured before they open (ms/frame is the CPU above it)")
    ap.add_argument("--ramp", type=float, default=10.0, help="patients opened per second (a refused one "
                    "retries, 0.5 s doubling to 5 s, until the middle of the warm-up)")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout (e.g. git archive of an older commit): each count is run on its "
                         "service first, then on this one's, in the same run")
    ap.add_argument("--source", choices=("replay", "none"), default="replay",
                    help="the service's own source: the replay stream at 60 frames/s, as `service serve` has "
                         "by default, or none (`--source none`: an API replica, as in deploy/compose.yaml)")
    ap.add_argument("--server-core", type=int, default=0)
    ap.add_argument("--client-core", type=int, default=1)
    ap.add_argument("--nice", type=int, default=0,
                    help="nice value of the server and load processes (e.g. -10 as root on a shared machine)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "jointangles-bench")
    ap.add_argument("--logs", default="", help="a directory for the servers' stderr")
    ap.add_argument("--json", default="", help="write every result to this file")
    ap.add_argument("--profile", default="", help="a directory for the servers' cProfile statistics (one "
                    "file per count and code; the profiler slows the server, so read shares, not times)")
    args = ap.parse_args()
    spec = json.loads(args.spec)
    if args.role == "server":
        serve(spec)
        return
    if args.role == "load":
        run_load(spec)
        return
    lm = landmarks(args.cache)
    print(f"landmarks: {len(lm['found'])} frames of demo_walk.mp4, a person in {int(lm['found'].sum())}; "
          f"{RATE_HZ:g} Hz per patient; server on core {args.server_core}, load on core {args.client_core}, "
          f"nice {args.nice}")
    print(HEADER)
    results: list[dict[str, Any]] = []
    trees = [("before", args.baseline.resolve()), ("after", ROOT)] if args.baseline else [("this", ROOT)]
    for fit, counts in ((False, args.patients), (True, args.fit)):
        for n in counts:
            for code, tree in trees:
                r = run_one(args, n, fit, tree)
                r["code"] = code
                results.append(r)
                print(row(r, code), flush=True)
                if r.get("stage_ms") and r["sent"]:
                    parts = " ".join(f"{k} {v:.3f}" for k, v in r["stage_ms"].items())
                    print(f"        server ms per frame by stage: {parts}; "
                          f"{r['frames_per_batch']:.1f} frames a batch")
                if r["refused"] or r["closed_after_ready"]:
                    print(f"        refused: {r['refused']}  closed after ready: {r['closed_after_ready']}")
                for reason in r.get("refused_last", []):
                    print(f"        last refused: {reason}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
