"""The tracked probe against its target, live: the paper's errors, which way to move, and "on target".

Given the probe's tracked pose, the approved target and the patient's thorax frame (x left, y cranial,
z the outward chest normal, from the registration's skeleton), :func:`live_error` gives

- the paper's errors (:mod:`pipeline.guidance.metrics`): the position error ``e_pos``, the tilt between
  the beams and the spin between the view-plane normals on the thoracic plane;
- the offset split as a novice acts on it: along the skin (in the target's tangent plane) and along
  the target's beam (depth: positive when the probe's face is deeper than the target's);
- a hint in the patient's terms: how far to slide toward the head or the feet and the patient's left
  or right, which way to turn about the beam, and which way to tip it.

:class:`OnTarget` says "on target" once every error has stayed within its threshold (default 10 mm and
10°) for ``dwell_s`` (default 1 s), as a novice must hold the probe still for an image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import check_rigid
from pipeline.guidance.metrics import position_error, spin_error, tilt_error
from pipeline.guidance.rules import GuidanceError

#: Default thresholds of "on target" and how long they must hold.
ON_TARGET_MM = 10.0
ON_TARGET_DEG = 10.0
ON_TARGET_DWELL_S = 1.0


@dataclass(frozen=True)
class LiveError:
    """One tracked probe pose against its target.

    Attributes:
        position_mm: e_pos, the distance between the probe's and the target's face centres.
        along_skin_mm: The part of that offset in the target's skin plane (across its beam).
        depth_mm: The part along the target's beam: positive when the probe is deeper than the target.
        tilt_deg: e_tilt, the angle between the beams.
        spin_deg: e_spin, the angle between the view-plane normals on the thoracic plane.
        move_cranial_mm, move_left_mm: Where to slide the probe on the skin to reach the target, in the
            patient's terms (negative: toward the feet, toward the patient's right).
        turn_deg: Which way to turn the probe about its beam: positive clockwise as the operator looks
            along the beam into the patient (the sonographers' "rotate clockwise").
        tip_cranial_deg, tip_left_deg: Which way to tip the probe's tail so that the beam meets the
            target's (positive: the tail toward the head, the patient's left).
    """

    position_mm: float
    along_skin_mm: float
    depth_mm: float
    tilt_deg: float
    spin_deg: float
    move_cranial_mm: float
    move_left_mm: float
    turn_deg: float
    tip_cranial_deg: float
    tip_left_deg: float

    def within(self, position_mm: float = ON_TARGET_MM, angle_deg: float = ON_TARGET_DEG) -> bool:
        return self.position_mm <= position_mm and self.tilt_deg <= angle_deg and self.spin_deg <= angle_deg

    def hint(self) -> str:
        """The largest correction first, in words (empty when within 2 mm and 2°)."""
        parts: list[tuple[float, str]] = []
        for mm, pos, neg in (
            (self.move_cranial_mm, "toward the head", "toward the feet"),
            (self.move_left_mm, "to the patient's left", "to the patient's right"),
        ):
            if abs(mm) >= 2.0:
                parts.append((abs(mm) / 10.0, f"slide {abs(mm):.0f} mm {pos if mm > 0 else neg}"))
        if abs(self.turn_deg) >= 2.0:
            way = "clockwise" if self.turn_deg > 0 else "counter-clockwise"
            parts.append((abs(self.turn_deg) / 10.0, f"turn {abs(self.turn_deg):.0f}° {way}"))
        tip = float(np.hypot(self.tip_cranial_deg, self.tip_left_deg))
        if tip >= 2.0:
            toward = (
                ("the head" if self.tip_cranial_deg > 0 else "the feet")
                if abs(self.tip_cranial_deg) >= abs(self.tip_left_deg)
                else ("the patient's left" if self.tip_left_deg > 0 else "the patient's right")
            )
            parts.append((tip / 10.0, f"tip the tail {tip:.0f}° toward {toward}"))
        return "; ".join(text for _, text in sorted(parts, key=lambda p: -p[0]))


def live_error(T_world_probe: np.ndarray, T_world_target: np.ndarray, T_world_thorax: np.ndarray) -> LiveError:
    """The tracked probe ``T_world_probe`` against the target ``T_world_target`` (both P to W, (4,4)) on the
    patient whose thorax frame is ``T_world_thorax`` (4,4).

    Raises:
        GuidanceError: a pose that is not rigid, or a beam along the thoracic plane's normal's
            perpendicular (spin undefined).
    """
    try:
        T = check_rigid(T_world_probe, "T_world_probe")
        G = check_rigid(T_world_target, "T_world_target")
        Th = check_rigid(T_world_thorax, "T_world_thorax")
    except ValueError as e:
        raise GuidanceError(str(e)) from None
    n_thorax = Th[:3, 2]
    offset = G[:3, 3] - T[:3, 3]  # from the probe to the target
    beam = G[:3, 2]
    depth = float(-(offset @ beam))  # the probe beyond the target along its beam: deeper
    across = offset - (offset @ beam) * beam
    left, cranial = Th[:3, 0], Th[:3, 1]
    # Turning about the beam: the signed angle from the probe's marker to the target's, about the probe's
    # beam (right-handed about +z, the beam into the patient: clockwise as the operator looks along it).
    y_probe, y_target, z = T[:3, 1], G[:3, 1] - (G[:3, 1] @ T[:3, 2]) * T[:3, 2], T[:3, 2]
    turn = float(np.degrees(np.arctan2(np.cross(y_probe, y_target) @ z, y_probe @ y_target)))
    # Tipping the tail: the beam must turn from the probe's toward the target's, so the tail (behind the face)
    # moves the other way; that direction on the thoracic plane, scaled by the tilt.
    tilt = tilt_error(T, G)
    away = -(G[:3, 2] - (G[:3, 2] @ T[:3, 2]) * T[:3, 2])
    away -= (away @ n_thorax) * n_thorax
    norm = float(np.linalg.norm(away))
    tip = np.degrees(tilt) * away / norm if norm > 1e-12 else np.zeros(3)
    return LiveError(
        position_mm=1000 * position_error(T[:3, 3], G[:3, 3]),
        along_skin_mm=1000 * float(np.linalg.norm(across)),
        depth_mm=1000 * depth,
        tilt_deg=float(np.degrees(tilt)),
        spin_deg=float(np.degrees(spin_error(T, G, n_thorax))),
        move_cranial_mm=1000 * float(across @ cranial),
        move_left_mm=1000 * float(across @ left),
        turn_deg=turn,
        tip_cranial_deg=float(tip @ cranial),
        tip_left_deg=float(tip @ left),
    )


class OnTarget:
    """Says "on target" once a probe has stayed within the thresholds for ``dwell_s`` seconds.

    Args:
        position_mm: Largest position error (e_pos).
        angle_deg: Largest tilt and spin.
        dwell_s: How long the probe must stay within them.
    """

    def __init__(
        self, position_mm: float = ON_TARGET_MM, angle_deg: float = ON_TARGET_DEG, dwell_s: float = ON_TARGET_DWELL_S
    ):
        if position_mm <= 0 or angle_deg <= 0 or dwell_s < 0:
            raise GuidanceError("on-target thresholds must be positive and the dwell time not negative")
        self.position_mm, self.angle_deg, self.dwell_s = position_mm, angle_deg, dwell_s
        self._since: float | None = None
        self._reached = False
        #: True for the one update at which the probe first counts as on target (for the audit log).
        self.reached_now = False

    def update(self, t: float, error: LiveError | None) -> bool:
        """Whether the probe is on target at time ``t`` (``error`` None: not tracked, so not on target).

        The first time it is, :attr:`reached_now` is true for that one update.
        """
        inside = error is not None and error.within(self.position_mm, self.angle_deg)
        if not inside:
            self._since = None
            self._reached = False
            self.reached_now = False
            return False
        if self._since is None:
            self._since = t
        on = t - self._since >= self.dwell_s
        self.reached_now = on and not self._reached
        self._reached = on
        return on
