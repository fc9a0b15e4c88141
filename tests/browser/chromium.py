"""Debian's Chromium for the page tests and the browser benchmark: where it is, the flags that
keep it on loopback, and a fake-camera clip (shared by tests/browser and bench/browser.py)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

__all__ = ["DEMO_CLIP", "LOOPBACK_FLAGS", "chromium_executable", "fake_camera_flags", "y4m_from_video"]

ROOT = Path(__file__).resolve().parents[2]
DEMO_CLIP = ROOT / "service" / "assets" / "demo_walk.mp4"

LOOPBACK_FLAGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-default-apps",
    "--disable-sync",
    "--no-pings",
    "--disable-quic",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
    "--enable-unsafe-swiftshader",  # WebGL2 must exist for MediaPipe's first pipeline step
]


def chromium_executable() -> str | None:
    path = os.environ.get("JOINTANGLES_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    return path if Path(path).exists() else None


def fake_camera_flags(clip: Path) -> list[str]:
    """Chromium's camera replaced by ``clip`` (.y4m or .mjpeg), with the permission granted."""
    return ["--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
            f"--use-file-for-fake-video-capture={clip}"]


def y4m_from_video(video: Path, out: Path, *, size: tuple[int, int] = (640, 360)) -> Path:
    """The clip as a .y4m file (I420, 30 fps) for Chromium's ``--use-file-for-fake-video-capture``."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    w, h = size
    with out.open("wb") as f:
        f.write(f"YUV4MPEG2 W{w} H{h} F30:1 Ip A1:1 C420jpeg\n".encode())
        n = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            small = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
            yuv = cv2.cvtColor(small, cv2.COLOR_BGR2YUV_I420)
            f.write(b"FRAME\n")
            f.write(yuv.tobytes())
            n += 1
    cap.release()
    if n == 0:
        raise RuntimeError(f"could not read any frame of {video}")
    return out
