"""Patient postures: their names, how each family holds the body, and how to tell them apart.

A light module (numpy only) shared by the capture format, the simulator, the prior-free
start, the registration's posture estimate and the guidance rules, so that a posture means
the same thing everywhere.

A posture family is described in its *support frame* S: +z up (against gravity), +x the
family's heading — toward the head for a body lying along a bed, the direction the patient
faces when seated or standing — and +y = z × x. ``R_support_body`` gives the images in S of
the body frame B's axes (left, posterior, cranial; see :mod:`pipeline.body.parts`), and the
limb segments' directions are given in B, so that they read the same for any body model.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

# The names live in the light spec (no numpy), so that the service's schema needs nothing heavy.
from pipeline.spec import LYING_POSTURES, POSTURES, RAISED_POSTURES

#: What each posture normally rests on.
SUPPORTS: Mapping[str, str] = MappingProxyType(
    {
        "supine": "bed",
        "left_lateral": "bed",
        "right_lateral": "bed",
        "prone": "bed",
        "semi_recumbent": "bed",
        "seated": "chair",
        "standing": "floor",
    }
)

# Trunk elevation above horizontal (degrees) that separates lying, semi-recumbent (head of bed
# raised 30–60°) and upright; a thigh more than this far below horizontal is standing, not seated.
_LYING_MAX_ELEVATION = 20.0
_RAISED_MAX_ELEVATION = 65.0
_SEATED_MAX_THIGH_DROP = 45.0

Vector = tuple[float, float, float]


def _frame(left: Vector, posterior: Vector, cranial: Vector) -> np.ndarray:
    """The rotation whose columns are the body's left, posterior and cranial axes.

    Raises:
        ValueError: the axes are not orthonormal and right-handed (a wrong table entry).
    """
    R = np.column_stack([left, posterior, cranial]).astype(float)
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0):
        raise ValueError(f"posture axes {left}, {posterior}, {cranial} are not a right-handed orthonormal frame")
    return R


def _incline(angle_deg: float) -> np.ndarray:
    """Supine with the trunk raised by ``angle_deg`` about the hips (head toward +x)."""
    a = np.radians(angle_deg)
    return _frame((0.0, -1.0, 0.0), (np.sin(a), 0.0, -np.cos(a)), (np.cos(a), 0.0, np.sin(a)))


def _semi_recumbent_legs(angle_deg: float) -> dict[str, Vector]:
    """Thighs and calves horizontal along the bed (−x of S), expressed in the raised trunk's B."""
    a = np.radians(angle_deg)
    along = (0.0, -float(np.sin(a)), -float(np.cos(a)))  # R_support_bodyᵀ · (−x)
    out: dict[str, Vector] = {}
    for side, s in (("left", 1.0), ("right", -1.0)):
        out[f"{side}_hip"] = (0.07 * s, along[1], along[2])
        out[f"{side}_knee"] = (0.04 * s, along[1] + 0.05, along[2])
    return out


@dataclass(frozen=True, eq=False)
class PostureFamily:
    """How a posture holds the body, in its support frame.

    Attributes:
        name: One of :data:`POSTURES`.
        R_support_body: (3,3) images in S of B's axes (left, posterior, cranial) as columns.
        segments: Limb joint -> target direction (in B) of the segment it moves (see
            :func:`pipeline.body.ik.limb_pose`). Deliberately plain: a fit adapts the limbs.
        support: What the posture rests on: ``bed``, ``chair`` or ``floor``.
    """

    name: str
    R_support_body: np.ndarray
    segments: Mapping[str, Vector]
    support: str


_ARMS_AT_SIDES: dict[str, Vector] = {
    "left_shoulder": (0.22, -0.02, -0.97),
    "right_shoulder": (-0.22, -0.02, -0.97),
    "left_elbow": (0.12, -0.2, -0.97),
    "right_elbow": (-0.12, -0.2, -0.97),
}
_LEGS_STRAIGHT: dict[str, Vector] = {
    "left_hip": (0.06, 0.0, -1.0),
    "right_hip": (-0.06, 0.0, -1.0),
    "left_knee": (0.04, 0.0, -1.0),
    "right_knee": (-0.04, 0.0, -1.0),
}
# On the left side: left arm forward under the head, right arm on the flank, upper (right) leg flexed.
_LEFT_LATERAL: dict[str, Vector] = {
    "left_shoulder": (0.1, -0.7, 0.7),
    "right_shoulder": (-0.1, -0.4, -0.9),
    "left_elbow": (-0.3, -0.5, 0.8),
    "right_elbow": (0.0, -0.8, -0.6),
    "left_hip": (0.05, -0.35, -0.94),
    "right_hip": (-0.05, -0.6, -0.8),
    "left_knee": (0.05, 0.1, -0.99),
    "right_knee": (-0.05, 0.2, -0.98),
}
_SEATED: dict[str, Vector] = {
    "left_shoulder": (0.12, -0.15, -0.98),
    "right_shoulder": (-0.12, -0.15, -0.98),
    "left_elbow": (0.05, -0.85, -0.5),
    "right_elbow": (-0.05, -0.85, -0.5),
    "left_hip": (0.12, -1.0, -0.05),
    "right_hip": (-0.12, -1.0, -0.05),
    "left_knee": (0.05, -0.1, -1.0),
    "right_knee": (-0.05, -0.1, -1.0),
}
SEMI_RECUMBENT_ANGLE = 45.0  # degrees: the template's head-of-bed angle (the range is 30–60°)


def mirror_segments(segments: Mapping[str, Vector]) -> dict[str, Vector]:
    """The same limb layout with left and right swapped (B's x negated)."""
    swap = {"left": "right", "right": "left"}
    return {f"{swap[k.split('_', 1)[0]]}_{k.split('_', 1)[1]}": (-x, y, z) for k, (x, y, z) in segments.items()}


FAMILIES: Mapping[str, PostureFamily] = MappingProxyType(
    {
        "supine": PostureFamily(
            "supine", _frame((0, -1, 0), (0, 0, -1), (1, 0, 0)), {**_ARMS_AT_SIDES, **_LEGS_STRAIGHT}, "bed"
        ),
        "prone": PostureFamily(
            "prone", _frame((0, 1, 0), (0, 0, 1), (1, 0, 0)), {**_ARMS_AT_SIDES, **_LEGS_STRAIGHT}, "bed"
        ),
        "left_lateral": PostureFamily("left_lateral", _frame((0, 0, -1), (0, 1, 0), (1, 0, 0)), _LEFT_LATERAL, "bed"),
        "right_lateral": PostureFamily(
            "right_lateral", _frame((0, 0, 1), (0, -1, 0), (1, 0, 0)), mirror_segments(_LEFT_LATERAL), "bed"
        ),
        "semi_recumbent": PostureFamily(
            "semi_recumbent",
            _incline(SEMI_RECUMBENT_ANGLE),
            {**_ARMS_AT_SIDES, **_semi_recumbent_legs(SEMI_RECUMBENT_ANGLE)},
            "bed",
        ),
        "seated": PostureFamily("seated", _frame((0, 1, 0), (-1, 0, 0), (0, 0, 1)), _SEATED, "chair"),
        "standing": PostureFamily(
            "standing", _frame((0, 1, 0), (-1, 0, 0), (0, 0, 1)), {**_ARMS_AT_SIDES, **_LEGS_STRAIGHT}, "floor"
        ),
    }
)
if set(FAMILIES) != set(POSTURES):  # a posture added to the spec needs its family here
    raise RuntimeError(f"pipeline.postures: FAMILIES and POSTURES differ in {sorted(set(FAMILIES) ^ set(POSTURES))}")


def support_frame(heading: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3,3) R_world_support: columns heading (made horizontal), up × heading, up."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    x = np.asarray(heading, float) - (np.asarray(heading, float) @ up) * up
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(up, x), up])


def classify_posture(joints: Mapping[str, np.ndarray], up: np.ndarray) -> str:
    """The posture a body's joints show, relative to ``up`` (W's +z unless the scene says otherwise).

    Reads only joint positions (pelvis, thorax, hips, knees), so it works for any body model
    and any fit: the trunk's elevation separates lying, semi-recumbent and upright; which side
    faces down separates the lying postures; the thighs separate seated from standing.
    """
    up = np.asarray(up, float) / np.linalg.norm(up)
    cranial = joints["thorax"] - joints["pelvis"]
    cranial = cranial / np.linalg.norm(cranial)
    left = joints["left_hip"] - joints["right_hip"]
    left = left - (left @ cranial) * cranial
    left = left / np.linalg.norm(left)
    posterior = np.cross(cranial, left)
    elevation = np.degrees(np.arcsin(np.clip(cranial @ up, -1.0, 1.0)))
    if abs(elevation) <= _LYING_MAX_ELEVATION:
        downs = {
            "supine": -posterior @ up,
            "prone": posterior @ up,
            "left_lateral": -left @ up,
            "right_lateral": left @ up,
        }
        return max(downs, key=lambda k: downs[k])
    if elevation <= _RAISED_MAX_ELEVATION and posterior @ up < 0:
        return "semi_recumbent"
    thighs = [joints[f"{s}_knee"] - joints[f"{s}_hip"] for s in ("left", "right")]
    drop = np.degrees(np.mean([np.arcsin(np.clip(-(t @ up) / np.linalg.norm(t), -1.0, 1.0)) for t in thighs]))
    if elevation > _RAISED_MAX_ELEVATION and drop <= _SEATED_MAX_THIGH_DROP:
        return "seated"
    return "standing" if elevation > _RAISED_MAX_ELEVATION else "semi_recumbent"


__all__ = [
    "FAMILIES",
    "LYING_POSTURES",
    "POSTURES",
    "PostureFamily",
    "RAISED_POSTURES",
    "SEMI_RECUMBENT_ANGLE",
    "SUPPORTS",
    "classify_posture",
    "mirror_segments",
    "support_frame",
]
