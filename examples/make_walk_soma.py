"""Regenerate ``examples/walk_soma.npz``: a SYNTHETIC walk-past on the SOMA skeleton at 30 fps.

What the gait-screening kiosk sees, built through the inverse of the SOMA/GEM-X table
(``core.synthetic``); it demonstrates the pipeline, it is not a measurement of anyone:

- 1.5 s standing still, facing the direction of travel;
- 8 s of level walking in a straight line across the camera's view (along +x, 4 m in front of
  it) at 1.2 m/s and 110 steps/min (``core.synthetic.walking_angles``: knee about 5 degrees at
  contact, 18 in loading response, a swing peak at 71 % of the cycle; hip flexion 29 at contact
  to -10 at push-off; arms swinging opposite the legs; the left half a cycle after the right),
  with a gait initiation of 0.6 s in which steps and speed build up. The RIGHT knee's swing peak
  is 62 degrees, the left's 56, so the knee ROM symmetry index is not 0; the hips are symmetric;
- 2 s with nobody in view: every rotation and the root are NaN (the extractor reports those
  frames invalid, "no pose", and the stream goes on).

The root follows ``core.synthetic.walking_path`` (metres, up = -y as the SOMA skeleton), with the
pelvis heading along the travel; 0.5 degrees of per-segment rotation noise and 2 mm of root
noise. Deterministic: running this again gives the same arrays.

    .venv/bin/python examples/make_walk_soma.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.io.recording import Recording, save_recording
from core.rotations import matrix_from_rotvec
from core.synthetic import pose_from_angles, walking_angles, walking_path
from core.tables import load_table

OUT = Path(__file__).with_name("walk_soma.npz")
FPS = 30.0
STAND_S, WALK_S, EMPTY_S = 1.5, 8.0, 2.0
SPEED_M_S = 1.2
CADENCE = 110.0  # steps/min
KNEE_PEAK_DEG = (62.0, 56.0)  # right, left
RAMP_S = 0.6  # gait initiation: steps and speed build up over this long
START = np.array([-4.8, -0.9, 4.0])  # root at the start (m): 4 m in front of the camera
UP = (0.0, -1.0, 0.0)
TRAVEL = (1.0, 0.0, 0.0)
#: heading (degrees about UP) that turns the pelvis's rest forward axis (+z) onto TRAVEL
HEADING_DEG = -90.0


def envelope(t: np.ndarray) -> np.ndarray:
    """0 while standing, a smooth step over ``RAMP_S`` from ``STAND_S``, then 1."""
    x = np.clip((t - STAND_S) / RAMP_S, 0.0, 1.0)
    out: np.ndarray = x * x * (3.0 - 2.0 * x)
    return out


def build() -> Recording:
    table = load_table("soma_gemx")
    segments = tuple(table.skeleton.roles.values())
    rng = np.random.default_rng(20260607)
    t = np.arange(round((STAND_S + WALK_S + EMPTY_S) * FPS)) / FPS
    env = envelope(t)
    walked = np.concatenate(([0.0], np.cumsum(0.5 * (env[1:] + env[:-1]) * np.diff(t))))  # s at full speed
    path, travel_heading = walking_path(walked, speed=SPEED_M_S, up=UP, forward=TRAVEL)
    angles = walking_angles(t - STAND_S, cadence=CADENCE, knee_peak_deg=KNEE_PEAK_DEG, envelope=env)
    phase = (t - STAND_S) * CADENCE / 120.0  # right strides since the first contact
    tilt = np.column_stack([2.0 * np.sin(4.0 * np.pi * phase), np.zeros_like(t),
                            3.0 * np.sin(2.0 * np.pi * phase)]) * env[:, None]  # pelvis tilt, list
    R = pose_from_angles(table, angles, segments=segments, heading_deg=travel_heading + HEADING_DEG,
                         pelvis_tilt_rotvec_deg=tilt)
    R = R @ matrix_from_rotvec(rng.normal(scale=np.radians(0.5), size=(*R.shape[:2], 3)))
    root = START + path + rng.normal(scale=0.002, size=(len(t), 3))
    gone = t >= STAND_S + WALK_S
    R[gone] = np.nan
    root[gone] = np.nan
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3)).copy()
    return Recording(R=R, t=t, segments=segments, root=root, rest=rest, body_model="SOMA",
                     source="synthetic: examples/make_walk_soma.py (stand 1.5 s, walk 8 s at 1.2 m/s "
                            "and 110 steps/min, knee swing peaks R 62 / L 56 deg, nobody 2 s; 30 fps)")


if __name__ == "__main__":
    save_recording(OUT, build(), float32=True)
    print(f"wrote {OUT}")
