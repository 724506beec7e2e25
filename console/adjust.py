"""Fine adjustment of a proposed probe pose that keeps the probe on the skin.

The expert drags a gizmo that lives in the *skin frame* of the target: origin at
the skin contact point, +z the inward skin normal, +y the probe's marker direction
projected onto the skin's tangent plane. The gizmo only slides in its x-y plane
and rotates about its z (viser transform controls with ``active_axes=(True, True,
False)``), i.e. it slides on the skin and spins about the surface normal.

Wherever the gizmo is released, :meth:`SkinAdjuster.snap` projects it back onto
the skin (the closest point of the fitted trunk surface, where the normal is
re-estimated over a probe footprint) and rebuilds the probe pose from the pose
the proposal had *relative to its own skin frame*: the rule's beam tilt and the
contact offset (how far the probe is pressed into the skin) are preserved, the
spin about the normal is the expert's. Unadjusted, the gizmo gives back the
proposal exactly.

Frames: everything in W; ``T_world_probe`` and ``T_world_skin`` are (4,4) rigid
transforms (P or the skin frame to W); the probe frame P is that of
docs/conventions.md (+z beam into the patient, +y toward the marker).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.anatomy import body_surface
from pipeline.body import PosedBody
from pipeline.errors import PipgError
from pipeline.geometry import NotRigidError, check_rigid, invert_transform, make_transform, normalize, rotation_angle
from pipeline.guidance.placement import FOOTPRINT_RADIUS
from pipeline.spec import MAX_ADJUSTMENT_M

# MAX_ADJUSTMENT_M: the default of the backend's limit (m) on an adjusted pose's distance from its
# proposal; the console uses the limit the service reports (GET /api/spec, docs/protocol.md).


class AdjustmentError(PipgError):
    """A pose cannot be adjusted (not a rigid transform)."""


def skin_frame(contact: np.ndarray, outward_normal: np.ndarray, marker_hint: np.ndarray) -> np.ndarray:
    """(4,4) ``T_world_skin``: origin ``contact``, +z the inward normal, +y ``marker_hint`` in the tangent plane.

    Args:
        contact: (3,) skin point in W.
        outward_normal: (3,) outward unit skin normal.
        marker_hint: (3,) direction whose tangential part becomes +y (any direction
            not along the normal; along it, an arbitrary tangent is used).
    """
    z = -normalize(np.asarray(outward_normal, dtype=np.float64))
    y = np.asarray(marker_hint, dtype=np.float64)
    y = y - (y @ z) * z
    if np.linalg.norm(y) < 1e-9:
        # Why: a hint along the normal has no tangential part; any tangent keeps the frame valid.
        y = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    y = normalize(y)
    return make_transform(np.stack([np.cross(y, z), y, z], axis=1), contact)


def _rigid(T: np.ndarray, what: str) -> np.ndarray:
    try:
        return check_rigid(T, what)
    except NotRigidError as e:
        raise AdjustmentError(str(e)) from None


@dataclass(frozen=True)
class Displacement:
    """How far an adjusted pose is from its proposal: ``distance`` (m) of the probe origins,
    ``angle`` (rad) of the relative rotation, and the backend's limit on the distance, ``limit_m``."""

    distance: float
    angle: float
    limit_m: float = MAX_ADJUSTMENT_M

    @property
    def within_limit(self) -> bool:
        """Whether the backend accepts it (no farther than :attr:`limit_m`)."""
        return self.distance <= self.limit_m


def displacement(proposal: np.ndarray, adjusted: np.ndarray, limit_m: float = MAX_ADJUSTMENT_M) -> Displacement:
    """Distance and rotation angle between two (4,4) probe poses, against the backend's ``limit_m`` (m)."""
    a, b = np.asarray(proposal, float), np.asarray(adjusted, float)
    R = a[:3, :3].T @ b[:3, :3]
    angle = rotation_angle(R)
    return Displacement(float(np.linalg.norm(b[:3, 3] - a[:3, 3])), angle, limit_m)


class SkinAdjuster:
    """Keeps one target's adjusted pose on the fitted skin.

    Args:
        body: The fitted body in W (its trunk surface receives the probe).
        proposal: (4,4) the proposed ``T_world_probe``.

    Attributes:
        proposal: The proposed pose.
        T_world_skin: (4,4) the proposal's skin frame (the gizmo's initial pose).
        T_skin_probe: (4,4) the probe pose relative to its skin frame: tilt and contact offset.
    """

    def __init__(self, body: PosedBody, proposal: np.ndarray):
        self.surface = body_surface(body)
        self.proposal = _rigid(proposal, "the proposed T_world_probe").copy()
        self.T_world_skin = self.skin_at(self.proposal[:3, 3], self.proposal[:3, 1])
        self.T_skin_probe = invert_transform(self.T_world_skin) @ self.proposal

    def skin_at(self, point: np.ndarray, marker_hint: np.ndarray) -> np.ndarray:
        """(4,4) skin frame at the skin point closest to ``point`` (3,) in W."""
        contact, _ = self.surface.closest(np.asarray(point, dtype=np.float64)[None])
        normal = self.surface.normals_at(contact, FOOTPRINT_RADIUS)[0]
        return skin_frame(contact[0], normal, marker_hint)

    def snap(self, T_world_gizmo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The probe pose for a released gizmo, and the gizmo pose back on the skin.

        Args:
            T_world_gizmo: (4,4) where the expert left the gizmo (any position; only the
                tangential part of its +y matters for the spin).

        Returns:
            ``(T_world_probe, T_world_skin)``: the adjusted probe pose (same tilt and contact
            offset relative to the skin as the proposal) and the snapped skin frame.
        """
        T = _rigid(T_world_gizmo, "the gizmo pose")
        skin = self.skin_at(T[:3, 3], T[:3, 1])
        return skin @ self.T_skin_probe, skin

    def spun(self, angle: float) -> np.ndarray:
        """The gizmo pose of the proposal turned by ``angle`` (rad) about the inward normal (+z of the skin frame)."""
        c, s = np.cos(angle), np.sin(angle)
        Rz = make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))
        return self.T_world_skin @ Rz
