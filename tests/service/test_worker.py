"""The supervised worker process end to end: real processes, the real shared-memory ring.

Replays drive it deterministically; one test runs MediaPipe on the bundled clip live and one
pushes JPEG frames through it as a browser would.
"""

from __future__ import annotations

import itertools
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.extractor import extract_batch
from core.io.recording import Recording, load_recording, save_recording
from core.rig.landmark_rig import SEGMENTS
from core.synthetic import pose_from_angles
from core.tables import load_table
from service.capture.sources import Backoff
from service.capture.supervisor import PushResult, PushWorker, WorkerState, WorkerSupervisor
from service.capture.worker import DEMO_CLIP, WorkerConfig
from service.frames import RotationFrame
from service.shm.ring_buffer import RingReader
from tests.service.onnx_test_models import write_constant_estimator
from tests.service.serving import wait_for

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
_count = itertools.count()
FAST_BACKOFF = Backoff(initial=0.2, maximum=1.0)


def instance() -> str:
    return f"t{os.getpid()}-{next(_count)}"


def collect(reader: RingReader, until: Callable[[list[RotationFrame]], bool], timeout: float
            ) -> tuple[list[RotationFrame], int]:
    frames: list[RotationFrame] = []
    missed = 0
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not until(frames):
        new, lost = reader.read_new()
        frames += new
        missed += lost
        time.sleep(0.005)
    return frames, missed


def shm_names(prefix: str) -> list[str]:
    return sorted(n for n in os.listdir("/dev/shm") if n.startswith(prefix))


Factory = Callable[..., WorkerSupervisor]


@pytest.fixture
def supervisor_factory() -> Iterator[Callable[..., WorkerSupervisor]]:
    made: list[WorkerSupervisor] = []

    def make(config: WorkerConfig, **kw: object) -> WorkerSupervisor:
        sup = WorkerSupervisor(config, instance=instance(), backoff=FAST_BACKOFF,
                               **kw)  # type: ignore[arg-type]
        made.append(sup)
        return sup

    yield make
    for sup in made:
        sup.close()


def test_replay_reaches_the_ring_unchanged_and_ends(supervisor_factory: Factory) -> None:
    rec = load_recording(SQUAT)
    sup = supervisor_factory(WorkerConfig(source=f"replay:{SQUAT}", replay_speed=10.0, loop=False,
                                          table="soma_gemx"))
    reader = sup.reader()
    try:
        sup.start()
        frames, missed = collect(reader, lambda f: len(f) >= rec.n_frames, timeout=30)
    finally:
        reader.close()
    assert missed == 0 and len(frames) == rec.n_frames
    np.testing.assert_allclose(np.stack([f.R for f in frames]), rec.R, atol=1e-6)  # float32 in the ring
    np.testing.assert_array_equal([f.t for f in frames], rec.t)
    assert frames[0].info.segments == rec.segments and frames[0].info.table == "soma_gemx"
    np.testing.assert_allclose(frames[0].info.rest, rec.rest)
    wait_for(lambda: sup.health().state is WorkerState.ENDED, 10, "the replay to end")
    health = sup.health()
    assert health.restarts == 0 and health.report is not None and health.report.frames_out == rec.n_frames
    # what the service will extract from the ring equals the offline extraction of the file
    table = load_table("soma_gemx")
    live = extract_batch(table, np.stack([f.R for f in frames]), np.array([f.t for f in frames]),
                         segments=frames[0].info.segments, rest=frames[0].info.rest)
    offline = extract_batch(table, rec.R, rec.t, segments=rec.segments, rest=rec.rest)
    np.testing.assert_allclose(live.angles, offline.angles, atol=1e-3)


def test_a_killed_worker_is_restarted_and_leaves_one_segment(
        supervisor_factory: Factory) -> None:
    sup = supervisor_factory(WorkerConfig(source=f"replay:{SQUAT}", replay_speed=1.0, loop=True,
                                          table="soma_gemx"))
    name = sup.ring_name
    sup.start()
    wait_for(lambda: sup.health().state is WorkerState.RUNNING, 20, "the worker to run")
    first = sup.health().pid
    assert first is not None
    os.kill(first, signal.SIGKILL)
    wait_for(lambda: sup.health().restarts == 1, 10, "the supervisor to notice")
    assert "killed by signal 9" in sup.health().last_error
    wait_for(lambda: sup.health().state is WorkerState.RUNNING and sup.health().pid != first, 20,
             "the restarted worker")
    reader = sup.reader()
    try:
        frames, _ = collect(reader, lambda f: len(f) >= 10, timeout=10)
    finally:
        reader.close()
    assert len(frames) >= 10, "the restarted worker writes into the same ring"
    assert shm_names(name) == [name]
    sup.close()
    assert shm_names(name) == []


def test_a_worker_that_cannot_start_is_retried_with_its_reason(
        supervisor_factory: Factory, tmp_path: Path) -> None:
    sup = supervisor_factory(WorkerConfig(source="demo", estimator=f"onnx:{tmp_path / 'missing.json'}"))
    sup.start()
    wait_for(lambda: sup.health().restarts >= 2, 20, "two restarts")
    health = sup.health()
    assert health.state in (WorkerState.BACKOFF, WorkerState.STARTING)
    assert "cannot start demo -> onnx:" in health.last_error and "missing.json" in health.last_error


def test_switching_streams_at_run_time(supervisor_factory: Factory,
                                       tmp_path: Path) -> None:
    table = load_table("mediapipe_landmarks")
    t = np.arange(120) / 30.0
    R = pose_from_angles(table, {"knee_angle_r": 30 + 20 * np.sin(t)}, segments=SEGMENTS)
    other = tmp_path / "rig.npz"
    save_recording(other, Recording(R=R, t=t, segments=SEGMENTS, table="mediapipe_landmarks"))
    sup = supervisor_factory(WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", loop=True))
    reader = sup.reader()
    try:
        sup.start()
        frames, _ = collect(reader, lambda f: len(f) >= 5, timeout=20)
        assert frames and frames[-1].info.table == "soma_gemx"
        sup.switch(source=f"replay:{other}", table=None)
        frames, _ = collect(reader, lambda f: sum(x.info.table != "soma_gemx" for x in f) >= 5, timeout=20)
    finally:
        reader.close()
    tables = [f.info.table for f in frames]
    # frames the old worker wrote before it stopped may still be read first, never after
    first_new = tables.index("mediapipe_landmarks")
    assert set(tables[first_new:]) == {"mediapipe_landmarks"}
    new = frames[first_new]
    assert new.info.segments == SEGMENTS
    np.testing.assert_allclose(new.R, R[new.index], atol=1e-6)


def test_mediapipe_worker_on_the_bundled_clip(supervisor_factory: Factory) -> None:
    sup = supervisor_factory(WorkerConfig(source="demo"))
    reader = sup.reader()
    try:
        sup.start()
        frames, _ = collect(reader, lambda f: sum(x.valid for x in f) >= 40, timeout=60)
    finally:
        reader.close()
    valid = [f for f in frames if f.valid]
    assert len(valid) >= 40
    assert valid[0].info.estimator == "mediapipe-fit-full" and valid[0].info.table == "mediapipe_fit"
    assert valid[0].keypoints is not None and valid[0].keypoints.shape == (33, 3)
    ts = np.array([f.t for f in frames])
    # the first interval spans the model's warm-up, during which a paced source drops frames (more
    # of them on a loaded machine); after it, frames follow at about the clip's own rate
    steps = np.diff(ts)
    assert np.all(steps > 0) and np.all(steps[1:] < 0.5), "media times, paced like a camera"
    wait_for(lambda: (r := sup.health().report) is not None and r.estimate_ms is not None, 5, "a report")
    report = sup.health().report
    assert report is not None and report.source is not None and report.source.state.value == "live"
    assert report.frames_in >= report.frames_out > 0 and report.model_ms is not None


def test_pushed_jpeg_frames_take_the_same_path(supervisor_factory: Factory) -> None:
    cap = cv2.VideoCapture(str(DEMO_CLIP), cv2.CAP_FFMPEG)
    jpegs = []
    for i in range(60):
        ok, image = cap.read()
        assert ok
        if i >= 30:
            jpegs.append(cv2.imencode(".jpg", image)[1].tobytes())
    cap.release()
    sup = supervisor_factory(WorkerConfig(source="push"))
    reader = sup.reader()
    try:
        sup.start()
        wait_for(lambda: sup.health().state is WorkerState.RUNNING, 30, "the push worker")
        with pytest.raises(ValueError, match="not a JPEG"):
            sup.push(b"GIF89a not a jpeg at all", 1.0)
        t0 = time.monotonic()
        got: list[RotationFrame] = []
        for k, jpeg in enumerate(jpegs):
            sup.push(jpeg, t0 + k / 30)
            time.sleep(1 / 30)
            new, _ = reader.read_new()
            got += new
        more, _ = collect(reader, lambda f: len(f) >= 1, timeout=2)
        got += more
    finally:
        reader.close()
    assert len(got) >= 10
    # a person is in view in all of these clip frames; MediaPipe's first detections after start may
    # miss (and on a loaded machine fewer frames are estimated), so most, not nearly all, are poses
    assert sum(f.valid for f in got) >= 0.6 * len(got)
    pushed_times = {round(t0 + k / 30, 6) for k in range(len(jpegs))}
    assert {round(f.t, 6) for f in got} <= pushed_times, "each frame keeps the pusher's capture time"


def demo_jpegs(n: int, skip: int = 30) -> list[bytes]:
    cap = cv2.VideoCapture(str(DEMO_CLIP), cv2.CAP_FFMPEG)
    jpegs = []
    for i in range(skip + n):
        ok, image = cap.read()
        assert ok
        if i >= skip:
            jpegs.append(cv2.imencode(".jpg", image)[1].tobytes())
    cap.release()
    return jpegs


def until_done(worker: PushWorker, t: float, timeout: float = 20.0) -> PushResult:
    """Poll until the frame in flight (pushed at ``t``) is back or failed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        result = worker.poll()
        if result.failed or any(f.t == t for f in result.frames):
            assert not worker.busy
            return result
        time.sleep(0.002)
    raise AssertionError(f"frame t={t} neither came back nor failed within {timeout} s")


def test_a_push_worker_answers_each_frame_refuses_garbage_and_survives_a_kill() -> None:
    """One frame in flight: each comes back with its t, one that does not decode fails with the
    worker's reason, a SIGKILLed worker fails the frame in flight and is restarted; close()
    leaves no process and no segment."""
    jpegs = demo_jpegs(4)
    name = instance()
    worker = PushWorker(name)
    try:
        info = worker.start(60)
        assert info.estimator == "mediapipe-fit-full"
        pid = worker.health().pid
        assert pid is not None and pid != os.getpid()
        worker.submit(jpegs[0], 10.0)
        with pytest.raises(RuntimeError, match="in flight"):
            worker.submit(jpegs[1], 10.5)
        assert until_done(worker, 10.0).frames[-1].t == 10.0  # valid or not: one image is little
        sof = b"\xff\xc0\x00\x11\x08\x00\x10\x00\x10\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01"  # 16x16
        worker.submit(b"\xff\xd8" + sof + b"\x00" * 100 + b"\xff\xd9", 11.0)  # passes the header checks
        assert "do not decode" in until_done(worker, 11.0).failed
        worker.submit(jpegs[1], 12.0)
        assert until_done(worker, 12.0).frames[-1].t == 12.0
        worker.submit(jpegs[2], 13.0)
        os.kill(pid, signal.SIGKILL)
        result = until_done(worker, 13.0)
        assert result.failed.startswith("the estimator's worker process died") or result.frames
        wait_for(lambda: worker.ready, 60, "the restarted worker")
        assert worker.restarts == 1 and worker.health().pid != pid
        worker.submit(jpegs[3], 14.0)
        assert until_done(worker, 14.0).frames[-1].t == 14.0
        last = worker.health().pid
    finally:
        worker.close()
    assert last is not None and not Path(f"/proc/{last}").exists()
    assert shm_names(f"jointangles-{name}-") == []


def test_an_onnx_model_s_rotations_reach_the_ring_unchanged(supervisor_factory: Factory,
                                                             tmp_path: Path) -> None:
    files = write_constant_estimator(tmp_path)  # a test model: constant known rotations
    sup = supervisor_factory(WorkerConfig(source=str(DEMO_CLIP), estimator=f"onnx:{files.manifest}",
                                          loop=False, pace=False))
    reader = sup.reader()
    try:
        sup.start()
        frames, missed = collect(reader, lambda f: len(f) >= 161, timeout=60)
    finally:
        reader.close()
    assert missed == 0 and len(frames) == 161, "an unpaced file: every frame, none dropped"
    assert frames[0].info.estimator == "test model (constant rotations)"
    assert frames[0].info.segments == files.stream_segments
    for f in frames:
        assert f.valid, f.reason
        np.testing.assert_array_equal(f.R, files.expected_R)  # float32 values survive exactly
        assert f.root is not None
        np.testing.assert_allclose(f.root, files.translation_m, rtol=1e-6)
    np.testing.assert_allclose(np.diff([f.t for f in frames]), 1 / 30, atol=1e-6)
    wait_for(lambda: sup.health().state is WorkerState.ENDED, 10, "the end of the file")


def test_a_hung_worker_is_killed_and_restarted(supervisor_factory: Factory) -> None:
    sup = supervisor_factory(WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", loop=True),
                             stall_after_s=1.5)
    sup.start()
    wait_for(lambda: sup.health().state is WorkerState.RUNNING, 20, "the worker to run")
    first = sup.health().pid
    assert first is not None
    os.kill(first, signal.SIGSTOP)  # alive but silent, as if stuck in a driver
    wait_for(lambda: sup.health().restarts == 1, 10, "the watchdog")
    assert "stalled: no report for" in sup.health().last_error
    wait_for(lambda: sup.health().state is WorkerState.RUNNING and sup.health().pid != first, 20,
             "the replacement worker")
