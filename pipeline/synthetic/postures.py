"""Patient postures for the simulator (SIMULATION).

A posture is the body's orientation in its *support frame* S (:mod:`pipeline.postures`:
+z up, +x the heading — toward the head end of the bed for a body on the bed, the
direction the patient faces on a chair or standing) plus target directions of the
limb segments (in the body frame B), so that it reads the same for any rest pose:
the joint rotations are solved from the model's own rest directions.

The orientations are those of :data:`pipeline.postures.FAMILIES`. The simulator keeps
its own limb layouts for supine and the lateral postures (its captures of a seed stay
the same as before the shared families existed) and takes the families' for the others.
On the bed S is W itself: the bed runs along world +x with the head end at +x, W's +z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from pipeline.body import POSE_INDEX, BodyModel, BodyParams
from pipeline.body.ik import limb_pose
from pipeline.errors import PipgError
from pipeline.geometry import normalize
from pipeline.postures import FAMILIES, POSTURES, SEMI_RECUMBENT_ANGLE

#: Trunk elevations (degrees above horizontal, pelvis to thorax) a semi-recumbent patient is simulated at.
TRUNK_ELEVATION_RANGE_DEG = (30.0, 60.0)


@dataclass(frozen=True)
class PostureSpec:
    """How a patient rests.

    Attributes:
        name: Posture name (docs/conventions.md).
        R_support_body: (3,3) orientation of B in the support frame S before the random roll
            (:attr:`pipeline.postures.PostureFamily.R_support_body`).
        segments: Target direction in B of each limb segment, by moving joint.
        rotations: Extra axis-angles (B axes) for the axial joints (neck, head, spine).
        roll_range: Range in radians of a random rotation about ``roll_axis`` of S.
        roll_axis: ``"heading"`` (S's x: a roll about a lying body's long axis) or ``"up"``
            (S's z: the way an upright patient turns).
        support: ``bed``, ``chair`` or ``floor``.
    """

    name: str
    R_support_body: np.ndarray
    segments: dict[str, tuple[float, float, float]]
    rotations: dict[str, tuple[float, float, float]]
    roll_range: tuple[float, float] = (0.0, 0.0)
    roll_axis: str = "heading"
    support: str = "bed"

    @property
    def R_world_body(self) -> np.ndarray:
        """On the bed, S is W: the orientation in W before the roll (kept for callers of the bed-only spec)."""
        return self.R_support_body


def _mirror(
    spec: dict[str, tuple[float, float, float]], rotvecs: bool = False
) -> dict[str, tuple[float, float, float]]:
    """Swap left and right (x -> -x); axis-angles are pseudovectors, so their y and z flip instead."""
    out = {}
    for k, (x, y, z) in spec.items():
        k2 = k.replace("left", "@").replace("right", "left").replace("@", "right")
        out[k2] = (x, -y, -z) if rotvecs else (-x, y, z)
    return out


def _incline(R45: np.ndarray, angle_deg: float) -> np.ndarray:
    """The semi-recumbent family's orientation (given at 45°) with the trunk raised ``angle_deg`` instead."""
    tilt = Rotation.from_rotvec([0.0, -np.radians(angle_deg - SEMI_RECUMBENT_ANGLE), 0.0]).as_matrix()  # about S's -y
    return tilt @ R45


_SUPINE_SEGMENTS = {
    # Arms at the sides, elbows slightly bent, hands resting beside the hips.
    "left_shoulder": (0.22, -0.02, -0.97),
    "right_shoulder": (-0.22, -0.02, -0.97),
    "left_elbow": (0.12, -0.25, -0.96),
    "right_elbow": (-0.12, -0.25, -0.96),
    "left_hip": (0.08, 0.0, -1.0),
    "right_hip": (-0.08, 0.0, -1.0),
    "left_knee": (0.05, 0.05, -1.0),
    "right_knee": (-0.05, 0.05, -1.0),
}
# Lying on the left side: left arm raised under the head, right arm resting on the flank,
# lower (left) leg nearly straight, upper (right) leg flexed for stability.
_LEFT_LATERAL_SEGMENTS = {
    "left_shoulder": (0.15, -0.7, 0.7),
    "left_elbow": (-0.6, -0.3, 0.75),
    "right_shoulder": (-0.1, -0.35, -0.93),
    "right_elbow": (0.1, -0.85, -0.52),
    "left_hip": (0.05, -0.3, -0.95),
    "left_knee": (0.05, 0.1, -0.99),
    "right_hip": (-0.08, -0.75, -0.66),
    "right_knee": (-0.05, 0.15, -0.99),
}
_AXIAL = {"neck": (0.2, 0.0, 0.0), "head": (0.08, 0.0, 0.0)}
# Face down, the head turned toward the patient's right (about B's cranial axis), resting on its cheek.
_PRONE_AXIAL = {"neck": (-0.05, 0.0, -0.5), "head": (0.0, 0.0, -0.35)}
_UPRIGHT_AXIAL = {"neck": (0.08, 0.0, 0.0), "head": (0.04, 0.0, 0.0)}

POSTURE_SPECS: dict[str, PostureSpec] = {
    "supine": PostureSpec(
        "supine", FAMILIES["supine"].R_support_body, _SUPINE_SEGMENTS, _AXIAL, roll_range=(-0.05, 0.05)
    ),
    "left_lateral": PostureSpec(
        "left_lateral",
        FAMILIES["left_lateral"].R_support_body,
        _LEFT_LATERAL_SEGMENTS,
        {**_AXIAL, "neck": (0.1, 0.0, 0.0)},
        roll_range=(-0.3, 0.1),
    ),
    "right_lateral": PostureSpec(
        "right_lateral",
        FAMILIES["right_lateral"].R_support_body,
        _mirror(_LEFT_LATERAL_SEGMENTS),
        _mirror({**_AXIAL, "neck": (0.1, 0.0, 0.0)}, rotvecs=True),
        roll_range=(-0.1, 0.3),
    ),
    "prone": PostureSpec(
        "prone",
        FAMILIES["prone"].R_support_body,
        dict(FAMILIES["prone"].segments),
        _PRONE_AXIAL,
        roll_range=(-0.05, 0.05),
    ),
    "semi_recumbent": PostureSpec(
        "semi_recumbent",
        FAMILIES["semi_recumbent"].R_support_body,
        dict(FAMILIES["semi_recumbent"].segments),
        _AXIAL,
        roll_range=(-0.04, 0.04),
    ),
    "seated": PostureSpec(
        "seated",
        FAMILIES["seated"].R_support_body,
        dict(FAMILIES["seated"].segments),
        _UPRIGHT_AXIAL,
        (-0.1, 0.1),
        "up",
        "chair",
    ),
    "standing": PostureSpec(
        "standing",
        FAMILIES["standing"].R_support_body,
        dict(FAMILIES["standing"].segments),
        _UPRIGHT_AXIAL,
        (-0.1, 0.1),
        "up",
        "floor",
    ),
}
assert set(POSTURE_SPECS) == set(POSTURES)
assert all(POSTURE_SPECS[p].support == FAMILIES[p].support for p in POSTURES)


def posture_spec(posture: str, incline_deg: float | None = None) -> PostureSpec:
    """The spec of ``posture``; semi-recumbent with B's cranial axis ``incline_deg`` above
    horizontal (default the family's 45°).

    Raising the trunk by another angle turns B about S's y axis and re-expresses the legs so
    that they still lie along the bed's flat section.
    """
    if posture not in POSTURE_SPECS:
        raise PipgError(f"unknown posture {posture!r}; choose one of {', '.join(POSTURE_SPECS)}")
    spec = POSTURE_SPECS[posture]
    if posture != "semi_recumbent" or incline_deg is None:
        return spec
    if not (np.isfinite(incline_deg) and 5.0 <= incline_deg <= 85.0):
        raise PipgError(f"a semi-recumbent trunk must be raised 5 to 85 degrees, got {incline_deg!r}")
    R = _incline(spec.R_support_body, incline_deg)
    to_new = R.T @ spec.R_support_body  # B at 45° -> B at the new angle
    segments: dict[str, tuple[float, float, float]] = {}
    for j, d in spec.segments.items():
        x, y, z = to_new @ np.asarray(d, float) if j.endswith(("hip", "knee")) else np.asarray(d, float)
        segments[j] = (float(x), float(y), float(z))
    return PostureSpec(spec.name, R, segments, spec.rotations, spec.roll_range, spec.roll_axis, spec.support)


def posture_params(
    body: BodyModel,
    params: BodyParams,
    posture: str,
    rng: np.random.Generator,
    jitter: float = 0.06,
    R_world_support: np.ndarray | None = None,
    trunk_elevation_deg: float | None = None,
) -> BodyParams:
    """``params`` (shape kept) posed in ``posture``, oriented in its support frame, pelvis at the origin.

    Args:
        body: The body model (its rest pose gives the segment directions).
        params: Shape (and local shape) to keep; batch size 1.
        posture: One of :data:`pipeline.postures.POSTURES`.
        rng: Source of the random variation.
        jitter: Standard deviation (radians) of the random rotation of each posed joint.
        R_world_support: (3,3) the support frame S in W (default: W itself, a bed along +x).
        trunk_elevation_deg: ``semi_recumbent`` only: the elevation of the pelvis-to-thorax line
            (default 45°). That line leans back from B's cranial axis by a few degrees, differently
            for each body, so B is raised by that much more.
    """
    rest = body.posed(params)
    incline = None
    if posture == "semi_recumbent":
        d = rest.joint("thorax") - rest.joint("pelvis")
        lean = float(np.degrees(np.arctan2(d[1], d[2])))  # toward posterior (B's +y)
        incline = (SEMI_RECUMBENT_ANGLE if trunk_elevation_deg is None else float(trunk_elevation_deg)) + lean
    spec = posture_spec(posture, incline)
    directions = {
        joint: Rotation.from_rotvec(rng.normal(0.0, jitter, 3)).apply(normalize(np.asarray(target)))
        for joint, target in spec.segments.items()
    }
    pose = limb_pose(rest.joints, directions)
    for joint, rotvec in spec.rotations.items():
        pose[POSE_INDEX[joint]] = np.asarray(rotvec) + rng.normal(0.0, jitter / 2, 3)
    angle = rng.uniform(*spec.roll_range)
    axis = [angle, 0.0, 0.0] if spec.roll_axis == "heading" else [0.0, 0.0, angle]
    roll = Rotation.from_rotvec(axis)  # about S's x (the bed axis) or z (up)
    R = roll.as_matrix() @ spec.R_support_body
    if R_world_support is not None:
        R = np.asarray(R_world_support, float) @ R
    t = torch.zeros(1, 3, dtype=params.translation.dtype)
    out = params.with_transform(torch.as_tensor(R, dtype=params.global_orient.dtype)[None], t)
    out.pose = torch.as_tensor(pose, dtype=params.pose.dtype)[None]
    return out
