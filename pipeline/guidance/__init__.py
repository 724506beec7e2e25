"""Probe placement guidance: scan-plane rules, probe poses on the skin, and the paper's error metrics.

``place_probes(body, skeleton, posture)`` turns the fitted thoracic skeleton
into one ``T_world_probe`` per offered scan plane, following the rule table
:data:`RULES`; :data:`AVAILABILITY_PRESETS` configures which planes each
posture offers and :func:`not_offered` says why the others are not.
:mod:`pipeline.guidance.metrics` holds e_pos, e_tilt, e_spin and the torso
rotation error.
"""

from pipeline.guidance import metrics
from pipeline.guidance.live import LiveError, OnTarget, live_error
from pipeline.guidance.metrics import (
    PoseErrors,
    pose_errors,
    position_error,
    spin_error,
    thorax_from_sternal_probe,
    tilt_error,
    torso_rotation_error,
)
from pipeline.guidance.placement import ProbeTarget, place_probes, targets_from_json, targets_to_json
from pipeline.guidance.rules import (
    AVAILABILITY_PRESETS,
    DEFAULT_PRESET,
    PLANES,
    POSTURES,
    PRESET_OMISSIONS,
    RULES,
    Aim,
    GuidanceError,
    ScanPlaneRule,
    marker_clock,
    marker_description,
    not_offered,
    planes_for,
    rule_landmarks,
    rule_lines,
)

__all__ = [
    "AVAILABILITY_PRESETS",
    "Aim",
    "LiveError",
    "OnTarget",
    "DEFAULT_PRESET",
    "GuidanceError",
    "PLANES",
    "POSTURES",
    "PRESET_OMISSIONS",
    "PoseErrors",
    "ProbeTarget",
    "RULES",
    "ScanPlaneRule",
    "live_error",
    "marker_clock",
    "marker_description",
    "metrics",
    "not_offered",
    "place_probes",
    "planes_for",
    "pose_errors",
    "position_error",
    "rule_landmarks",
    "rule_lines",
    "spin_error",
    "targets_from_json",
    "targets_to_json",
    "thorax_from_sternal_probe",
    "tilt_error",
    "torso_rotation_error",
]
