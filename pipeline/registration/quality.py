"""The quality gate: does the registered body explain the scan, or only sit near it?

The fit's own residual (labelled points to the nearest vertex) looks only at the points the
fit claimed, within a few centimetres: a body turned back to front, or fitted onto a chair,
scores as well as a right one. The gate measures what such a fit gets wrong:

* ``visible_distance_mm``: median distance from the model surface a sensor would see to the
  nearest patient point — a wrong facing or posture shows surface where nothing was seen;
* ``scan_distance_mm``: median distance from the patient's points to the model — points the
  fit leaves unexplained;
* ``free_space_violation``: share of the observed points in the model's silhouette lying
  behind its surface (the sensor saw through where the model is);
* ``explained_fraction``: share of the patient's points within 3 cm of the model — a fit onto
  furniture, or onto half a person, explains little of the object it claims;
* ``part_coverage``: share of the six coarse parts (head, torso, arms, legs) with points;
* ``left_right_consistent``: the points labelled left lie on the body's left;
* ``support_plausible``: a lying body rests on a plane under it, a standing one on the floor,
  and none sinks into its support;
* ``off_centre`` (prior-free start only): the body was fitted to a second person-sized object
  rather than the one at the capture's centre, because that one fitted worse — a bystander, or
  a patient the search could not fit;
* ``facing_view_deg``: how far the sensors that saw the trunk were, at best, from the body's
  front–back axis (0° straight in front or behind, 90° side-on). From a profile, a body and the
  same body turned around explain the points almost alike (seen on real scans), so the
  prior-free start's facing is not trusted beyond the limit;
* ``posture_margin_mm`` (prior-free start only): how much better the winning start scored than
  the best start facing another way — a close call is not trusted;
* ``faces_near_head`` / ``faces_disagreeing`` (prior-free start on a coloured cloud): faces
  found in the patient's colours near the fitted head, and how many of them the head looks away
  from (:mod:`pipeline.registration.face_cue`) — a body back to front.

Each has a threshold (:class:`QualityThresholds`); ``ok`` is false when any is crossed, and
``reasons`` names each one in words a clinician can act on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import trimesh
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.body import COARSE_PARTS, PART_INDEX, PosedBody
from pipeline.geometry import normalize
from pipeline.postures import LYING_POSTURES
from pipeline.registration.face_cue import face_agreement
from pipeline.registration.posture_search import SearchResult
from pipeline.registration.scene_analysis import Support
from pipeline.registration.visibility import solid_mask, surface_distance, visibility_terms

_MAX_POINTS = 20_000  # points scored (random subset): the gate is a statistic, not a per-point check
_GRAPH_POINTS = 12_000  # points whose 4 cm neighbourhood graph finds the object the fit claims


@dataclass(frozen=True)
class QualityThresholds:
    """Where a registration stops being trustworthy."""

    max_visible_distance_mm: float = 35.0
    max_scan_distance_mm: float = 25.0
    max_free_space_violation: float = 0.35
    min_explained_fraction: float = 0.6
    min_part_coverage: float = 0.5  # of the six coarse parts; the torso is always required
    min_points_per_part: int = 30
    max_support_gap: float = 0.08  # m between a resting body's lowest point and its support
    min_side_agreement: float = 0.8
    max_facing_view_deg: float = 70.0  # prior-free start: the trunk was seen no nearer its front or back than this
    min_posture_margin_mm: float = 5.0  # prior-free start: the best start of another facing scored this close
    max_face_disagreement: float = 0.5  # share of the faces seen near the head that it looks away from (below it)


@dataclass(frozen=True)
class Quality:
    """The gate's verdict and the measured terms (see the module docstring)."""

    ok: bool
    reasons: tuple[str, ...]
    visible_distance_mm: float
    scan_distance_mm: float
    free_space_violation: float
    explained_fraction: float
    part_coverage: float
    left_right_consistent: bool
    support: str
    support_plausible: bool
    posture: str
    posture_margin_mm: float | None
    patient_points: int
    off_centre: bool = False
    facing_view_deg: float | None = None
    faces_near_head: int | None = None
    faces_disagreeing: int | None = None
    thresholds: QualityThresholds = field(default_factory=QualityThresholds)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["reasons"] = list(self.reasons)
        if d["posture_margin_mm"] is not None and not np.isfinite(d["posture_margin_mm"]):
            d["posture_margin_mm"] = None
        return d


def _claimed_object(pts: np.ndarray, eligible: np.ndarray, labels: np.ndarray, body: PosedBody) -> np.ndarray:
    """Indices of the object the fit claims: off-support points connected to the labelled ones near the body.

    The objects are the connected groups (4 cm links) of a subset of the points, and every other
    point joins the group of its nearest subset point: the graph over all of them had cost half the
    gate's time (docs/profile.md) and 12 000 points a few centimetres apart hold the same groups.
    """
    near = np.flatnonzero(eligible & (cKDTree(body.vertices).query(pts, distance_upper_bound=0.4)[0] < 0.4))
    if len(near) == 0:
        return near
    rng = np.random.default_rng(0)
    if len(near) > 40_000:
        near = np.sort(rng.choice(near, 40_000, replace=False))
    nodes = near if len(near) <= _GRAPH_POINTS else np.sort(rng.choice(near, _GRAPH_POINTS, replace=False))
    tree = cKDTree(pts[nodes])
    _, node_comp = connected_components(
        tree.sparse_distance_matrix(tree, 0.04, output_type="coo_matrix"), directed=False
    )
    dist, nearest = tree.query(pts[near])
    comp, joined = node_comp[nearest], dist < 0.04  # a point farther from every node joins no group
    labelled = labels[near] >= 0
    # The groups the fit took points from.
    claimed = np.bincount(comp[labelled & joined], minlength=node_comp.max() + 1) > 50
    return near[(joined & claimed[comp]) | labelled]


def assess_quality(
    body: PosedBody,
    pts: np.ndarray,
    origins: np.ndarray | None,
    labels: np.ndarray,
    eligible: np.ndarray,
    support: Support,
    posture: str,
    search: SearchResult | None = None,
    thresholds: QualityThresholds = QualityThresholds(),
) -> Quality:
    """Measure the registered body against the cloud and decide whether it can be trusted.

    Args:
        body: The fitted body in W.
        pts: (N,3) the capture's points.
        origins: (N,3) each point's sensor origin, or None (a sensor above the patient is assumed).
        labels: (N,) the final part label per point (−1 none).
        eligible: (N,) points that may belong to the patient (off the support).
        support: The scene's support.
        posture: The fitted posture.
        search: The prior-free start's outcome, when it ran (its patient cluster and margin).
        thresholds: The gate's limits.
    """
    rng = np.random.default_rng(0)
    if search is not None:
        obj = search.patient[eligible[search.patient]]
    else:
        obj = _claimed_object(pts, eligible, labels, body)
    obj = np.union1d(obj, np.flatnonzero(labels >= 0))
    if len(obj) > _MAX_POINTS:
        obj = np.sort(rng.choice(obj, _MAX_POINTS, replace=False))
    patient = pts[obj]
    assumed_sensor = origins is None
    if origins is None:
        origins = np.broadcast_to(np.median(patient, axis=0) + 2.0 * support.up, pts.shape)
    mesh = trimesh.Trimesh(body.vertices, body.faces, process=False)
    normals = np.asarray(mesh.vertex_normals)
    near_scene = np.flatnonzero(np.linalg.norm(pts - body.vertices.mean(axis=0), axis=1) < 2.0)
    if len(near_scene) > 2 * _MAX_POINTS:
        near_scene = np.sort(rng.choice(near_scene, 2 * _MAX_POINTS, replace=False))
    # Free space is judged on solid points only: flying pixels lie behind every depth edge.
    near_scene = near_scene[solid_mask(pts[near_scene], origins[near_scene])]
    terms = visibility_terms(body.vertices, normals, patient, pts[near_scene], origins[near_scene])
    d_scan = surface_distance(mesh, patient)[0] if len(patient) else np.zeros(1)

    reasons: list[str] = []
    t = thresholds
    visible_mm = 1000 * terms.visible_median
    scan_mm = 1000 * float(np.median(d_scan))
    explained = float(np.mean(d_scan < 0.03))
    if visible_mm > t.max_visible_distance_mm:
        reasons.append(
            f"the body's visible surface lies {visible_mm:.0f} mm (median) from the scan "
            f"(limit {t.max_visible_distance_mm:.0f} mm): "
            "wrong posture or facing?"
        )
    if scan_mm > t.max_scan_distance_mm:
        reasons.append(
            f"the patient's points lie {scan_mm:.0f} mm (median) from the body (limit {t.max_scan_distance_mm:.0f} mm)"
        )
    if terms.free_space > t.max_free_space_violation:
        reasons.append(
            f"{100 * terms.free_space:.0f}% of the observed points in the body's outline lie behind its surface "
            f"(limit {100 * t.max_free_space_violation:.0f}%): the sensor saw through where the body was placed"
        )
    if explained < t.min_explained_fraction:
        reasons.append(
            f"the body explains only {100 * explained:.0f}% of the object it was fitted to "
            f"(limit {100 * t.min_explained_fraction:.0f}%): "
            "fitted onto furniture or onto part of a person?"
        )

    lab = labels[labels >= 0]
    covered = [
        name
        for name, parts in COARSE_PARTS.items()
        if np.isin(lab, [PART_INDEX[p] for p in parts]).sum() >= t.min_points_per_part
    ]
    coverage = len(covered) / len(COARSE_PARTS)
    if "torso" not in covered or coverage < t.min_part_coverage:
        missing = [n.replace("_", " ") for n in COARSE_PARTS if n not in covered]
        reasons.append(f"too little of the body was seen: no points on the {', '.join(missing)}")

    consistent = _sides_agree(body, pts, labels, t.min_side_agreement)
    if not consistent:
        reasons.append("points labelled left and right lie on the wrong sides of the body (crossed or mirrored fit)")

    plausible, why = _support_plausible(body, support, posture, t.max_support_gap)
    if not plausible:
        reasons.append(why)

    off_centre = search is not None and search.candidate > 0
    if off_centre:
        reasons.append(
            "the body was fitted to a person-sized object off the capture's centre, not to the central one "
            "(which fitted worse): check that it is the patient, or capture the patient at the centre"
        )
    facing_view = None if assumed_sensor else _facing_view_deg(body, pts, origins, labels)
    if search is not None and facing_view is not None and facing_view > t.max_facing_view_deg:
        reasons.append(
            f"the sensors saw the body only from the side ({facing_view:.0f}° off its front–back axis, "
            f"limit {t.max_facing_view_deg:.0f}°): front and back are easily swapped from there — "
            "check which way the patient faces, or add a view from the front"
        )
    margin = None if search is None else 1000 * search.margin
    if margin is not None and margin < t.min_posture_margin_mm:
        reasons.append(
            "the prior-free start could not tell the facing apart: "
            f"a start facing another way scored within {margin:.1f} mm "
            f"(limit {t.min_posture_margin_mm:.0f} mm)"
        )
    faces = None
    if search is not None and search.head is not None:
        faces = face_agreement(search.faces, search.head, body.vertices)
        if faces.near and faces.share >= t.max_face_disagreement:
            reasons.append(
                f"the sensor saw a face at the body's head ({faces.disagreeing} of {faces.near} sightings there), "
                "but the head looks away from it: front and back swapped?"
            )
    return Quality(
        ok=not reasons,
        reasons=tuple(reasons),
        visible_distance_mm=visible_mm,
        scan_distance_mm=scan_mm,
        free_space_violation=terms.free_space,
        explained_fraction=explained,
        part_coverage=coverage,
        left_right_consistent=consistent,
        support=_support_kind(support, posture),
        support_plausible=plausible,
        posture=posture,
        posture_margin_mm=margin,
        patient_points=len(obj),
        off_centre=off_centre,
        facing_view_deg=facing_view,
        faces_near_head=None if faces is None else faces.near,
        faces_disagreeing=None if faces is None else faces.disagreeing,
        thresholds=thresholds,
    )


def _facing_view_deg(body: PosedBody, pts: np.ndarray, origins: np.ndarray, labels: np.ndarray) -> float | None:
    """Angle (°) between the body's front–back axis and the nearest ray of a sensor that saw its trunk.

    The trunk's points (labelled torso) name the sensors; their origins are rounded to a
    centimetre, so a sensor seen from thousands of points counts once.
    """
    trunk = np.isin(labels, (PART_INDEX["upper_torso"], PART_INDEX["lower_torso"]))
    if not trunk.any():
        return None
    left = body.joint("left_hip") - body.joint("right_hip") + body.joint("left_shoulder") - body.joint("right_shoulder")
    anterior = normalize(np.cross(left, body.joint("neck") - body.joint("pelvis")))
    sensors = np.unique(np.round(origins[trunk], 2), axis=0)
    rays = normalize(sensors - body.joint("spine"))
    return float(np.degrees(np.arccos(np.clip(np.max(np.abs(rays @ anterior)), 0.0, 1.0))))


def _sides_agree(body: PosedBody, pts: np.ndarray, labels: np.ndarray, minimum: float) -> bool:
    """Whether the points labelled as left limbs lie left of the body's sagittal plane, and right ones right."""
    left_axis = body.joint("left_hip") - body.joint("right_hip")
    left_axis /= np.linalg.norm(left_axis)
    centre = body.joint("pelvis")
    votes = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        ids = [PART_INDEX[p] for p in PART_INDEX if p.startswith(side) and "hand" not in p]
        sel = np.isin(labels, ids)
        if sel.sum() >= 30:
            votes.append(float(np.mean(sign * ((pts[sel] - centre) @ left_axis) > 0)))
    return all(v >= minimum for v in votes)


def _support_kind(support: Support, posture: str) -> str:
    if support.plane is None:
        return "none"
    if posture == "seated":
        return "chair"
    if support.kind == "bed" or (posture in LYING_POSTURES or posture == "semi_recumbent") and support.floor is None:
        return "bed"
    return "floor"


def _support_plausible(body: PosedBody, support: Support, posture: str, max_gap: float) -> tuple[bool, str]:
    """Whether the body rests on what a body in that posture rests on, without sinking into it.

    Lying bodies rest on the support plane under them (bed, or a lone floor); standing and
    seated ones on the floor — their legs pass below a raised plane such as a bed or a sofa seat.
    """
    lying = posture in LYING_POSTURES or posture == "semi_recumbent"
    resting = support.plane if lying else support.floor
    if resting is None:
        return True, ""
    h = resting.height(body.vertices)
    if np.mean(h < -0.05) > 0.05:
        return (
            False,
            f"the body sinks {-100 * float(np.min(h)):.0f} cm into the {_support_kind(support, posture)} it rests on",
        )
    if posture != "seated" and abs(float(np.min(h))) > max_gap:
        what = "bed or floor" if lying else "floor"
        return (
            False,
            f"a {posture.replace('_', ' ')} body should rest on the {what}, "
            f"but its lowest point is {100 * abs(float(np.min(h))):.0f} cm from it",
        )
    return True, ""


__all__ = ["Quality", "QualityThresholds", "assess_quality"]
