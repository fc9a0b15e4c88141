"""An impossible angle through the live service (real uvicorn on loopback, a replay source): it is
blanked and flagged in the live frames, counted in the stored summary, and blanked and counted in
the CSV and .mot exports (docs/conventions.md "Plausibility")."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import httpx
import numpy as np
from websockets.sync.client import connect

from core.io.motfile import read_mot
from core.io.recording import Recording, save_recording
from core.limits import load_joint_limits
from core.synthetic import pose_from_angles, squat_angles
from core.tables import load_table
from service.capture.worker import WorkerConfig
from service.server.app import create_app
from service.server.protocol import decode_frame
from service.server.settings import Settings
from service.store import SqliteStore
from tests.service.serving import CONSENT, instance, running, wait_ready

TABLE = load_table("soma_gemx")
SEGMENTS = tuple(TABLE.skeleton.roles.values())
N, RATE = 240, 30.0
SPIKES = (60, 61, 62, 180)  # per loop of the recording: the right knee hyperextended to -60 degrees


def spiky_squats(path: Path) -> Path:
    """4 s of squats at 30 Hz whose right knee jumps to -60 degrees (limits [-30, 170]) at SPIKES."""
    t = np.arange(N) / RATE
    targets = squat_angles(t, reps=2, duration_s=N / RATE)
    knee = np.array(targets["knee_angle_r"], dtype=np.float64)
    knee[list(SPIKES)] = -60.0
    targets["knee_angle_r"] = knee
    rest = np.broadcast_to(np.eye(3), (len(SEGMENTS), 3, 3)).copy()
    R = pose_from_angles(TABLE, targets, segments=SEGMENTS, rest=rest)
    save_recording(path, Recording(R=R, t=t, segments=SEGMENTS, rest=rest, up=np.array(TABLE.skeleton.up),
                                   body_model=TABLE.body_model, table=TABLE.id, source="test: spiky squats"))
    return path


def test_an_impossible_knee_is_blanked_and_counted_live_in_the_summary_and_the_exports(
        store: SqliteStore, tmp_path: Path) -> None:
    source = WorkerConfig(source=f"replay:{spiky_squats(tmp_path / 'spiky.npz')}", table=TABLE.id,
                          replay_speed=2.0, loop=True)
    app = create_app(settings=Settings(no_auth=True, instance=instance()), store=store, source=source)
    lo, hi = load_joint_limits().range("knee_angle_r")
    with running(app) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
        wait_ready(http)
        sid = http.post("/api/sessions", json={"subject": "P9", "exercise": "squats",
                                               "consent": CONSENT}).json()["id"]
        assert http.post(f"/api/sessions/{sid}/start").status_code == 200
        with connect(f"ws://{addr}/ws/live?format=json") as ws:
            hello = json.loads(ws.recv(timeout=30))
            names = [c["name"] for c in hello["channels"]]
            knee = names.index("knee_angle_r")
            assert hello["channels"][knee]["plausible"] == [lo, hi]
            frames, deadline = [], time.monotonic() + 6.0  # 1.5 loops of the recording at 2x
            while time.monotonic() < deadline:
                message = ws.recv(timeout=10)
                if isinstance(message, str) and json.loads(message)["type"] == "hello":
                    continue
                frames.append(decode_frame(message))
        stopped = http.post(f"/api/sessions/{sid}/stop").json()
        summary = http.get(f"/api/sessions/{sid}/summary").json()
        exports = {(fmt, series): http.get(f"/api/sessions/{sid}/angles.{fmt}", params={"series": series})
                   for fmt in ("csv", "mot") for series in ("raw", "filtered")}

    # the live frames: the spikes are flagged and sent as null, never as a number
    flagged = [f for f in frames if f["implausible"]]
    assert flagged, "the recording's spikes passed while we watched"
    assert all(f["implausible"] == [knee] and math.isnan(f["angles"][knee]) and f["valid"] for f in flagged)
    shown = np.array([f["angles"][knee] for f in frames])
    assert np.nanmin(shown) >= lo and np.nanmax(shown) <= hi
    assert np.isfinite(shown).mean() > 0.9

    # the summary: counted per channel, and the spike is not in the ROM
    q = summary["quality"]
    counted = q["implausible_samples"]["knee_angle_r"]
    assert counted >= 1 and q["implausible_total"] == counted
    assert all(n == 0 for name, n in q["implausible_samples"].items() if name != "knee_angle_r")
    stats = next(c for c in summary["channels"] if c["name"] == "knee_angle_r")
    assert stats["min_deg"] >= lo and stats["min_deg"] > -10.0, "the -60 spikes are not part of the ROM"
    assert stats["n_valid"] <= stopped["n_frames"] - counted

    # the exports: empty in CSV, NaN in .mot, and the same count in their headers
    col = 1 + stopped["channels"].index("knee_angle_r")
    for (fmt, series), response in exports.items():
        assert response.status_code == 200
        header = json.loads(response.headers["X-Implausible-Samples"])
        assert header == {"knee_angle_r": counted}, (fmt, series)
        assert response.headers["X-Implausible-Total"] == str(counted)
        if fmt == "csv":
            cells = [row.split(",")[col] for row in response.text.splitlines()[1:]]
            assert sum(c == "" for c in cells) >= counted
            values = np.array([float(c) for c in cells if c])
        else:
            path = tmp_path / f"{series}.mot"
            path.write_text(response.text, encoding="utf-8")
            column = read_mot(path).column("knee_angle_r")
            assert np.isnan(column).sum() >= counted
            values = column[np.isfinite(column)]
        assert values.min() >= lo and values.max() <= hi, (fmt, series)
