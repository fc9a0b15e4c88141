"""Fitting a calibration table to reference joint angles (paper section 2.3, three phases).

Use: ``fit_table(trials, skeleton, table_id=...)`` -> ``FitResult`` (the table, its JSON
document, the per-trial reference shifts and diagnostics); ``write_table`` saves the document;
``align_trial`` aligns a held-out trial's reference to a fitted table's predictions.

A template table (default the shipped ``soma_gemx``) supplies the joints (as roles, mapped to the
new skeleton's segment names), channel names, labels, roles, positive directions and regimes;
every component channel whose coordinate is in the reference of every trial is fitted:

0. Alignment (``settings.align``): per trial, ``core.calibration.trials.find_shift`` of the reference
   against the three principal-axis components of each flexion joint (table-free); the
   reference is then read at ``t + shift``. Frames with an invalid recording or a NaN
   reference are left out everywhere.
1. Axes and assignment (on ``search_frames`` subsampled frames): twist-axis candidates ``e1``
   are the rows of two triads in the parent frame (the root: the rest pelvis frame): the
   world's anatomical axes at rest (lateral, forward, up: from the skeleton's up axis, the
   rest pelvis's forward axis and the rest pose; the long axis of an upright bone is among
   them) and the frame's own principal axes ``x, y, z``; ``e2, e3`` are the triad's other two
   (an axis's sign only flips its component, which the side sign absorbs). Per candidate: the
   injective channel -> component assignment with the largest summed mean-over-sides ``|r|``
   (clinical channels first); per side the sign of that ``r``; the left/right sign relation
   is confirmed by the pooled phase-3 model (the other relation is taken when it fits
   better). Initial offset: mean of ``reference - sign * c``, averaged over the sides.
2. Refinement, coarse to fine within ``max_tilt_deg``: ``e1`` minimises the pooled mean
   squared residual (degrees^2, over channels and sides) of the phase-3 model (three weights
   + intercept, side sign in the input, the small penalty ``search_lambda``): a 7 x 7 grid on
   the tilt disc for every candidate, then step halving for those within 25 % of the best.
   The swing components enter that model only through the swing vector, which ``e2, e3``
   merely project, so its residual does not depend on them; ``e2`` (``e3``) is then turned
   about ``e1`` to the direction whose single component best fits its channel (largest pooled
   ``R^2`` of a 1-D linear fit: shape and amplitude), which keeps one weight dominant and the
   others small. A tilt must pay for itself: the smallest one within ``tilt_tolerance``
   (relative) of the best residual is kept. The candidate with the lowest residual wins;
   within ``candidate_tolerance`` of it, the one with the larger phase-1 ``|r|`` (small
   motions, noisy inputs: differences of a few tenths of a percent are not evidence). Both
   sides share the axes (the table's format). Hinge-like joints (knee, elbow) are ambiguous:
   a rotation about one fixed axis reads exactly as twist about it or as swing about any
   ``e1`` perpendicular to it, so only the small off-axis motion tells candidates apart.
3. Weights and offset, on all frames: ridge regression per channel with a free intercept and
   the penalty on the three weights only, on standardised components (``ridge_fit``: by
   default all three divided by the reference channel's standard deviation, so ``lambda`` is
   relative to the channel's variance and a weight near 1 shrinks by about
   ``lambda / (1 + lambda)`` on every joint), both sides pooled with the side sign multiplied
   into the input, the offset the intercept; ``lambda`` by inner cross-validation over
   subjects (``select_lambda``): the largest lambda whose held-out mean squared error is
   within ``lambda_tolerance`` (1 %) of the best one's. A single-axis joint's
   components are near-collinear, and an unpenalised fit may pick large cancelling weights that
   track well in range but blow up small extrapolations; the largest penalty at no measurable
   in-range cost removes them (the paper's rationale), where the CV minimum often would not.

The pelvis ``travel_yaw`` channel gets its sign and offset by least squares against a
``pelvis_rotation`` reference when every trial has one and root positions, otherwise the
template's. Informational raw-component channels (``knee_c1`` ...) carry unit weight on the
components no fitted channel of the joint was assigned to.

Pure computation, deterministic for a given ``settings.seed``; only ``write_table`` touches a
file. No clock: the caller passes the date in ``provenance``.

Modules: ``settings`` (``FitSettings``), ``motions`` (joint motions and components), ``ridge``
(phase 3's regression and its penalty), ``axis_search`` and ``joint_fit`` (phases 1-3 per joint),
``assembly`` (``fit_table``), ``acceptance`` (the held-out thresholds of
``core.calibration.thresholds`` applied: demotion, status), ``document`` (the table JSON,
``write_table``), ``alignment`` (``align_trial``).
"""

from __future__ import annotations

from core.calibration.fitting.alignment import align_trial
from core.calibration.fitting.assembly import FitResult, fit_table
from core.calibration.fitting.document import write_table
from core.calibration.fitting.motions import joint_components_about, joint_motions, map_joints
from core.calibration.fitting.ridge import RidgeFit, ridge_fit, select_lambda
from core.calibration.fitting.settings import FitSettings

__all__ = [
    "FitResult",
    "FitSettings",
    "RidgeFit",
    "align_trial",
    "fit_table",
    "joint_components_about",
    "joint_motions",
    "map_joints",
    "ridge_fit",
    "select_lambda",
    "write_table",
]
