"""The paper's evaluation metrics on a simulated case: e_depth, e_anatomy, e_utility, torso tilt and spin.

Everything here is a pure function of a registration's output (predicted probe poses and thorax
frame) and the simulation's ground truth (the true skin, and the targets the same rules give on
the true body). Distances are metres, angles radians.

- **e_depth** (paper: "depth and surface reconstruction error"): the novice aligns a probe with the
  predicted pose and moves it toward the body until it touches the *true* skin; e_depth is the
  distance between that contact and the predicted one. Both are taken before "slight pressure":
  the placement sinks its predicted probe ``press_depth`` along the beam into the predicted skin
  and the novice presses the same amount, so the predicted skin point is the predicted probe
  position less ``press_depth`` along the beam, and a perfect registration scores 0.
  :func:`skin_contact` finds where the push line through the predicted skin point meets the true
  skin: ahead when the predicted skin floats outside the body, behind when it lies inside (the
  novice's probe then rests on the skin above). When the line meets the skin nowhere within
  :data:`MAX_PUSH`, the nearest skin point is used and the contact is flagged ``nearest``. The push
  line is the predicted inward skin normal by default, or the predicted beam
  (:attr:`NoviceConfig.push`); both variants are always recorded.
- **e_anatomy**: predicted vs true target position, the true target being the same rule applied to
  the true body and its skeleton. This isolates the error the registration causes; the paper's
  e_anatomy (against palpated landmarks) also contains the disagreement between the rules and
  palpation, which a simulation built on the same rules cannot have.
- **e_utility**: the simulated novice's final probe position (the e_depth contact plus a random
  compliance slip along the skin, pressed in) vs the true target.
- **torso tilt / spin**: :func:`pipeline.guidance.metrics.torso_rotation_error` between the predicted
  and the true thorax frames (x left, y cranial, z anterior): tilt between the chest normals, spin
  between the left–right axes projected onto the predicted thoracic plane. The paper records one
  probe on each of the upper and lower sternum (normal to the torso, image plane along the
  sternum), i.e. the same two axes; here they come from the skeletons' thorax frames, one per case.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from pipeline.anatomy import ThoracicSkeleton
from pipeline.anatomy.surface import BodySurface
from pipeline.benchmark.config import METRICS, NoviceConfig
from pipeline.guidance import GuidanceError, ProbeTarget, pose_errors, position_error, torso_rotation_error
from pipeline.guidance.placement import FOOTPRINT_RADIUS

#: Farthest (m) a novice moves a probe along the push line looking for the skin; a line meeting the
#: skin only beyond this is not "the skin under the probe" (the registration's ICP corrects depth
#: by at most 0.25 m, a far larger error than any case here).
MAX_PUSH = 0.25

#: How a contact was found: ahead along the push line (predicted skin outside the body), behind it
#: (inside), or the nearest skin point when the line meets no skin within MAX_PUSH.
CONTACT_METHODS: tuple[str, ...] = ("forward", "backward", "nearest")


@dataclass(frozen=True)
class SkinContact:
    """Where a point moved along a line meets the true skin.

    Attributes:
        point: (3,) the contact point on the skin, in W.
        method: One of :data:`CONTACT_METHODS`.
    """

    point: np.ndarray
    method: str


def _vec3(v: np.ndarray, what: str, unit: bool = False) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise GuidanceError(f"{what} must be a finite 3-vector")
    if unit:
        n = np.linalg.norm(v)
        if n < 1e-9:
            raise GuidanceError(f"{what} must be non-zero")
        v = v / n
    return v


def _first_hit(
    mesh: trimesh.Trimesh, normals: np.ndarray, origin: np.ndarray, direction: np.ndarray
) -> tuple[float, float]:
    """(distance, normal·direction) of the ray's first hit on ``mesh``; (inf, 0) on a miss.

    normal·direction < 0 means the ray enters the body there (``normals`` point outward).
    """
    loc, _, tri = mesh.ray.intersects_location(origin[None], direction[None], multiple_hits=False)
    if not len(tri):
        return float("inf"), 0.0
    return float((loc[0] - origin) @ direction), float(normals[tri[0]] @ direction)


def skin_contact(
    surface: BodySurface, point: np.ndarray, direction: np.ndarray, max_push: float = MAX_PUSH
) -> SkinContact:
    """Where ``point``, moved along the line with inward ``direction``, touches the skin of ``surface``.

    The trunk is searched first (the novice lifts an arm off the chest), then the whole body (where
    chest skin carries an arm's label). Forward: the first hit along ``direction`` where the ray
    enters the body (the point was outside). Backward: the first hit against it where the ray leaves
    the body (the point was inside). Otherwise the nearest trunk point (``method="nearest"``).

    Args:
        surface: The true body's surface (:func:`pipeline.anatomy.body_surface`).
        point: (3,) start point in W.
        direction: (3,) the push direction, into the body, in W (normalised here).
        max_push: Farthest (m) along the line that counts.
    """
    p = _vec3(point, "point")
    u = _vec3(direction, "direction", unit=True)
    meshes = (
        (surface.mesh, surface.face_normals),
        (surface.full, surface.outward * np.asarray(surface.full.face_normals)),
    )
    for sign, method in ((1.0, "forward"), (-1.0, "backward")):
        d = sign * u
        for mesh, normals in meshes:
            dist, facing = _first_hit(mesh, normals, p, d)
            if dist <= max_push:
                # Forward must enter the body, backward must leave it; else this side has no contact.
                if (facing < 0) == (sign > 0):
                    return SkinContact(p + dist * d, method)
                break  # the first surface met faces the wrong way: the whole body will not do better
    q, _ = surface.closest(p[None])
    return SkinContact(q[0], "nearest")


def predicted_skin_point(target: ProbeTarget, press_depth: float) -> np.ndarray:
    """(3,) the predicted skin contact: the predicted probe position less ``press_depth`` along its beam."""
    return target.position - press_depth * target.beam


def push_direction(target: ProbeTarget, push: str) -> np.ndarray:
    """(3,) unit direction in which the novice moves the probe onto the skin (``normal`` or ``beam``).

    ``normal`` is the inward predicted skin normal (:attr:`ProbeTarget.surface_normal`); a target read
    back from JSON has none, and then the beam is used.
    """
    if push == "normal":
        n = np.asarray(target.surface_normal, dtype=np.float64)
        if np.isfinite(n).all() and np.linalg.norm(n) > 1e-9:
            return -n / np.linalg.norm(n)
    elif push != "beam":
        raise GuidanceError(f"push must be 'normal' or 'beam', got {push!r}")
    return target.beam


def depth_error(predicted_skin: np.ndarray, contact: SkinContact, direction: np.ndarray) -> tuple[float, float]:
    """(e_depth, signed) in metres between the predicted skin point and the true skin ``contact``.

    ``signed`` is the offset along the inward push ``direction``: positive when the true skin lies
    deeper than predicted (the predicted surface floats above the patient), negative when the
    predicted skin lies inside the body.
    """
    offset = contact.point - _vec3(predicted_skin, "predicted_skin")
    return float(np.linalg.norm(offset)), float(offset @ _vec3(direction, "direction", unit=True))


@dataclass(frozen=True)
class GuidedProbe:
    """The simulated novice's final probe pose (the paper's p_guided) for one predicted target.

    Attributes:
        T_world_probe: (4,4) the guided pose in W.
        contact: Where the push line met the true skin (the e_depth contact).
        slip: (3,) the compliance slip along the skin that the novice added, in W (m).
    """

    T_world_probe: np.ndarray
    contact: SkinContact
    slip: np.ndarray

    @property
    def position(self) -> np.ndarray:
        return self.T_world_probe[:3, 3].copy()


def simulate_novice(
    surface: BodySurface, target: ProbeTarget, novice: NoviceConfig, rng: np.random.Generator
) -> GuidedProbe:
    """A novice following the overlay of the predicted ``target`` on the true skin, with compliance error.

    Steps: move the probe along the push line onto the true skin (:func:`skin_contact`); slip along
    the skin by N(0, position_sd²) in each tangent direction and return onto the skin (the nearest
    trunk point); hold the probe with the predicted orientation tilted by N(0, tilt_sd²) about a
    random axis in the probe face and turned by N(0, spin_sd²) about the beam; press the face
    ``press_depth`` in along that beam. Draws four normals and one uniform from ``rng``, always.
    """
    g = rng.normal(size=4)
    axis_angle = rng.uniform(0.0, 2.0 * np.pi)
    R_pred = target.T_world_probe[:3, :3]
    u = push_direction(target, novice.push)
    contact = skin_contact(surface, predicted_skin_point(target, novice.press_depth), u)
    n = surface.normals_at(contact.point[None], FOOTPRINT_RADIUS)[0]
    t1 = np.cross(n, R_pred[:, 1])  # the marker lies in the probe face, so never along a usable pose's normal
    if np.linalg.norm(t1) < 1e-6:
        t1 = np.cross(n, R_pred[:, 0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    slip = novice.position_sd * (g[0] * t1 + g[1] * t2)
    q, _ = surface.closest((contact.point + slip)[None])
    local_axis = np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
    R_comp = Rotation.from_rotvec(novice.tilt_sd * g[2] * local_axis) * Rotation.from_rotvec(
        [0.0, 0.0, novice.spin_sd * g[3]]
    )
    R = R_pred @ R_comp.as_matrix()
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = q[0] + novice.press_depth * R[:, 2]
    return GuidedProbe(out, contact, q[0] - contact.point)


@dataclass(frozen=True)
class PlaneScore:
    """Every error of one predicted scan-plane target (metres, radians; NaN where undefined).

    Attributes:
        plane: Scan-plane name.
        e_depth: Predicted vs true skin contact along the configured push line.
        depth_signed: e_depth along the inward push (+: the predicted surface floats above the skin).
        contact: How that contact was found (:data:`CONTACT_METHODS`).
        e_depth_normal, e_depth_beam: e_depth with the push along the predicted skin normal and along
            the predicted beam (one of them equals ``e_depth``).
        e_anatomy: Predicted vs true target position.
        e_utility: Simulated novice's guided position vs true target position.
        target_tilt, target_spin: Predicted vs true target orientation (the paper's e_tilt, e_spin;
            spin on the predicted thoracic plane).
        guided_tilt, guided_spin: Guided vs true target orientation.
        on_surface: Whether the predicted target's projection ray hit the predicted skin.
        counted_in: The metrics of :data:`METRICS` for which this plane counts in the tables (the
            paper measured e_depth and e_anatomy on different planes); every metric is computed.
    """

    plane: str
    e_depth: float
    depth_signed: float
    contact: str
    e_depth_normal: float
    e_depth_beam: float
    e_anatomy: float
    e_utility: float
    target_tilt: float
    target_spin: float
    guided_tilt: float
    guided_spin: float
    on_surface: bool
    counted_in: tuple[str, ...] = METRICS

    def to_json(self) -> dict[str, object]:
        d: dict[str, object] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["counted_in"] = list(self.counted_in)
        return d


def _orientation(T_a: np.ndarray, T_b: np.ndarray, n_thorax: np.ndarray) -> tuple[float, float]:
    try:
        e = pose_errors(T_a, T_b, n_thorax)
        return e.tilt, e.spin
    except GuidanceError:  # spin undefined: a view-plane normal along the thoracic normal
        return float(np.arccos(np.clip(T_a[:3, 2] @ T_b[:3, 2], -1.0, 1.0))), float("nan")


def score_plane(
    surface: BodySurface,
    predicted: ProbeTarget,
    truth: ProbeTarget,
    n_thorax: np.ndarray,
    novice: NoviceConfig,
    rng: np.random.Generator,
) -> PlaneScore:
    """Score one predicted target against the truth.

    Args:
        surface: The true body's surface.
        predicted: The registration's target for the plane.
        truth: The same plane's target on the true body.
        n_thorax: (3,) the predicted thorax's chest normal (the spin's reference plane).
        novice: The simulated novice.
        rng: The novice's random stream for this plane.
    """
    if predicted.plane != truth.plane:
        raise GuidanceError(f"cannot score {predicted.plane!r} against {truth.plane!r}")
    guided = simulate_novice(surface, predicted, novice, rng)
    skin = predicted_skin_point(predicted, novice.press_depth)
    u = push_direction(predicted, novice.push)
    e_depth, signed = depth_error(skin, guided.contact, u)
    other = "beam" if novice.push == "normal" else "normal"
    u_other = push_direction(predicted, other)
    e_other, _ = depth_error(skin, skin_contact(surface, skin, u_other), u_other)
    tt, ts = _orientation(predicted.T_world_probe, truth.T_world_probe, n_thorax)
    gt, gs = _orientation(guided.T_world_probe, truth.T_world_probe, n_thorax)
    return PlaneScore(
        plane=predicted.plane,
        e_depth=e_depth,
        depth_signed=signed,
        contact=guided.contact.method,
        e_depth_normal=e_depth if novice.push == "normal" else e_other,
        e_depth_beam=e_depth if novice.push == "beam" else e_other,
        e_anatomy=position_error(predicted.position, truth.position),
        e_utility=position_error(guided.position, truth.position),
        target_tilt=tt,
        target_spin=ts,
        guided_tilt=gt,
        guided_spin=gs,
        on_surface=bool(predicted.on_surface),
    )


def torso_errors(predicted: ThoracicSkeleton, truth: ThoracicSkeleton) -> tuple[float, float]:
    """(tilt, spin) in radians between the predicted and the true thorax frames."""
    return torso_rotation_error(predicted.T_world_thorax, truth.T_world_thorax)


__all__ = [
    "CONTACT_METHODS",
    "GuidedProbe",
    "MAX_PUSH",
    "PlaneScore",
    "SkinContact",
    "depth_error",
    "predicted_skin_point",
    "push_direction",
    "score_plane",
    "simulate_novice",
    "skin_contact",
    "torso_errors",
]
