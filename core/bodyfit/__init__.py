"""A body-model fit on MediaPipe landmarks: an articulated skeleton with per-person segment
lengths, fitted every frame to the 2D image landmarks through a pinhole camera, with the
world landmarks as a depth prior, soft joint limits and temporal continuity.

- ``skeleton``: segments, joints, DOFs, markers, body dimensions (conventions stated there);
- ``kinematics``: forward kinematics and its analytic Jacobian;
- ``solver``: the residual terms and the damped Gauss-Newton steps of one frame;
- ``tracker``: ``BodyFitter``, the causal (live) fit;
- ``smoother``: ``fit_sequence``, the offline fit over a whole recording.
"""

from core.bodyfit.skeleton import BodyShape, estimate_shape
from core.bodyfit.smoother import fit_sequence
from core.bodyfit.solver import Camera, FitSettings, Observation, Pose
from core.bodyfit.tracker import BodyFitter, FitFrame, observation

__all__ = ["BodyFitter", "BodyShape", "Camera", "FitFrame", "FitSettings", "Observation", "Pose",
           "estimate_shape", "fit_sequence", "observation"]
