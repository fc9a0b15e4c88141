"""The reference client (service/cli/client.py) against the real service on loopback, and its parts."""

from __future__ import annotations

import csv
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.frames import Close
from websockets.sync.client import connect

from core.extractor import extract_batch
from core.io.recording import load_recording
from core.tables import load_table
from service.capture.worker import WorkerConfig
from service.cli.client import (
    KEY_ENV,
    ClientError,
    CsvRecorder,
    Result,
    check_close,
    hello_summary,
    main,
    stream_url,
)
from service.server.app import create_app
from service.server.settings import Settings
from service.store import Role, SqliteStore
from tests.service.serving import running

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
_count = itertools.count()


def settings(**kw: object) -> Settings:
    return Settings(instance=f"c{os.getpid()}-{next(_count)}", **kw)  # type: ignore[arg-type]


def replay(*, loop: bool, speed: float = 4.0) -> WorkerConfig:
    return WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", replay_speed=speed, loop=loop)


def test_records_frames_to_csv_with_the_hellos_channels_in_order(
        store: SqliteStore, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "angles.csv"
    app = create_app(settings=settings(no_auth=True), store=store, source=replay(loop=False))
    with running(app) as addr:
        rc = main([f"ws://{addr}/ws/live", "--frames", "50", "--out", str(out), "--timeout", "30"])
        with connect(f"ws://{addr}/ws/live?format=json") as ws:  # a late client gets the hello too
            hello = json.loads(ws.recv(timeout=30))
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    names = [c["name"] for c in hello["channels"]]
    assert names == [c.name for c in load_table("soma_gemx").channels]
    with out.open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["time", *names]
    assert len(rows) == 51 and all(len(r) == len(names) + 1 for r in rows[1:])
    t = np.array([float(r[0]) for r in rows[1:]])
    rec = load_recording(SQUAT)
    k0 = int(np.argmin(np.abs(rec.t - t[0])))
    np.testing.assert_allclose(t, rec.t[k0:k0 + 50], atol=1e-6, err_msg="in order, none missing")
    offline = extract_batch(load_table("soma_gemx"), rec.R, rec.t, segments=rec.segments, rest=rec.rest)
    angles = np.array([[np.nan if v == "" else float(v) for v in r[1:]] for r in rows[1:]])
    np.testing.assert_allclose(angles, offline.angles[k0:k0 + 50], atol=1e-3, equal_nan=True)
    assert "gap:" not in printed.err
    assert "table soma_gemx" in printed.out and "published, clinical" in printed.out
    assert printed.out.strip().splitlines()[-1].startswith("50 frames")


@contextmanager
def client(*args: str, key: str) -> Iterator[subprocess.Popen[str]]:
    """``python -m service.cli.client ARGS`` with the key in the environment; killed if still running."""
    env = {**os.environ, KEY_ENV: key, "PYTHONPATH": str(ROOT)}
    with subprocess.Popen([sys.executable, "-m", "service.cli.client", *args], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT) as proc:
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()


def test_refused_without_a_key_then_prints_frames_until_ctrl_c(store: SqliteStore, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    key = store.create_api_key(name="client test", role=Role.CLINICIAN)[1]
    app = create_app(settings=settings(), store=store, source=replay(loop=True, speed=1.0))
    out = tmp_path / "live.csv"
    deadline = time.monotonic() + 90
    with running(app) as addr:
        assert main([addr, "--frames", "1"]) == 1
        assert "HTTP 403" in capsys.readouterr().err
        with client(f"http://{addr}", "--format", "json", key=key) as proc:
            assert proc.stdout is not None
            seen: list[str] = []
            while sum(line.startswith("seq") for line in seen) < 5 and time.monotonic() < deadline:
                line = proc.stdout.readline()
                if not line:
                    break
                seen.append(line)
            proc.send_signal(signal.SIGINT)
            rest, err = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "Traceback" not in err, err
        # --out as well: Ctrl-C leaves a complete file
        with client(addr, "--out", str(out), key=key) as rec:
            while (not out.exists() or out.read_text().count("\n") < 5) and time.monotonic() < deadline:
                assert rec.poll() is None, rec.communicate()
                time.sleep(0.05)
            rec.send_signal(signal.SIGINT)
            rec_out, rec_err = rec.communicate(timeout=30)
        assert rec.returncode == 0 and "Traceback" not in rec_err, rec_err
    assert any(line.startswith("connected to ws://") and "format=json" in line for line in seen)
    frames = [line for line in seen if line.startswith("seq")]
    assert len(frames) >= 5 and "hip_flexion_r" in frames[0] and "knee_angle_r" in frames[0]
    assert "(interrupted)" in rest.strip().splitlines()[-1]
    lines = out.read_text().splitlines()
    assert len(lines) >= 5 and lines[0].startswith("time,pelvis_tilt,")
    assert all(len(line.split(",")) == 37 for line in lines)
    assert f"-> {out}" in rec_out


def test_the_hello_summary_says_not_validated() -> None:
    hello = {"type": "hello", "protocol": 1, "stream": "live", "estimator": "mediapipe-pose-full",
             "nominal_rate_hz": 30.0, "filter": {"kind": "butterworth", "cutoff_hz": 6.0},
             "table": {"id": "mediapipe_geometric", "version": "0.1.0", "status": "geometric",
                       "clinical": False, "body_model": "mediapipe"},
             "channels": [{"name": "knee_angle_r", "clinical": False},
                          {"name": "knee_angle_l", "clinical": False}],
             "warning": "table mediapipe_geometric is geometric: NOT VALIDATED, not for clinical use"}
    text = "\n".join(hello_summary(hello))
    assert "*** NOT VALIDATED: table mediapipe_geometric is geometric" in text
    assert "2 channels, 0 clinical (NOT VALIDATED" in text
    assert "informational: knee_angle_r, knee_angle_l" in text
    assert "~30 Hz, filter butterworth 6 Hz" in text


def test_urls_gaps_closes_and_a_layout_change(tmp_path: Path) -> None:
    assert stream_url("127.0.0.1:8000", "msgpack") == "ws://127.0.0.1:8000/ws/live?format=msgpack"
    assert stream_url("https://kiosk.example/ws/streams/a?format=json", None, "t1") == \
        "wss://kiosk.example/ws/streams/a?format=json&ticket=t1"
    with pytest.raises(ClientError, match="not a WebSocket URL"):
        stream_url("ftp://x/ws/live")
    r = Result()
    assert [r.count(s) for s in (5, 6, 9)] == [None, None, "gap: seq 6 -> 9 (2 frames missed)"]
    assert (r.frames, r.missed, r.gaps, r.first_seq, r.last_seq) == (3, 2, 1, 5, 9)
    with pytest.raises(ClientError, match=r"1013 .*may reconnect"):
        check_close(ConnectionClosed(Close(1013, "too slow"), None), r, None)
    check_close(ConnectionClosed(Close(1001, ""), None), r, None)  # the server shut down: a normal end
    with pytest.raises(ClientError, match="after 3 frames"):  # ... but not before --frames N
        check_close(ConnectionClosed(Close(1001, ""), None), r, 10)
    rec = CsvRecorder(tmp_path / "a.csv")
    assert rec.start(["x", "y"]) == tmp_path / "a.csv"
    rec.write(0.5, [1.0, float("nan")])
    assert rec.start(["x", "y"]) is None  # the same layout: same file
    assert rec.start(["x"]) == tmp_path / "a-2.csv"
    rec.write(0.6, [2.0])
    rec.close()
    assert (tmp_path / "a.csv").read_text() == "time,x,y\n0.500000,1.000000,\n"
    assert (tmp_path / "a-2.csv").read_text() == "time,x\n0.600000,2.000000\n"
