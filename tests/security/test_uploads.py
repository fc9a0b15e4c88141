"""``POST /api/sessions/import`` costs nothing it should not, against a real uvicorn on loopback
(issue 12, finding 4): tables by shipped id only, never a server path (in the query or in the
uploaded recording), the declared size refused before the body is read, and an ``.npz`` refused
by its members' declared sizes before anything is decompressed.

Every test failed on the code before the fix (the path tables were opened, the oversized upload
was read whole, the bomb was decompressed).
"""

from __future__ import annotations

import contextlib
import io
import shutil
import socket
import struct
import sys
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from core.io.recording import load_recording
from core.tables import shipped_tables
from service.capture.supervisor import WorkerConfig
from service.server.app import create_app
from service.server.sessions.imports import MAX_IMPORT_ARRAY_BYTES, MAX_IMPORT_BYTES
from service.server.settings import Settings
from service.store import SqliteStore
from tests.service.serving import instance, running

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
PARAMS = {"subject": "P9", "exercise": "squats", "consent_by": "physio A"}
_opened: list[str] = []  # paths opened by this process while _watching is set
_watching = threading.Event()


def _audit(event: str, args: tuple[Any, ...]) -> None:
    if event == "open" and _watching.is_set() and isinstance(args[0], str | Path):
        _opened.append(str(args[0]))


sys.addaudithook(_audit)  # the server runs in this process (a uvicorn thread): it sees its opens


@pytest.fixture(scope="module")
def addr(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    store = SqliteStore(tmp_path_factory.mktemp("data"))
    source = WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", loop=True)
    app = create_app(settings=Settings(no_auth=True, instance=instance()), store=store, source=source)
    try:
        with running(app) as a:
            yield a
    finally:
        store.close()


def post_import(addr: str, params: dict[str, str], body: bytes) -> httpx.Response:
    with httpx.Client(base_url=f"http://{addr}", timeout=60) as http:
        return http.post("/api/sessions/import", params={**PARAMS, **params}, content=body)


def a_table_file(tmp_path: Path) -> Path:
    """A valid table document at a path of its own (a copy of a shipped one)."""
    path = tmp_path / "mine.json"
    shutil.copy(shipped_tables()["soma_gemx"], path)
    return path


@pytest.mark.parametrize("where", ["a table file", "/etc/passwd", "/"])
def test_a_table_query_is_a_shipped_id_never_a_path(addr: str, tmp_path: Path, where: str) -> None:
    path = str(a_table_file(tmp_path)) if where == "a table file" else where
    _opened.clear()
    _watching.set()
    try:
        answer = post_import(addr, {"table": path}, SQUAT.read_bytes())
    finally:
        _watching.clear()
    assert answer.status_code == 422, answer.text
    detail = answer.json()["detail"]
    assert all(t in detail for t in shipped_tables()), detail
    assert path not in _opened, f"the server opened {path}"


def test_the_table_named_inside_a_recording_is_a_shipped_id_never_a_path(addr: str, tmp_path: Path) -> None:
    path = str(a_table_file(tmp_path))
    with np.load(SQUAT) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["table"] = np.array(path)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    _opened.clear()
    _watching.set()
    try:
        answer = post_import(addr, {}, buf.getvalue())
    finally:
        _watching.clear()
    assert answer.status_code == 422, answer.text
    assert all(t in answer.json()["detail"] for t in shipped_tables())
    assert path not in _opened, f"the server opened {path}"


def raw_request(addr: str, head: str, body: bytes, timeout: float = 5.0) -> tuple[int, bytes]:
    """Send a request's head and part of its body; the status and what came back within ``timeout``."""
    host, port = addr.split(":")
    with socket.create_connection((host, int(port)), timeout=timeout) as s:
        s.sendall(head.encode() + body)
        data = b""
        deadline = time.monotonic() + timeout
        while b"\r\n\r\n" not in data and time.monotonic() < deadline:
            try:
                chunk = s.recv(65536)
            except TimeoutError:
                break
            if not chunk:
                break
            data += chunk
        time.sleep(0.2)  # the rest of a short answer
        s.settimeout(0.5)
        with contextlib.suppress(TimeoutError, ConnectionError):
            data += s.recv(65536)
    assert data.startswith(b"HTTP/1.1 "), f"no answer within {timeout} s (got {data[:80]!r})"
    return int(data.split(b" ", 2)[1]), data


def import_head(addr: str, length: str) -> str:
    query = "&".join(f"{k}={v.replace(' ', '%20')}" for k, v in PARAMS.items())
    return (f"POST /api/sessions/import?{query} HTTP/1.1\r\nHost: {addr}\r\n"
            f"Content-Type: application/octet-stream\r\n{length}\r\n")


def test_a_declared_size_over_the_limit_is_refused_before_the_body_is_read(addr: str) -> None:
    head = import_head(addr, f"Content-Length: {MAX_IMPORT_BYTES + 1}\r\n")
    status, data = raw_request(addr, head, bytes(4096))  # 4 KiB sent of the 512 MiB declared
    assert status == 413, data
    assert str(MAX_IMPORT_BYTES) in data.decode(errors="replace")


def test_an_upload_without_a_declared_size_is_refused(addr: str) -> None:
    head = import_head(addr, "Transfer-Encoding: chunked\r\n")
    status, data = raw_request(addr, head, b"10\r\n" + bytes(16) + b"\r\n0\r\n\r\n")
    assert status == 411, data
    assert b"Content-Length" in data


def deflated_zeros(prefix: bytes, size: int) -> tuple[bytes, int]:
    """A raw deflate stream of ``prefix`` then zeros up to ``size`` bytes, and its CRC-32, built
    without compressing ``size`` bytes: each fully flushed MiB of zeros compresses alike."""
    mib = 1 << 20
    assert size % mib == 0 and len(prefix) < mib
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = c.compress(prefix + bytes(mib - len(prefix))) + c.flush(zlib.Z_FULL_FLUSH)
    zeros = c.compress(bytes(mib)) + c.flush(zlib.Z_FULL_FLUSH)
    crc = zlib.crc32(prefix + bytes(mib - len(prefix)))
    block = bytes(mib)
    for _ in range(size // mib - 1):
        crc = zlib.crc32(block, crc)
    return first + zeros * (size // mib - 1) + c.flush(), crc


def zip_of(name: str, data: bytes, crc: int, size: int) -> bytes:
    """A one-member deflated zip archive (the layout ``numpy.savez_compressed`` writes)."""
    n = name.encode()
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(data), size, len(n), 0) + n
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0x21, crc, len(data), size,
                          len(n), 0, 0, 0, 0, 0, 0) + n
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), len(local) + len(data), 0)
    return local + data + central + end


def resident_bytes() -> int:
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096


def test_an_npz_bomb_is_refused_by_its_declared_size_without_being_decompressed(addr: str) -> None:
    frames = MAX_IMPORT_ARRAY_BYTES // (30 * 9 * 8) + 1000  # R [T, 30, 3, 3] float64: over the limit
    size = ((frames * 30 * 72 + 256) // (1 << 20) + 1) << 20
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (frames, 30, 3, 3)})
    data, crc = deflated_zeros(header.getvalue(), size)
    bomb = zip_of("R.npy", data, crc, size)
    assert len(bomb) < size // 500, "a bomb: small on the wire, large once inflated"
    peak, stop = [resident_bytes()], threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak.append(resident_bytes())
            time.sleep(0.005)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        answer = post_import(addr, {"table": "soma_gemx"}, bomb)
    finally:
        stop.set()
        sampler.join()
    grown = max(peak) - peak[0]
    assert grown < 64 << 20, f"the server grew by {grown >> 20} MiB ({answer.status_code}: {answer.text})"
    assert answer.status_code == 413, answer.text
    assert "R" in answer.json()["detail"] and str(MAX_IMPORT_ARRAY_BYTES) in answer.json()["detail"]


def test_a_normal_recording_still_imports(addr: str) -> None:
    answer = post_import(addr, {"table": "soma_gemx"}, SQUAT.read_bytes())
    assert answer.status_code == 201, answer.text
    assert answer.json()["n_frames"] == load_recording(SQUAT).n_frames
