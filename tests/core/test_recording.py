"""The .npz recording format: round trip, and every malformed file named by its key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.io.recording import Recording, RecordingError, load_recording, save_recording
from core.rotations import matrix_from_rotvec


def recording(T: int = 5, J: int = 2) -> Recording:
    R = np.broadcast_to(np.eye(3), (T, J, 3, 3)).copy()
    return Recording(R=R, t=np.arange(T) / 30.0, segments=tuple(f"s{j}" for j in range(J)),
                     root=np.zeros((T, 3)), rest=np.broadcast_to(np.eye(3), (J, 3, 3)).copy(),
                     up=np.array([0.0, -1.0, 0.0]), body_model="SOMA", source="test")


def test_round_trip(tmp_path: Path) -> None:
    rec = recording()
    path = tmp_path / "r.npz"
    save_recording(path, rec)
    back = load_recording(path)
    for key in ("R", "t", "root", "rest", "up"):
        np.testing.assert_array_equal(getattr(back, key), getattr(rec, key))
    assert back.segments == rec.segments and back.body_model == "SOMA" and back.source == "test"
    save_recording(path, Recording(R=rec.R, t=rec.t, segments=rec.segments), float32=True)
    minimal = load_recording(path)
    assert minimal.root is None and minimal.rest is None and minimal.R.dtype == np.float64


def write(tmp_path: Path, **arrays: object) -> Path:
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


@pytest.mark.parametrize(("arrays", "message"), [
    ({"t": np.arange(3.0), "segments": np.array(["a"])}, r"bad\.npz: R: required key is missing"),
    ({"R": np.zeros((3, 1, 3, 3)), "t": np.arange(4.0), "segments": np.array(["a"])},
     r"bad\.npz: R: expected shape \[T, J, 3, 3\] = \[4, 1, 3, 3\]"),
    ({"R": np.zeros((3, 1, 3, 3)), "t": np.arange(3.0), "segments": np.array([1])},
     r"segments: expected \[J\] strings"),
    ({"R": np.zeros((3, 2, 3, 3)), "t": np.arange(3.0), "segments": np.array(["a", "a"])},
     r"segments: duplicate names \['a'\]"),
    ({"R": np.zeros((3, 1, 3, 3)), "t": np.arange(3.0), "segments": np.array(["a"]),
      "root": np.zeros((3, 2))}, r"root: expected shape \[3, 3\]"),
    ({"R": np.zeros((3, 1, 3, 3)), "t": np.arange(3.0), "segments": np.array(["a"]),
      "fps": np.array(30)}, r"unknown key\(s\) \['fps'\]"),
    ({"R": np.array(["x"] * 9).reshape(1, 1, 3, 3), "t": np.arange(1.0), "segments": np.array(["a"])},
     r"R: expected numbers, got dtype <U1"),
])
def test_malformed_files_name_the_key(tmp_path: Path, arrays: dict, message: str) -> None:
    with pytest.raises(RecordingError, match=message):
        load_recording(write(tmp_path, **arrays))


def test_pickles_are_refused(tmp_path: Path) -> None:
    path = write(tmp_path, R=np.zeros((1, 1, 3, 3)), t=np.arange(1.0),
                 segments=np.array([{"a": 1}], dtype=object))
    with pytest.raises(RecordingError, match=r"not a readable \.npz recording"):
        load_recording(path)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such file"):
        load_recording(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(RecordingError, match=r"junk\.npz: not a readable \.npz recording"):
        load_recording(junk)


def test_keypoints_confidence_and_table_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    T, J, K = 5, 2, 4
    R = matrix_from_rotvec(rng.normal(size=(T, J, 3)))
    rec = Recording(R=R, t=np.arange(T) / 30.0, segments=("a", "b"), table="mediapipe_landmarks",
                    keypoints=rng.uniform(0, 640, (T, K, 3)), kp_names=("k0", "k1", "k2", "k3"),
                    confidence=rng.uniform(0, 1, (T, J)))
    save_recording(tmp_path / "k.npz", rec)
    back = load_recording(tmp_path / "k.npz")
    assert back.table == "mediapipe_landmarks" and back.kp_names == rec.kp_names
    np.testing.assert_array_equal(back.keypoints, rec.keypoints)
    np.testing.assert_array_equal(back.confidence, rec.confidence)
    with pytest.raises(RecordingError, match=r"keypoints: expected shape \[T, K, 3\] = \[5, 3, 3\]"):
        Recording(R=R, t=rec.t, segments=rec.segments, keypoints=rec.keypoints, kp_names=("a", "b", "c"))
