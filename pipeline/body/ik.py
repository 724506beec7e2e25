"""Limb pose from segment directions: a small analytic inverse kinematics.

Given where each limb segment points (shoulder→elbow, elbow→wrist, hip→knee,
knee→ankle) in the body frame B, the joint rotations of :data:`POSE_JOINTS`
that take the model's rest segments there, each solved in its parent's rotated
frame (pose rotations are relative to the parent). Twist about a segment is
left at its rest value. The simulator poses patients with it; the registration
initialises the fit from fused joint estimates with it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.body.parts import JOINT_INDEX, POSE_INDEX, POSE_JOINTS
from pipeline.geometry import normalize

#: The segment each limb joint moves: (joint, child joint).
LIMB_SEGMENTS: Mapping[str, tuple[str, str]] = {
    "left_shoulder": ("left_shoulder", "left_elbow"),
    "right_shoulder": ("right_shoulder", "right_elbow"),
    "left_elbow": ("left_elbow", "left_wrist"),
    "right_elbow": ("right_elbow", "right_wrist"),
    "left_hip": ("left_hip", "left_knee"),
    "right_hip": ("right_hip", "right_knee"),
    "left_knee": ("left_knee", "left_ankle"),
    "right_knee": ("right_knee", "right_ankle"),
}
_PARENT = {
    "left_elbow": "left_shoulder",
    "right_elbow": "right_shoulder",
    "left_knee": "left_hip",
    "right_knee": "right_hip",
}


def rotation_between(a: np.ndarray, b: np.ndarray) -> Rotation:
    """The smallest rotation taking direction ``a`` to direction ``b``."""
    a, b = normalize(np.asarray(a, float)), normalize(np.asarray(b, float))
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return Rotation.identity()
        perp = normalize(np.cross(a, [0.3, 0.5, 0.8]))  # any axis perpendicular to a
        return Rotation.from_rotvec(np.pi * perp)
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c))


def limb_pose(rest_joints: np.ndarray, directions: Mapping[str, np.ndarray]) -> np.ndarray:
    """(P,3) axis-angles (zero for joints not in ``directions``) pointing the limb segments along ``directions``.

    Args:
        rest_joints: (J,3) rest-pose canonical joints in B (JOINT_NAMES order).
        directions: Limb joint name -> desired direction (3,) of its segment in B.
    """
    pose = np.zeros((len(POSE_JOINTS), 3))
    world: dict[str, Rotation] = {}
    for joint in LIMB_SEGMENTS:  # parents before children
        if joint not in directions:
            continue
        a, b = LIMB_SEGMENTS[joint]
        rest_dir = rest_joints[JOINT_INDEX[b]] - rest_joints[JOINT_INDEX[a]]
        parent = world.get(_PARENT.get(joint, ""), Rotation.identity())
        local = rotation_between(rest_dir, parent.inv().apply(directions[joint]))
        world[joint] = parent * local
        pose[POSE_INDEX[joint]] = local.as_rotvec()
    return pose
