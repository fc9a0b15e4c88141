"""Synthetic motions: the walking curves are the ones their docstring describes."""

from __future__ import annotations

import numpy as np
import pytest

from core.synthetic import walking_angles


def test_walking_angles_over_the_cycle() -> None:
    stride = 120.0 / 110.0
    phase = np.linspace(0.0, 1.0, 1001)
    a = walking_angles(phase * stride, cadence=110.0, knee_peak_deg=(62.0, 56.0))
    knee_r, hip_r = a["knee_angle_r"], a["hip_flexion_r"]
    assert knee_r[0] == pytest.approx(5.0, abs=1.0)  # contact
    assert knee_r[100:200].max() == pytest.approx(18.0, abs=1.0)  # loading response
    assert knee_r.max() == pytest.approx(62.0, abs=0.1) and phase[np.argmax(knee_r)] == pytest.approx(0.71)
    assert a["knee_angle_l"].max() == pytest.approx(56.0, abs=0.1)
    assert hip_r[0] == pytest.approx(29.0, abs=1.0) and hip_r.min() == pytest.approx(-10.0)
    # the left side is the right half a cycle later; the arms swing opposite to the legs
    later = walking_angles(phase * stride + stride / 2, cadence=110.0, knee_peak_deg=(56.0, 56.0))
    np.testing.assert_allclose(later["knee_angle_l"], walking_angles(phase * stride, knee_peak_deg=(
        56.0, 56.0), cadence=110.0)["knee_angle_r"], atol=1e-9)
    assert np.corrcoef(a["arm_flex_r"], hip_r)[0, 1] < -0.99
    standing = walking_angles(phase * stride, envelope=0.0)
    assert np.all(standing["knee_angle_r"] == 5.0) and np.all(standing["hip_flexion_l"] == 5.0)
