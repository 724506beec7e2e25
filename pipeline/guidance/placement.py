"""Probe poses on the registered skin, one per offered scan plane (the paper's "Anatomy-Aware Probe Pose").

For each rule: the rule's landmark (or weighted mix) is projected along the
outward thoracic normal (the rib cage's normal there, perpendicular to the
thoracic long axis) onto the trunk surface by ray casting; the probe sits at the intersection,
pushed ``contact_offset`` along its beam into the skin for nominal contact
pressure, and is oriented by the rule: beam from the footprint-averaged skin
normal (tilted as the rule says), orientation marker toward the rule's
anatomical aim, projected onto the probe face. When the ray misses the skin,
the nearest surface point is used and the target is flagged ``on_surface=False``.

Output poses are ``T_world_probe`` in the probe frame P of docs/conventions.md:
+z the beam, +y toward the marker, +x = y × z.

Nothing here reads world up, gravity, the bed or the posture's name: every
site, beam and marker is resolved in the patient's own anatomy (skeleton
landmarks and lines, the thorax frame, the skin normals), so a body lying,
semi-recumbent, seated or standing gets the targets its anatomy gives, the same
in its body frame whatever its orientation in W (for a seated or standing
patient "caudal" is down, for a supine one it is along the bed; the rules say
"caudal", never "down"). The posture decides only which planes are offered
(:func:`~pipeline.guidance.rules.planes_for`); what gravity does to soft tissue
is not modelled (docs/guidance.md, Limitations).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.anatomy import ThoracicSkeleton, body_surface
from pipeline.anatomy.surface import BodySurface
from pipeline.body import PosedBody
from pipeline.geometry import NotRigidError, check_rigid, matrix_to_wxyz, normalize, orthonormalize
from pipeline.guidance.rules import DEFAULT_PRESET, RULES, Aim, GuidanceError, ScanPlaneRule, planes_for

#: Radius (m) over which the skin normal is averaged: about half a phased-array footprint.
FOOTPRINT_RADIUS = 0.015
#: The beam never leans further than this from the inward skin normal (a probe face cannot contact
#: the skin beyond it).
MAX_BEAM_TO_SKIN_NORMAL = float(np.deg2rad(85.0))
#: Largest accepted contact offset (m).
MAX_CONTACT_OFFSET = 0.02
_MAX_RAY = 0.45
#: The projection ray starts this far (m) inside the landmark.
RAY_BACKOFF = 0.03
#: A non-trunk hit farther than this (m) beyond the landmark is not its skin.
MAX_SOFT_TISSUE = 0.08

_JSON_KEYS = ("plane", "T_world_probe", "wxyz", "position", "landmark", "rule", "on_surface")


@dataclass(frozen=True, eq=False)
class ProbeTarget:
    """The proposed initial probe pose for one scan plane.

    Attributes:
        plane: Scan-plane name.
        T_world_probe: (4,4) pose of the probe frame P in W.
        landmark: Skeleton landmark the pose starts from (names joined by ``+`` for a weighted mix).
        rule: The rule in words.
        on_surface: False when the projection ray missed the skin and the nearest surface point was used.
        surface_normal: (3,) outward skin normal at the contact point (NaN when read back from
            targets.json, which does not store it).
    """

    plane: str
    T_world_probe: np.ndarray
    landmark: str
    rule: str
    on_surface: bool
    surface_normal: np.ndarray

    def __post_init__(self) -> None:
        try:
            T = check_rigid(self.T_world_probe, f"target {self.plane!r}: T_world_probe")
        except NotRigidError as e:
            raise GuidanceError(str(e)) from None
        n = np.array(self.surface_normal, dtype=np.float64).reshape(-1)
        if n.shape != (3,):
            raise GuidanceError(f"target {self.plane!r}: surface_normal must be a 3-vector")
        T.setflags(write=False)
        n.setflags(write=False)
        object.__setattr__(self, "T_world_probe", T)
        object.__setattr__(self, "surface_normal", n)

    @property
    def position(self) -> np.ndarray:
        """(3,) probe origin (centre of the transducer face) in W."""
        return self.T_world_probe[:3, 3].copy()

    @property
    def wxyz(self) -> np.ndarray:
        """(4,) orientation quaternion in wxyz order (w >= 0)."""
        return matrix_to_wxyz(self.T_world_probe[:3, :3])

    @property
    def beam(self) -> np.ndarray:
        """(3,) beam direction in W (probe +z)."""
        return self.T_world_probe[:3, 2].copy()

    @property
    def marker(self) -> np.ndarray:
        """(3,) orientation-marker direction in W (probe +y)."""
        return self.T_world_probe[:3, 1].copy()

    def to_json(self) -> dict[str, Any]:
        """The targets.json entry (row-major nested lists)."""
        return {
            "plane": self.plane,
            "T_world_probe": self.T_world_probe.tolist(),
            "wxyz": self.wxyz.tolist(),
            "position": self.position.tolist(),
            "landmark": self.landmark,
            "rule": self.rule,
            "on_surface": bool(self.on_surface),
        }

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> ProbeTarget:
        """Inverse of :meth:`to_json` (``T_world_probe`` is authoritative; ``wxyz``/``position`` are derived).

        Raises:
            GuidanceError: for a malformed entry.
        """
        if not isinstance(d, Mapping):
            raise GuidanceError("a target must be a JSON object")
        missing = [k for k in _JSON_KEYS if k not in d]
        if missing:
            raise GuidanceError(f"target lacks {', '.join(missing)}")
        try:
            T = np.asarray(d["T_world_probe"], dtype=np.float64)
        except (TypeError, ValueError):
            raise GuidanceError(f"target {d.get('plane')!r}: T_world_probe is not numeric") from None
        return ProbeTarget(
            plane=str(d["plane"]),
            T_world_probe=T,
            landmark=str(d["landmark"]),
            rule=str(d["rule"]),
            on_surface=bool(d["on_surface"]),
            surface_normal=np.asarray(d.get("surface_normal", [np.nan] * 3), dtype=np.float64),
        )


def targets_to_json(targets: Sequence[ProbeTarget]) -> dict[str, Any]:
    """``{"targets": [...]}``, the targets.json of a registration result."""
    return {"targets": [t.to_json() for t in targets]}


def targets_from_json(d: Mapping[str, Any]) -> tuple[ProbeTarget, ...]:
    """Inverse of :func:`targets_to_json`.

    Raises:
        GuidanceError: when ``d`` is not a targets.json.
    """
    if not isinstance(d, Mapping) or not isinstance(d.get("targets"), list):
        raise GuidanceError('targets.json must be {"targets": [...]}')
    return tuple(ProbeTarget.from_json(t) for t in d["targets"])


@dataclass(frozen=True)
class _Pose:
    contact: np.ndarray  # (3,) skin point
    beam: np.ndarray
    marker: np.ndarray
    normal: np.ndarray
    on_surface: bool


class _Placer:
    def __init__(self, surf: BodySurface, skeleton: ThoracicSkeleton):
        self.surf, self.sk = surf, skeleton
        self.poses: dict[str, _Pose] = {}

    def landmark(self, name: str) -> np.ndarray:
        try:
            return self.sk.landmarks[name]
        except KeyError:
            raise GuidanceError(f"the skeleton has no landmark {name!r} (backend {self.sk.backend!r})") from None

    def site(self, rule: ScanPlaneRule) -> np.ndarray:
        return sum((w * self.landmark(n) for n, w in rule.landmarks), np.zeros(3))

    def normal(self, rule: ScanPlaneRule) -> np.ndarray:
        """Outward thoracic normal at the rule's site: the weighted mean of its landmarks' normals."""
        for n, _ in rule.landmarks:
            self.landmark(n)
        return normalize(sum((w * self.sk.normal_of(n) for n, w in rule.landmarks), np.zeros(3)))

    def project(self, p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, bool]:
        """Skin point above landmark ``p`` along the outward thoracic normal ``n``, and whether the ray hit.

        The ray starts RAY_BACKOFF inside ``p`` so that a landmark lying slightly outside a thin
        body's skin still projects onto it.
        """
        o = (p - RAY_BACKOFF * n)[None]
        hit, _, _ = self.surf.cast(o, n[None], _MAX_RAY)
        if np.isfinite(hit[0]).all():
            return hit[0], True
        # Skin labelled as a limb (an arm pressed on the chest): accept it only close to the landmark.
        hit, _ = self.surf.cast_body(o, n[None], RAY_BACKOFF + MAX_SOFT_TISSUE)
        if np.isfinite(hit[0]).all():
            return hit[0], True
        pt, _ = self.surf.closest(p[None])
        return pt[0], False

    def aim(self, aim: Aim, at: np.ndarray) -> np.ndarray:
        if aim.landmark is not None:
            return normalize(self.landmark(aim.landmark) - at)
        if aim.line is not None:
            line = self.sk.lines.get(aim.line)
            if line is None:
                raise GuidanceError(f"the skeleton has no line {aim.line!r}")
            c, y = self.sk.long_axis()
            lv = (line - c) @ y
            order = np.argsort(lv)
            q = np.array([np.interp((at - c) @ y, lv[order], line[order, k]) for k in range(3)])
            return normalize(q - at)
        return normalize(self.sk.T_world_thorax[:3, :3] @ np.asarray(aim.direction, dtype=np.float64))

    def pose(self, plane: str) -> _Pose:
        if plane in self.poses:
            return self.poses[plane]
        rule = RULES[plane]
        if rule.rotate_from is not None:
            base = self.pose(rule.rotate_from)
            b, y = base.beam, base.marker
            phi = rule.rotation  # right-handed about the beam = clockwise as the operator sees it
            y = normalize(np.cos(phi) * y + np.sin(phi) * np.cross(b, y))
            out = _Pose(base.contact, b, y, base.normal, base.on_surface)
            self.poses[plane] = out
            return out
        p, n_out = self.site(rule), self.normal(rule)
        contact, hit = self.project(p, n_out)
        n_skin = self.surf.normals_at(contact[None], FOOTPRINT_RADIUS)[0]
        n_in = -n_skin if rule.tilt_reference == "skin" else -n_out
        if rule.beam_toward is None:
            b = n_in
        else:
            a = self.aim(rule.beam_toward, contact)
            if rule.beam_tilt is None:
                b = a
            else:
                t = a - (a @ n_in) * n_in
                tn = np.linalg.norm(t)
                b = n_in if tn < 1e-9 else np.cos(rule.beam_tilt) * n_in + np.sin(rule.beam_tilt) * t / tn
        b = _limit_to_cone(normalize(b), -n_skin, MAX_BEAM_TO_SKIN_NORMAL)
        assert rule.marker_toward is not None  # ScanPlaneRule: a rule that rotates no other pose has a marker aim
        m = self.aim(rule.marker_toward, contact)
        y = m - (m @ b) * b
        if np.linalg.norm(y) < 1e-6:  # marker aim along the beam: fall back on cephalad
            c = self.sk.cranial
            y = c - (c @ b) * b
        out = _Pose(contact, b, normalize(y), n_skin, hit)
        self.poses[plane] = out
        return out


def _limit_to_cone(b: np.ndarray, axis: np.ndarray, max_angle: float) -> np.ndarray:
    """``b`` rotated toward ``axis`` (both unit) until their angle is at most ``max_angle``."""
    ang = float(np.arccos(np.clip(b @ axis, -1.0, 1.0)))
    if ang <= max_angle:
        return b
    t = b - (b @ axis) * axis
    tn = np.linalg.norm(t)
    if tn < 1e-9:
        return axis
    return np.cos(max_angle) * axis + np.sin(max_angle) * t / tn


def place_probes(
    body: PosedBody,
    skeleton: ThoracicSkeleton,
    posture: str,
    preset: str = DEFAULT_PRESET,
    contact_offset: float = 0.003,
) -> tuple[ProbeTarget, ...]:
    """Initial probe poses on the skin for every plane ``preset`` offers in ``posture``.

    Args:
        body: The registered body in W (its trunk surface receives the probes).
        skeleton: Its fitted thoracic skeleton.
        posture: One of :data:`pipeline.postures.POSTURES`; it selects the offered planes only
            (placement itself is resolved in the anatomy, see the module docstring).
        preset: Availability preset (see :data:`~pipeline.guidance.rules.AVAILABILITY_PRESETS`).
        contact_offset: How far (m) each probe is pushed along its beam into the skin.

    Returns:
        One :class:`ProbeTarget` per offered plane, in RULES order; empty (not an error) where the
        posture offers none under ``preset`` —
        :func:`~pipeline.guidance.rules.not_offered` says why for each plane left out.

    Raises:
        GuidanceError: for an unknown posture/preset, a bad offset, or a skeleton lacking a landmark.
    """
    planes = planes_for(posture, preset)
    if not (np.isfinite(contact_offset) and 0.0 <= contact_offset <= MAX_CONTACT_OFFSET):
        raise GuidanceError(f"contact_offset must be within [0, {MAX_CONTACT_OFFSET}] m, got {contact_offset!r}")
    if not planes:
        return ()
    placer = _Placer(body_surface(body), skeleton)
    out = []
    for plane in planes:
        rule = RULES[plane]
        pose = placer.pose(plane)
        x = np.cross(pose.marker, pose.beam)
        T = np.eye(4)
        T[:3, :3] = orthonormalize(np.stack([x, pose.marker, pose.beam], axis=1))
        T[:3, 3] = pose.contact + contact_offset * pose.beam
        out.append(
            ProbeTarget(
                plane=plane,
                T_world_probe=T,
                landmark=rule.landmark,
                rule=rule.description,
                on_surface=pose.on_surface,
                surface_normal=pose.normal,
            )
        )
    return tuple(out)
