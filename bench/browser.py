"""The pages' figures, measured by the live page itself in headless Chromium (Debian's).

    .venv/bin/python bench/browser.py [--seconds 20] [--loads 3]

Runs ``python -m service`` (no-auth, loopback) on a replay of the squat example (so the server's
own source costs almost nothing) and Chromium with the bundled walking clip as its camera, then:

- **server camera** (``/live``, the replay): time from navigation start to the first rendered
  angle (``performance.now()`` at that render; median of ``--loads`` page loads, the first one
  cold) and the frames rendered per second; then the same with a 60 frames/s replay (is the
  page 60 Hz capable?);
- **webcam, pose in the browser** (``/live?source=webcam``: MediaPipe Pose full, WASM CPU, in
  the page; landmarks over ``/ws/ingest``): MediaPipe frames/s in the page, frames rendered/s,
  the page's own capture-to-render delay (median of the last 120 frames; both ends on the page's
  clock), first angle after load;
- **webcam, JPEG to the server** (``/live?source=jpeg``, ``/ws/camera``): the same, and

for both webcam paths the server's CPU per connected patient: the CPU time (user + system,
all threads) of the server process alone (not its replay worker, not Chromium) over
``--seconds`` with the patient connected, less the same span with nobody connected, as a
share of one core.

Chromium and the server share this machine's cores, so the browser's MediaPipe competes with
the server's; the figures are for this 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.browser.chromium import (  # noqa: E402 - the repository root must be importable first
    DEMO_CLIP,
    LOOPBACK_FLAGS,
    chromium_executable,
    fake_camera_flags,
    y4m_from_video,
)
from tests.service.serving import free_port  # noqa: E402

SQUAT = ROOT / "examples" / "squat_soma.npz"
TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of one process (all its threads, not its children)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def squats_60hz(path: Path) -> Path:
    """The squat example's motion at 60 frames/s (a 60 Hz stream for the chart's redraw rate)."""
    from core.io.recording import Recording, save_recording
    from core.synthetic import pose_from_angles, squat_angles
    from core.tables import load_table

    table = load_table("soma_gemx")
    segments = tuple(table.skeleton.roles.values())
    t = np.arange(600) / 60.0
    R = pose_from_angles(table, squat_angles(t, reps=3, duration_s=10.0), segments=segments)
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3)).copy()
    save_recording(path, Recording(R=R, t=t, segments=segments, root=np.tile([0.0, -0.9, 3.0], (600, 1)),
                                   rest=rest, body_model="SOMA", source="synthetic: 60 Hz squats (bench)"))
    return path


def start_server(port: int, data: Path, recording: Path = SQUAT,
                 instance: str = "a") -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "--source", f"replay:{recording}", "--table", "soma_gemx",
         "--no-auth", "--port", str(port), "--data-dir", str(data),
         "--instance", f"bench-browser-{os.getpid()}-{instance}",
         "--log-level", "warning"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return proc
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("the server did not start")


def first_angle(page: Any, url: str) -> float:
    page.goto(url)
    page.wait_for_function("window.live && window.live.diag.loadToFirstAngleMs !== null", timeout=60000)
    return float(page.evaluate("window.live.diag.loadToFirstAngleMs"))


def measure_path(browser: Any, base: str, source: str, server_pid: int, seconds: float, idle_cpu: float
                 ) -> dict[str, Any]:
    context = browser.new_context(viewport={"width": 1280, "height": 720}, permissions=["camera"])
    page = context.new_page()
    load_ms = first_angle(page, f"{base}/live?source={source}&exercise=squat")
    page.wait_for_timeout(3000)  # settle: model warm, sockets steady
    c0, w0 = cpu_seconds(server_pid), time.monotonic()
    n0 = page.evaluate("window.live.diag.framesRendered")
    page.wait_for_timeout(seconds * 1000)
    c1, w1 = cpu_seconds(server_pid), time.monotonic()
    diag = page.evaluate("window.live.diag")
    context.close()
    busy = (c1 - c0) / (w1 - w0)
    return {"path": source, "load_to_first_angle_ms": load_ms,
            "rendered_fps": (diag["framesRendered"] - n0) / (w1 - w0), "pose_fps": diag["poseFps"],
            "e2e_p50_ms": diag["e2eP50Ms"], "server_cpu_core": busy - idle_cpu, "sent_kib_s":
            diag["sentBytes"] / 1024 / max(1e-9, (w1 - w0 + 3 + load_ms / 1000))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--loads", type=int, default=3)
    args = ap.parse_args()
    exe = chromium_executable()
    if exe is None:
        raise SystemExit("Chromium not found (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="bench-browser-"))
    clip = y4m_from_video(DEMO_CLIP, tmp / "camera.y4m")
    port = free_port()
    server = start_server(port, tmp / "data")
    base = f"http://127.0.0.1:{port}"
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, headless=True,
                                        args=[*LOOPBACK_FLAGS, *fake_camera_flags(clip)])
            time.sleep(2.0)
            c0, w0 = cpu_seconds(server.pid), time.monotonic()
            time.sleep(args.seconds / 2)
            idle = (cpu_seconds(server.pid) - c0) / (time.monotonic() - w0)
            page = browser.new_page(viewport={"width": 1280, "height": 720})
            loads = [first_angle(page, f"{base}/live?exercise=squat") for _ in range(args.loads)]
            n0, t0 = page.evaluate("window.live.diag.framesRendered"), time.monotonic()
            page.wait_for_timeout(5000)
            fps = (page.evaluate("window.live.diag.framesRendered") - n0) / (time.monotonic() - t0)
            page.close()
            rows = [measure_path(browser, base, path, server.pid, args.seconds, idle)
                    for path in ("webcam", "jpeg")]
            server.send_signal(signal.SIGTERM)
            server.wait(30)
            port60 = free_port()
            server = start_server(port60, tmp / "data60", squats_60hz(tmp / "squats60.npz"), "b")
            page = browser.new_page(viewport={"width": 1280, "height": 720})
            first_angle(page, f"http://127.0.0.1:{port60}/live?exercise=squat")
            page.wait_for_timeout(2000)
            n0, t0 = page.evaluate("window.live.diag.framesRendered"), time.monotonic()
            page.wait_for_timeout(5000)
            fps60 = (page.evaluate("window.live.diag.framesRendered") - n0) / (time.monotonic() - t0)
            browser.close()
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)
    print(f"Chromium {exe}; server idle (replay source, nobody connected): {100 * idle:.1f} % of a core")
    print(f"server camera (/live, replay at 30 fps): first angle {statistics.median(loads):.0f} ms after "
          f"navigation (median of {len(loads)}: {', '.join(f'{x:.0f}' for x in loads)}), "
          f"{fps:.1f} frames rendered/s")
    print(f"server stream at 60 frames/s: {fps60:.1f} frames rendered/s (numbers and chart)")
    print("| path | first angle after load | pose in page | rendered | capture->render p50 "
          "| server CPU per patient | sent |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        pose = "-" if r["pose_fps"] is None else f"{r['pose_fps']:.1f} fps"
        e2e = "-" if r["e2e_p50_ms"] is None else f"{r['e2e_p50_ms']:.0f} ms"
        print(f"| {r['path']} | {r['load_to_first_angle_ms']:.0f} ms | {pose} | {r['rendered_fps']:.1f} fps "
              f"| {e2e} | {100 * r['server_cpu_core']:.1f} % of a core | {r['sent_kib_s']:.0f} KiB/s |")


if __name__ == "__main__":
    main()
