"""Probe-pose and torso-rotation errors exactly as the paper defines them.

For two probe poses a and b (rotations R, positions p; probe frame P of docs/conventions.md):

- e_pos  = ‖p_a − p_b‖₂ (metres);
- e_tilt = acos(n_aᵀ n_b) with the probe normals n = R ẑ (the beam axis);
- e_spin = acos(x̃_aᵀ x̃_b) with x̃ the view-plane normals x = R x̂ projected onto the thoracic
  reference plane π_thorax (normal n_thorax = R_thorax ẑ, from the mesh recovery) and normalised.

Torso rotation (paper, "anatomy alignment"): "When locating the upper and lower sternum, the operator
orients the probe normal to the torso surface and aligns the image plane to the longitudinal axis.
The recorded probe rotation is used as the ground-truth torso rotation and is compared with the
predicted rib cage orientation." We compare two thorax frames (x left, y cranial, z the outward chest
normal) with the same two angles: tilt between their chest normals (z), spin between their
left–right axes (x, which is the view-plane normal of such a sternal long-axis probe) projected onto
the predicted frame's thoracic plane. :func:`thorax_from_sternal_probe` turns the recorded probe
pose into that thorax frame. All angles are radians in [0, π].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import NotRigidError, check_rigid, check_rotation
from pipeline.guidance.rules import GuidanceError


def _rot(R: np.ndarray, what: str) -> np.ndarray:
    """The (3,3) rotation of a rotation or a rigid (4,4) pose, or :class:`GuidanceError` saying why not."""
    try:
        return check_rigid(R, what)[:3, :3] if np.shape(R) == (4, 4) else check_rotation(R, what)
    except NotRigidError as e:
        if e.defect != "shape":
            raise GuidanceError(str(e)) from None
        raise GuidanceError(f"{what} must be a 3x3 rotation or a 4x4 transform, got shape {np.shape(R)}") from None
    except ValueError:  # np.shape of ragged nested lists
        raise GuidanceError(f"{what} must be a 3x3 rotation or a 4x4 transform of numbers") from None


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    n = np.linalg.norm(v)
    if v.shape != (3,) or not np.isfinite(n) or n < 1e-9:
        raise GuidanceError(f"{what} must be a finite non-zero 3-vector")
    return v / n


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.arccos(np.clip(u @ v, -1.0, 1.0)))


def position_error(p_a: np.ndarray, p_b: np.ndarray) -> float:
    """e_pos: Euclidean distance (m) between two (3,) positions."""
    a, b = np.asarray(p_a, dtype=np.float64).reshape(-1), np.asarray(p_b, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or b.shape != (3,):
        raise GuidanceError("positions must be 3-vectors")
    return float(np.linalg.norm(a - b))


def tilt_error(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """e_tilt (rad): angle between the probe normals R_a ẑ and R_b ẑ ((3,3) rotations or (4,4) poses)."""
    return _angle(_rot(R_a, "R_a")[:, 2], _rot(R_b, "R_b")[:, 2])


def spin_error(R_a: np.ndarray, R_b: np.ndarray, n_thorax: np.ndarray) -> float:
    """e_spin (rad): angle between the view-plane normals R x̂ projected onto the plane with normal ``n_thorax``.

    Raises:
        GuidanceError: when a view-plane normal is (nearly) parallel to ``n_thorax``, so that its
            projection has no direction.
    """
    n = _unit(n_thorax, "n_thorax")
    xs = []
    for R, what in ((R_a, "R_a"), (R_b, "R_b")):
        x = _rot(R, what)[:, 0]
        x = x - (x @ n) * n
        norm = np.linalg.norm(x)
        if norm < 1e-6:
            raise GuidanceError(
                f"the view-plane normal of {what} is perpendicular to the thoracic plane; spin is undefined"
            )
        xs.append(x / norm)
    return _angle(xs[0], xs[1])


def torso_rotation_error(T_thorax_a: np.ndarray, T_thorax_b: np.ndarray) -> tuple[float, float]:
    """(tilt, spin) in radians between a predicted thorax frame ``a`` and a reference frame ``b``.

    tilt is the angle between the chest normals (z axes); spin the angle between the left–right axes
    (x) projected onto the thoracic plane of ``a`` (normal R_a ẑ, "obtained by the mesh recovery").
    Both are (4,4) transforms or (3,3) rotations of frames with x left, y cranial, z anterior.
    """
    Ra, Rb = _rot(T_thorax_a, "T_thorax_a"), _rot(T_thorax_b, "T_thorax_b")
    return tilt_error(Ra, Rb), spin_error(Ra, Rb, Ra[:, 2])


def thorax_from_sternal_probe(T_world_probe: np.ndarray, marker: str = "cranial") -> np.ndarray:
    """The thorax frame (4,4) a probe held on the sternum implies (the paper's ground-truth torso rotation).

    The probe's beam points into the chest (−z of the thorax) and its image plane lies along the
    sternum with the marker ``"cranial"`` (+y of the thorax) or ``"caudal"``; its view-plane normal is
    then the thorax's ∓x. The origin is the probe's.
    """
    try:
        T = check_rigid(T_world_probe, "T_world_probe")
    except NotRigidError as e:
        raise GuidanceError(str(e)) from None
    if marker == "cranial":
        flip = np.diag([-1.0, 1.0, -1.0])
    elif marker == "caudal":
        flip = np.diag([1.0, -1.0, -1.0])
    else:
        raise GuidanceError(f"marker must be 'cranial' or 'caudal', got {marker!r}")
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ flip
    out[:3, 3] = T[:3, 3]
    return out


@dataclass(frozen=True)
class PoseErrors:
    """The paper's three errors between two probe poses (metres, radians)."""

    position: float
    tilt: float
    spin: float

    def to_json(self) -> dict[str, float]:
        """Plain numbers for reports: metres/radians plus millimetres/degrees."""
        return {
            "e_pos": self.position,
            "e_tilt": self.tilt,
            "e_spin": self.spin,
            "e_pos_mm": 1000.0 * self.position,
            "e_tilt_deg": float(np.rad2deg(self.tilt)),
            "e_spin_deg": float(np.rad2deg(self.spin)),
        }


def pose_errors(T_a: np.ndarray, T_b: np.ndarray, n_thorax: np.ndarray) -> PoseErrors:
    """e_pos, e_tilt and e_spin between two (4,4) probe poses, spin on the plane with normal ``n_thorax``."""
    Ta, Tb = np.asarray(T_a, dtype=np.float64), np.asarray(T_b, dtype=np.float64)
    if Ta.shape != (4, 4) or Tb.shape != (4, 4):
        raise GuidanceError("probe poses must be 4x4 transforms")
    return PoseErrors(position_error(Ta[:3, 3], Tb[:3, 3]), tilt_error(Ta, Tb), spin_error(Ta, Tb, n_thorax))
