"""Checks shared by the body-model fit's tests: the analytic Jacobian against finite differences,
and a take's angle error through the fit's table."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from core.bodyfit import FitFrame
from core.bodyfit.kinematics import Kinematics, rotvec_to_matrix
from core.bodyfit.skeleton import N_DOF


def assert_jacobian_matches_finite_differences(kin: Kinematics, R0: np.ndarray, t0: np.ndarray,
                                               q0: np.ndarray, *, eps: float = 1e-6,
                                               atol: float = 1e-4) -> None:
    """``kin.pose(R0, t0, q0).J [M, 3, N_DOF]`` against forward differences of the markers: the
    root rotation perturbed on the left (world frame), then the translation and the joint angles."""
    base = kin.pose(R0, t0, q0)
    for k in range(N_DOF):
        d = np.zeros(N_DOF)
        d[k] = eps
        moved = kin.pose(rotvec_to_matrix(d[:3]) @ R0, t0 + d[3:6], q0 + d[6:])
        np.testing.assert_allclose((moved.markers - base.markers) / eps, base.J[:, :, k], atol=atol,
                                   err_msg=f"pose-vector entry {k}")


def angle_mae(fits: Sequence[FitFrame], truth: np.ndarray, t: np.ndarray, skip: int,
              angles: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """MAE per channel (deg) of the fitted take read through ``angles(R, root, t)`` against
    ``truth [T, C]``, leaving out the first ``skip`` frames (the fit still learning the body)."""
    got = angles(np.stack([f.R for f in fits]), np.stack([f.root for f in fits]), t)
    return np.asarray(np.nanmean(np.abs(got[skip:] - truth[skip:]), axis=0))
