"""Regenerate ``examples/squat_soma.npz``: a synthetic recording on the SOMA skeleton.

Three slow bodyweight squats over 10 s at 30 fps, built through the inverse of the SOMA/GEM-X
table (``core.synthetic``), with 0.5 degrees of per-segment rotation noise and a standing root
(so pelvis_rotation is undefined). Synthetic: it demonstrates the pipeline, it is not a
measurement of anyone. Deterministic: running this again gives the same arrays.

    .venv/bin/python examples/make_squat_soma.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.io.recording import Recording, save_recording
from core.rotations import matrix_from_rotvec
from core.synthetic import pose_from_angles, squat_angles
from core.tables import load_table

OUT = Path(__file__).with_name("squat_soma.npz")


def build() -> Recording:
    table = load_table("soma_gemx")
    segments = tuple(table.skeleton.roles.values())
    rng = np.random.default_rng(20261213)
    t = np.arange(300) / 30.0
    R = pose_from_angles(table, squat_angles(t, reps=3, duration_s=10.0), segments=segments)
    R = R @ matrix_from_rotvec(rng.normal(scale=np.radians(0.5), size=(*R.shape[:2], 3)))
    root = np.array([0.0, -0.9, 3.0]) + rng.normal(scale=0.002, size=(len(t), 3))
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3)).copy()
    return Recording(R=R, t=t, segments=segments, root=root, rest=rest, body_model="SOMA",
                     source="synthetic: examples/make_squat_soma.py (3 squats, 30 fps)")


if __name__ == "__main__":
    save_recording(OUT, build(), float32=True)
    print(f"wrote {OUT}")
