"""Direct clinical joint-angle extraction from body-model rotation matrices (pure numpy).

The method of Kardolus et al.: per joint, ``R_motion = R_parent^T R_child R_rest_local^T``,
swing-twist about three table axes, ``theta = s (w . c) + delta``, a causal 6 Hz low-pass; the
pelvis without its heading, its rotation from the direction of travel. Conventions are stated
once in ``core.rotations`` and docs/conventions.md. Nothing here touches a camera, a socket or
a clock. Files are read or written only by the formats (``core.tables``, ``core.io.recording``,
``core.io.motfile``), the calibration toolkit's inputs and outputs (``core.calibration.trials``,
``core.calibration.synthetic_dataset``, ``core.calibration.fitting.write_table``) and the command lines.

Calibration (paper sections 2.3-2.4) is imported explicitly:
``core.calibration.trials``, ``core.calibration.fitting``,
``core.calibration.validation``, ``python -m core.calibrate``.
"""

from core.analysis.repetitions import RepetitionCounter, RepetitionSpec, RepEvent, count_repetitions
from core.analysis.summary import Summary, summarise
from core.extractor import AngleExtractor, AngleFrame, AngleSeries, extract_batch, joint_components
from core.filters import FilterInfo, FilterSpec, filter_series, make_filter
from core.io.motfile import MotionTable, read_mot, write_csv, write_mot
from core.io.recording import Recording, RecordingError, load_recording, save_recording
from core.pelvis import PelvisSpec
from core.rotations import (
    AxisDecomposition,
    check_rotation_matrices,
    matrices_from_6d,
    matrix_from_quaternion,
    orthonormalize,
    quaternion_from_matrix,
    swing_twist,
)
from core.tables import Channel, SchemaError, Skeleton, Table, load_skeleton, load_table

__all__ = [
    "AngleExtractor",
    "AngleFrame",
    "AngleSeries",
    "AxisDecomposition",
    "Channel",
    "FilterInfo",
    "FilterSpec",
    "MotionTable",
    "PelvisSpec",
    "Recording",
    "RecordingError",
    "RepEvent",
    "RepetitionCounter",
    "RepetitionSpec",
    "SchemaError",
    "Skeleton",
    "Summary",
    "Table",
    "check_rotation_matrices",
    "count_repetitions",
    "extract_batch",
    "filter_series",
    "joint_components",
    "load_recording",
    "load_skeleton",
    "load_table",
    "make_filter",
    "matrices_from_6d",
    "matrix_from_quaternion",
    "orthonormalize",
    "quaternion_from_matrix",
    "read_mot",
    "save_recording",
    "summarise",
    "swing_twist",
    "write_csv",
    "write_mot",
]
