"""Debian's Chromium for the page tests and the browser benchmark: where it is, the flags that
keep it on loopback, and a fake-camera clip (shared by tests/browser and bench/browser.py)."""

from __future__ import annotations

import ipaddress
import os
import shutil
from pathlib import Path

__all__ = ["DEMO_CLIP", "LOOPBACK_FLAGS", "chromium_executable", "chromium_pids", "fake_camera_flags",
           "outside_sockets", "y4m_from_video"]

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


def _peers(table: str) -> dict[int, tuple[ipaddress.IPv4Address | ipaddress.IPv6Address, int]]:
    """Socket inode -> (remote address, port) of each socket in ``/proc/net/<table>`` with a peer."""
    out: dict[int, tuple[ipaddress.IPv4Address | ipaddress.IPv6Address, int]] = {}
    try:
        lines = Path(f"/proc/net/{table}").read_text().splitlines()[1:]
    except OSError:
        return out
    for line in lines:
        fields = line.split()
        hexaddr, _, hexport = fields[2].partition(":")
        raw = bytes.fromhex(hexaddr)  # 32-bit words in host (little-endian) order
        addr = ipaddress.ip_address(b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4)))
        port = int(hexport, 16)
        if port or not addr.is_unspecified:
            out[int(fields[9])] = (addr, port)
    return out


def _loopback(addr: ipaddress.IPv4Address | ipaddress.IPv6Address) -> bool:
    mapped = getattr(addr, "ipv4_mapped", None)
    return addr.is_loopback or (mapped is not None and mapped.is_loopback)


def outside_sockets(pids: list[int]) -> set[str]:
    """The non-loopback peers of the sockets that processes ``pids`` hold now (TCP and UDP)."""
    inodes: set[int] = set()
    for pid in pids:
        try:
            fds = list(Path(f"/proc/{pid}/fd").iterdir())
        except OSError:  # the process ended
            continue
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:  # closed meanwhile
                continue
            if target.startswith("socket:["):
                inodes.add(int(target[8:-1]))
    peers: dict[int, str] = {}
    for table in ("tcp", "tcp6", "udp", "udp6"):
        peers.update({i: f"{table} {a}:{p}" for i, (a, p) in _peers(table).items() if not _loopback(a)})
    return {peers[i] for i in inodes if i in peers}


def chromium_pids() -> list[int]:
    """Pids of the Chromium processes running now (the browser and its children)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                exe = os.readlink(proc / "exe")
            except OSError:
                continue
            if "chromium" in exe or exe.endswith("/chrome"):
                pids.append(int(proc.name))
    return pids
