"""Probe tracking in the headset's first-person video (issue 14): the marker rig on the probe, its
detection and pose (OpenCV's ArUco and PnP), a constant-velocity filter on SE(3), and the rig drawn
into simulated frames.

``T_world_probe = T_world_camera @ T_camera_probe``: the headset's camera pose comes over the data
channel (``camera_pose``), the rig's pose in the camera from :class:`RigDetector`.
"""

from pipeline.tracking.detect import RigDetector, RigObservation
from pipeline.tracking.filter import PoseFilter, TrackedPose, TrackState
from pipeline.tracking.render import Lighting, marker_texture, render_probe
from pipeline.tracking.rig import DEFAULT_RIG, MarkerRig, RigFace, TrackingError, cube_rig

__all__ = [
    "DEFAULT_RIG",
    "Lighting",
    "MarkerRig",
    "PoseFilter",
    "RigDetector",
    "RigFace",
    "RigObservation",
    "TrackState",
    "TrackedPose",
    "TrackingError",
    "cube_rig",
    "marker_texture",
    "render_probe",
]
