"""The prior-free start: which posture, which way, and where, from the point cloud alone.

For captures without mesh-recovery priors. A depth scan of a person does not say by itself
whether they lie, sit or stand, nor which way they face; a template matched by a
one-directional distance picks the wrong answer on real scans (backs fit fronts, lateral
bodies fit supine ones). So the start is a search over hypotheses:

    limb configuration (straight, flexed, either lateral layout) × orientation,

where the orientations put the cranial axis along the patient's long axis (either way) or along
up, rolled about itself in steps: that spans front/back, head/foot and either side down. Each
hypothesis is moved onto the patient by a rigid ICP and scored by the visibility-aware terms of
:mod:`pipeline.registration.visibility`: the model surface facing a sensor must be explained by
points, and no observed point may lie behind the model along its sensor ray. The best of each
kind (head end, side up) is sized to the patient and refined by a short fit; the best refined
one wins. It is checked against itself turned around (front and back swapped, refined alike),
its legs and arms are searched (:mod:`pipeline.registration.limb_placement`), and the posture is read from
its joints.

What the scene offers decides nothing by itself: a raised plane under the patient favours
lying postures only through the scores (a bed is where lying bodies are, but people sit on
beds too).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.body import JOINT_NAMES, BodyModel, BodyParams
from pipeline.body.ik import limb_pose
from pipeline.postures import FAMILIES, LYING_POSTURES, POSTURES, classify_posture
from pipeline.registration.bedding import Bedding, find_bedding, unexplained_share
from pipeline.registration.config import SearchConfig
from pipeline.registration.errors import RegistrationError
from pipeline.registration.face_cue import FaceSighting, HeadLandmarks, face_agreement, find_faces
from pipeline.registration.fitting import (
    EVERYTHING,
    GLOBAL,
    BedSupport,
    FitSettings,
    PosePrior,
    ScanTerm,
    ShapePenalty,
    Stage,
    SurfaceTerm,
    TermSpec,
    fit,
)
from pipeline.registration.icp import estimate_normals
from pipeline.registration.limb_placement import place_limbs
from pipeline.registration.scene_analysis import Support, analyse_support, within_outline
from pipeline.registration.visibility import VisibilityTerms, solid_mask, visibility_terms


@dataclass(frozen=True, eq=False)
class Hypothesis:
    """One candidate start.

    Attributes:
        posture: The posture family.
        heading: (3,) the family's heading in W (see :mod:`pipeline.postures`).
        params: The body placed there (after refinement, when refined).
        terms: Its visibility terms.
        refined: Whether the short fit ran.
        face: What the faces seen in the patient's colours say against it, in [0, 1]
            (:attr:`pipeline.registration.face_cue.FaceAgreement.penalty`).
    """

    posture: str
    heading: np.ndarray
    params: BodyParams
    terms: VisibilityTerms
    refined: bool = False
    face: float = 0.0

    def cost(self, config: SearchConfig) -> float:
        return self.terms.cost(config.free_space_weight) + config.face_weight * self.face


@dataclass(frozen=True, eq=False)
class SearchResult:
    """The prior-free start's outcome.

    Attributes:
        best: The winning hypothesis.
        hypotheses: Every hypothesis, best first (refined ones carry refined terms).
        support: The support found.
        patient: (M,) indices of the patient's points in the cloud.
        margin: Cost gap (m) between the winner and the best hypothesis of another posture or
            facing (more than 90° apart), or the winner turned around; small means the start was a
            close call.
        notes: What a user should know about the search.
        facing: Costs (m) of the winner as found and turned around (front and back swapped, refined
            alike), the better kept; None without the facing check.
        faces: The faces seen in the patient's colours (empty for a cloud without colour).
        head: The body model's head landmarks the faces are compared with.
        bedding: The bedding under the head taken out of the patient's points, if any
            (:mod:`pipeline.registration.bedding`).
        candidate: Rank of the object fitted among the person-sized candidates (0: the largest,
            most central one, where a capture centred on the patient puts the patient).
    """

    best: Hypothesis
    hypotheses: list[Hypothesis]
    support: Support
    patient: np.ndarray
    margin: float
    notes: list[str] = field(default_factory=list)
    facing: tuple[float, float] | None = None
    faces: list[FaceSighting] = field(default_factory=list)
    head: HeadLandmarks | None = None
    bedding: Bedding | None = None
    candidate: int = 0


def _clusters(points: np.ndarray, link: float, min_points: int) -> list[np.ndarray]:
    """Connected groups of points (link distance), largest first."""
    tree = cKDTree(points)
    _, comp = connected_components(tree.sparse_distance_matrix(tree, link, output_type="coo_matrix"), directed=False)
    counts = np.bincount(comp)
    order = np.argsort(-counts)
    return [np.flatnonzero(comp == c) for c in order if counts[c] >= min_points]


def _on_large_planes(points: np.ndarray, normals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N,) bool: points of large vertical planes (walls, cupboard fronts), which join a person to the room.

    Only points whose own normal agrees with the plane's are taken: a person standing where
    the plane passes keeps the band of points that cross it.
    """
    on_plane = np.zeros(len(points), dtype=bool)
    for _ in range(4):
        idx = np.flatnonzero(~on_plane)
        if len(idx) < 1000:
            break
        best, best_in = None, 0
        sample = idx if len(idx) <= 20_000 else rng.choice(idx, 20_000, replace=False)
        P = points[sample]
        for _ in range(200):
            a, b, c = P[rng.choice(len(P), 3, replace=False)]
            n = np.cross(b - a, c - a)
            if np.linalg.norm(n) < 1e-9:
                continue
            n /= np.linalg.norm(n)
            if abs(n[2]) > 0.3:
                continue  # horizontal planes are supports, handled elsewhere
            count = int(np.sum(np.abs((P - a) @ n) < 0.015))
            if count > best_in:
                best, best_in = (n, float(n @ a)), count
        if best is None:
            break
        n, d = best
        on = (np.abs(points[idx] @ n - d) < 0.02) & (np.abs(normals[idx] @ n) > 0.8)
        inl = points[idx[on]]
        if len(inl) < 0.05 * len(points):
            break
        # A wall is big in both in-plane directions (a person's flat back is not).
        u = np.cross(n, [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        span_h = np.percentile(inl @ u, 95) - np.percentile(inl @ u, 5)
        span_v = np.percentile(inl[:, 2], 95) - np.percentile(inl[:, 2], 5)
        if span_h < 1.0 or span_v < 1.0:
            break
        on_plane[idx[on]] = True
    return on_plane


def find_patient(
    points: np.ndarray,
    support: Support,
    rng: np.random.Generator,
    config: SearchConfig = SearchConfig(),
    origins: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Candidate patients: person-sized clusters off the support planes and walls, the largest first.

    A depth sensor smears depth edges into streaks of flying pixels along its rays, which join a
    person to the wall behind; a streak's local plane contains the ray, so points whose normal
    is nearly perpendicular to their ray (grazing) or with few neighbours are left out of the
    clustering. Support and wall planes are removed by their points' normals, so that a body
    crossing a plane's height is not cut in two.

    Raises:
        RegistrationError: when nothing person-sized is in the cloud.
    """
    tree = cKDTree(points)
    normals = estimate_normals(points, tree, 10)
    keep = solid_mask(points, origins, normals, tree)
    for plane in (support.plane, support.floor):
        if plane is not None:
            h = plane.height(points)
            flat = np.abs(normals @ plane.normal) > 0.8
            keep &= ~((np.abs(h) < 0.015) & flat)
            if plane is support.floor:
                keep &= h > -0.05
            else:  # below a bed's top, inside its outline: the mattress' sides and the frame
                keep &= ~((h < 0.012) & within_outline(points, plane, points[(np.abs(h) < 0.01) & flat]))
    keep &= ~_on_large_planes(points, normals, rng)
    idx = np.flatnonzero(keep)
    if len(idx) > 60_000:
        idx = np.sort(rng.choice(idx, 60_000, replace=False))
    if len(idx) < config.min_cluster_points:
        raise RegistrationError(
            f"only {len(idx)} points stand off the support planes: the point cloud shows no person "
            "(is +z of the world frame up, and is the cloud in metres?)"
        )
    sized = []
    for c in _clusters(points[idx], config.cluster_link, config.min_cluster_points):
        p = points[idx[c]]
        size = float(np.linalg.norm(np.percentile(p, 98, axis=0) - np.percentile(p, 2, axis=0)))
        if 0.6 < size < 3.0:
            sized.append(idx[c])
    if not sized:
        raise RegistrationError(
            "no person-sized object in the point cloud (0.6–3 m across after removing the floor, the bed and walls)"
        )
    # The patient fills the capture and stands at its centre; clutter and bystanders are smaller
    # or off to the side. Candidates are ranked by size and centrality.
    centre = np.median(points, axis=0)
    score = [len(c) / (1.0 + 2.0 * float(np.linalg.norm((np.median(points[c], axis=0) - centre)[:2]))) for c in sized]
    order = np.argsort(score)[::-1]
    return [sized[i] for i in order if score[i] >= 0.5 * score[order[0]]][:2]


def _template(body: BodyModel, configuration: str) -> BodyParams:
    """The mean body in a posture family's template pose, with the support frame S taken as W."""
    family = FAMILIES[configuration]
    params = body.default_params()
    rest = body.posed(params)
    params.pose = torch.as_tensor(
        limb_pose(rest.joints, {k: np.asarray(v) for k, v in family.segments.items()}), dtype=params.pose.dtype
    )[None]
    R = torch.as_tensor(family.R_support_body, dtype=params.global_orient.dtype)[None]
    return params.with_transform(R, torch.zeros(1, 3, dtype=params.translation.dtype))


def _rigid_align(
    vertices: np.ndarray, normals: np.ndarray, patient: np.ndarray, ptree: cKDTree, sensor: np.ndarray, iterations: int
) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) moving a template rigidly onto the patient: trimmed ICP both ways.

    Visible vertices are pulled onto points, and points onto vertices.

    Cheap (no body-model evaluation), so every hypothesis is compared where it fits best rather
    than where its template happened to land. Hand-written: a dozen lines of Kabsch, where a
    registration library would add a heavy dependency for one call.
    """
    R, t = np.eye(3), np.zeros(3)
    rng = np.random.default_rng(0)
    take = patient if len(patient) <= 3000 else patient[rng.choice(len(patient), 3000, replace=False)]
    for it in range(iterations):
        v = vertices @ R.T + t
        n = normals @ R.T
        visible = np.einsum("ij,ij->i", n, sensor - v) > 0
        limit = max(0.25 * (1.0 - it / max(iterations - 1, 1)), 0.06)
        d1, j1 = ptree.query(v[visible], distance_upper_bound=limit)
        ok1 = np.isfinite(d1)
        d2, j2 = cKDTree(v).query(take, distance_upper_bound=limit)
        ok2 = np.isfinite(d2)
        src = np.vstack([v[visible][ok1], v[j2[ok2]]])
        dst = np.vstack([patient[j1[ok1]], take[ok2]])
        if len(src) < 50:
            break
        cs, cd = src.mean(axis=0), dst.mean(axis=0)
        U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        dR = Vt.T @ D @ U.T
        R, t = dR @ R, dR @ (t - cs) + cd
    return R, t


def _moved(params: BodyParams, R: np.ndarray, t: np.ndarray) -> BodyParams:
    """``params`` with a rigid motion (v ↦ R v + t) applied to the whole body."""
    Rt = torch.as_tensor(R, dtype=params.global_orient.dtype)[None]
    tt = torch.as_tensor(t, dtype=params.translation.dtype)[None]
    return params.with_transform(Rt @ params.R_world_body(), params.translation @ Rt[0].T + tt)


def _normals(body: BodyModel, vertices: np.ndarray) -> np.ndarray:
    return np.asarray(trimesh.Trimesh(vertices, body.faces, process=False).vertex_normals)


def _statures(body: BodyModel) -> tuple[np.ndarray, np.ndarray] | None:
    """(grid, statures): the rest-pose stature (m) over the body model's height coefficient, or None without one."""
    if "height" not in body.shape_names:
        return None
    k = body.shape_names.index("height")
    lo, hi = (float(b[k]) for b in body.shape_bounds)
    grid = np.linspace(lo, hi, 9)
    p = body.default_params(batch_size=len(grid))
    p.shape[:, k] = torch.as_tensor(grid, dtype=p.shape.dtype)
    with torch.no_grad():
        z = body(p).vertices[..., 2]
    return grid, (z.amax(1) - z.amin(1)).double().numpy()


def _sized(
    body: BodyModel, h: Hypothesis, patient: np.ndarray, statures: tuple[np.ndarray, np.ndarray] | None
) -> BodyParams:
    """The hypothesis' body with its height coefficient set so that its extent along its own cranial
    axis matches the patient's (within ±12 %: a partial scan understates it), pelvis kept in place."""
    params = h.params.detach()
    if statures is None:
        return params
    grid, heights = statures
    k = body.shape_names.index("height")
    cranial = params.R_world_body()[0].double().numpy()[:, 2]
    v = body.posed(params).vertices
    extent_patient = np.percentile(patient @ cranial, 99.5) - np.percentile(patient @ cranial, 0.5)
    ratio = float(np.clip(extent_patient / max(np.ptp(v @ cranial), 1e-6), 0.88, 1.12))
    current = float(np.interp(float(params.shape[0, k]), grid, heights))
    params.shape[0, k] = float(np.interp(ratio * current, heights, grid))
    return params


def _refine(
    body: BodyModel,
    params: BodyParams,
    patient: np.ndarray,
    normals: np.ndarray,
    toward_sensor: np.ndarray,
    support: Support,
    rng: np.random.Generator,
    config: SearchConfig,
) -> BodyParams:
    """A short unlabelled fit both ways: visible model onto the scan, scan onto the model.

    A lying start is kept on its support plane (neither sunk into it nor floating above it).
    """
    n = config.refine_max_points
    take = patient if len(patient) <= n else patient[rng.choice(len(patient), n, replace=False)]
    terms: list[TermSpec] = [
        ScanTerm("scan", patient, normals, toward_sensor, config.refine_scan_distance, config.refine_w_scan),
        SurfaceTerm("points", take, None, config.refine_w_points),
        PosePrior(config.refine_w_pose_prior),
        ShapePenalty(config.refine_w_shape),
    ]
    lying = _posture(body.posed(params).joints, support.up) in LYING_POSTURES
    if support.plane is not None and lying:
        plane = support.plane
        sink, gap = config.refine_support_sink, config.refine_support_gap
        terms.append(BedSupport(plane.normal, plane.offset - sink, gap, config.refine_w_support))
    (g, a), (lr_g, lr_a) = config.refine_iterations, config.refine_learning_rates
    stages = [Stage("global", g, lr_g, GLOBAL), Stage("all", a, lr_a, EVERYTHING)]
    fitted, _ = fit(body, params, terms, stages, FitSettings(huber_k=config.refine_huber))
    return fitted


def search_posture(
    body: BodyModel,
    points: np.ndarray,
    origins: np.ndarray | None,
    rng: np.random.Generator,
    posture_hint: str | None = None,
    config: SearchConfig = SearchConfig(),
    colors: np.ndarray | None = None,
) -> SearchResult:
    """Find the posture, facing and placement of the patient in a point cloud (see the module docstring).

    Args:
        body: The body model to place.
        points: (N,3) the capture's cloud in W.
        origins: (N,3) each point's sensor origin, or None (then a sensor above the patient is assumed,
            which a one-sided scan from elsewhere contradicts: supply origins when you have them).
        rng: Random source (subsampling, RANSAC).
        posture_hint: Restricts the search to one family when given.
        config: The search's numbers.
        colors: (N,3) uint8 RGB per point, when the cloud has colour: faces found in it tell
            which way the head looks (:mod:`pipeline.registration.face_cue`).

    Raises:
        RegistrationError: when no person-sized object is found.
    """
    if posture_hint is not None and posture_hint not in POSTURES:
        raise RegistrationError(f"unknown posture hint {posture_hint!r}; choose one of {', '.join(POSTURES)}")
    full_points, full_origins = points, origins
    if len(points) > config.max_points:
        sel = np.sort(rng.choice(len(points), config.max_points, replace=False))
        points = points[sel]
        origins = None if origins is None else origins[sel]
    else:
        sel = np.arange(len(points))
    support = analyse_support(points, rng, config.support_min_fraction)
    solid = solid_mask(points, origins)
    candidates = find_patient(points, support, rng, config, origins)
    notes: list[str] = []
    up = support.up
    if origins is None:
        centre = np.median(points[candidates[0]], axis=0)
        origins = np.broadcast_to(centre + 2.0 * up, points.shape)
        notes.append("the capture has no sensor origins: a sensor above the patient was assumed")
    configurations = _configurations(posture_hint)
    templates = {name: _template(body, name) for name in configurations}
    keep = _template_subset(body)
    statures = _statures(body)
    head = HeadLandmarks.of(body)
    hyps: list[tuple[Hypothesis, int]] = []
    contexts = []
    faces: list[list[FaceSighting]] = []
    for ci, patient_idx in enumerate(candidates):
        patient = points[patient_idx]
        ptree = cKDTree(patient)
        near_scene = solid & (np.linalg.norm(points - patient.mean(axis=0), axis=1) < 2.0)
        contexts.append((patient, ptree, points[near_scene], origins[near_scene]))
        faces.append(_faces(full_points, full_origins, colors, ptree, origins[patient_idx], config))
        sensor = origins[patient_idx].mean(axis=0)
        for name in configurations:
            template = templates[name]
            v0 = body.posed(template).vertices
            n0 = _normals(body, v0)
            B0 = template.R_world_body()[0].double().numpy()  # the template's own B axes in W (S = W)
            for R_world_body in _orientations(patient, up, config, posture_hint):
                R = R_world_body @ B0.T  # turns the template (and its vertices about the origin)
                v, vn = v0[keep] @ R.T, n0[keep] @ R.T
                t = np.median(patient, axis=0) - np.median(v, axis=0)
                dR, dt = _rigid_align(v + t, vn, patient, ptree, sensor, config.rigid_iterations)
                R_total, t_total = dR @ R, dR @ t + dt
                v, vn = v0 @ R_total.T + t_total, n0 @ R_total.T
                terms = visibility_terms(v, vn, patient, contexts[ci][2], contexts[ci][3], ptree)
                heading = R_total @ B0 @ np.array([0.0, 0.0, 1.0])
                face = face_agreement(faces[ci], head, v).share
                hyps.append((Hypothesis(name, heading, _moved(template, R_total, t_total), terms, face=face), ci))
    hyps.sort(key=lambda hc: hc[0].cost(config))
    normals_of: dict[int, np.ndarray] = {}

    def normals(ci: int) -> np.ndarray:
        """Candidate ``ci``'s point normals (computed once per candidate's points)."""
        if ci not in normals_of:
            normals_of[ci] = estimate_normals(contexts[ci][0], contexts[ci][1], config.refine_normal_neighbours)
        return normals_of[ci]

    def refine_start(params: BodyParams, ci: int) -> BodyParams:
        """A start moved rigidly onto candidate ``ci`` and refined by a short fit."""
        patient, ptree, _, _ = contexts[ci]
        sensor = origins[candidates[ci]].mean(axis=0)
        toward_sensor = sensor - patient.mean(axis=0)
        toward_sensor /= np.linalg.norm(toward_sensor)
        v = body.posed(params).vertices
        R, t = _rigid_align(v[keep], _normals(body, v)[keep], patient, ptree, sensor, config.rigid_iterations)
        return _refine(body, _moved(params, R, t), patient, normals(ci), toward_sensor, support, rng, config)

    def hypothesis(posture: str, heading: np.ndarray, params: BodyParams, ci: int) -> Hypothesis:
        """A refined start, scored: its visibility terms and what the faces seen say against it."""
        patient, ptree, scene_pts, scene_org = contexts[ci]
        v = body.posed(params).vertices
        terms = visibility_terms(v, _normals(body, v), patient, scene_pts, scene_org, ptree)
        face = face_agreement(faces[ci], head, v).share
        return Hypothesis(posture, heading, params, terms, refined=True, face=face)

    limbs = tuple(name for name, on in (("leg", config.place_legs), ("arm", config.place_arms)) if on)

    def with_limbs(h: Hypothesis, ci: int) -> Hypothesis:
        if not limbs:
            return h
        patient, ptree, scene_pts, scene_org = contexts[ci]
        lying_on = support.plane if _posture(body.posed(h.params).joints, support.up) in LYING_POSTURES else None
        placed = place_limbs(
            body, h.params, patient, scene_pts, scene_org, config.free_space_weight, ptree, lying_on, limbs
        )
        return hypothesis(h.posture, h.heading, placed.params, ci)

    refined: list[tuple[Hypothesis, int]] = []
    for h, ci in _diverse(hyps, config.refine):
        params = refine_start(_sized(body, h, contexts[ci][0], statures), ci)
        refined.append((hypothesis(h.posture, h.heading, params, ci), ci))
    refined.sort(key=lambda hc: hc[0].cost(config))
    best, ci = _on_the_patient(refined, config)
    chosen = {id(h) for h, _ in refined}
    ranked = [h for h, c in refined + [hc for hc in hyps if id(hc[0]) not in chosen] if c == ci]
    margin = _margin(best, ranked, config)  # between the starts as the search compared them
    winner = best  # its place in the ranking goes to what it becomes below
    bedding = None
    if config.remove_bedding:
        bedding = _bedding(body, best, contexts[ci][0], normals(ci), support, rng, config)
    if bedding is not None:  # the patient without it, and the winner refined again on that
        off_bedding = ~bedding.contains(contexts[ci][0])
        candidates[ci] = candidates[ci][off_bedding]
        patient = contexts[ci][0][off_bedding]
        contexts[ci] = (patient, cKDTree(patient), contexts[ci][2], contexts[ci][3])
        normals_of.pop(ci, None)
        best = hypothesis(best.posture, best.heading, refine_start(_sized(body, best, patient, statures), ci), ci)
        notes.append(f"bedding under the head (a pillow, {bedding.area:.2f} m²) was taken out of the patient's points")
    placed = with_limbs(best, ci)
    facing = None
    if config.facing_check:
        twin = hypothesis(best.posture, -best.heading, refine_start(_turned_around(body, best.params), ci), ci)
        twin = with_limbs(twin, ci)
        facing = (placed.cost(config), twin.cost(config))
        if facing[1] < facing[0]:
            placed = twin
        margin = min(margin, abs(facing[1] - facing[0]))  # front or back: a close call is one too
    ranked = [placed if h is winner else h for h in ranked]
    best = placed
    return SearchResult(best, ranked, support, sel[candidates[ci]], margin, notes, facing, faces[ci], head, bedding, ci)


def _bedding(
    body: BodyModel,
    best: Hypothesis,
    patient: np.ndarray,
    normals: np.ndarray,
    support: Support,
    rng: np.random.Generator,
    config: SearchConfig,
) -> Bedding | None:
    """The bedding in a supine or prone winner's cluster that the winner leaves unexplained, or None.

    Only there does the head alone rest on the pillow. In lateral decubitus the lower arm and
    shoulder lie on it or against it, in its footprint below its top; taking it out took them
    out too, and the simulated lateral fits got worse (SIMULATION: 3 of 4 cases).
    """
    if support.plane is None:
        return None
    posed = body.posed(best.params)
    if _posture(posed.joints, support.up) not in _HEAD_ON_PILLOW:
        return None
    found = find_bedding(patient, normals, support.plane, rng, config.bedding)
    if found is None:
        return None
    share = unexplained_share(found, patient, posed.vertices, config.bedding.explained)
    return found if share >= config.bedding.min_unexplained else None


def _faces(
    points: np.ndarray,
    origins: np.ndarray | None,
    colors: np.ndarray | None,
    patient_tree: cKDTree,
    patient_origins: np.ndarray,
    config: SearchConfig,
) -> list[FaceSighting]:
    """Faces in the colours of a candidate's points, from the whole cloud (the search's subset is
    too sparse for a face): every point within 2 cm of the candidate's subset."""
    if colors is None or not config.find_faces:
        return []
    d, nearest = patient_tree.query(points, distance_upper_bound=0.02)
    on = np.flatnonzero(np.isfinite(d))
    ray_origins = patient_origins[nearest[on]] if origins is None else origins[on]
    return find_faces(points[on], np.asarray(colors)[on], ray_origins)


#: Limb configurations the search tries, each from the posture family that holds the limbs so:
#: straight (supine, prone, standing), hips and knees flexed (seated; laid back, semi-recumbent),
#: and the two lateral decubitus layouts. The posture itself is read from the fitted joints.
_CONFIGURATIONS: tuple[str, ...] = ("standing", "seated", "left_lateral", "right_lateral")
_HINTED: dict[str, tuple[str, ...]] = {
    "supine": ("standing",),
    "prone": ("standing",),
    "standing": ("standing",),
    "seated": ("seated",),
    "semi_recumbent": ("seated", "standing"),
    "left_lateral": ("left_lateral",),
    "right_lateral": ("right_lateral",),
}
_HEAD_ON_PILLOW = ("supine", "prone")  # postures whose head alone rests on a pillow (see _bedding)
_TEMPLATE_VERTICES = 3000  # vertices used while hypotheses are aligned and scored (a random subset)


def _posture(joints: np.ndarray, up: np.ndarray) -> str:
    """The posture (:data:`pipeline.postures.POSTURES`) that (J,3) joints show relative to ``up``."""
    return classify_posture(dict(zip(JOINT_NAMES, joints)), up)


def _configurations(posture_hint: str | None) -> tuple[str, ...]:
    return _HINTED[posture_hint] if posture_hint else _CONFIGURATIONS


def _template_subset(body: BodyModel) -> np.ndarray:
    """The same random subset of vertices for every hypothesis, so that their scores compare."""
    n = body.num_vertices
    return np.sort(np.random.default_rng(0).choice(n, min(n, _TEMPLATE_VERTICES), replace=False))


def _orientations(
    patient: np.ndarray, up: np.ndarray, config: SearchConfig, posture_hint: str | None
) -> list[np.ndarray]:
    """Body orientations (R_world_body) to try: the cranial axis along the patient's long axis (both
    ways) or along ``up``, each rolled about itself in ``config.headings`` steps.

    Rolling spans front and back and, with the lateral layouts, either side down; the long axis
    covers lying bodies whatever the support, ``up`` covers raised ones (a seated body's long
    axis is its diagonal, so its trunk is also tried upright and along the long axis). The long
    axis pointing down is left out where it lowers the head more than ``config.max_head_down_deg``
    below the horizontal: no posture family does, and on a one-sided profile of a standing person
    a head-down seated template can fit the outline better than any upright one (seen on real scans).
    """
    flat = patient - patient.mean(axis=0)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    lowest = -np.sin(np.radians(config.max_head_down_deg))
    axes = [a for a in (vt[0], -vt[0]) if a @ up >= lowest]
    lying_hint = posture_hint in LYING_POSTURES
    if not lying_hint and abs(vt[0] @ up) < 0.9:
        axes.append(up)  # an upright trunk when the long axis is not vertical already
    out = []
    for cranial in axes:
        cranial = cranial / np.linalg.norm(cranial)
        ref = np.cross(cranial, up if abs(cranial @ up) < 0.9 else np.array([1.0, 0.0, 0.0]))
        ref /= np.linalg.norm(ref)
        for k in range(config.headings):
            left = Rotation.from_rotvec(2 * np.pi * k / config.headings * cranial).apply(ref)
            R = np.column_stack([left, np.cross(cranial, left), cranial])
            out.append(R)
    return out


def _diverse(hyps: list[tuple[Hypothesis, int]], n: int) -> list[tuple[Hypothesis, int]]:
    """The best hypothesis of each distinct start (head end, facing, configuration), best first, ``n`` at most.

    The coarse scores of a back-to-front or head-to-foot start are often within noise of the
    right one; refining only the top few of one ranking can leave the right start out. So the
    refinement takes one of each kind: cranial direction (to 60°), anterior direction (to 90°).
    """
    out: list[tuple[Hypothesis, int, np.ndarray]] = []
    for h, ci in hyps:
        R = h.params.R_world_body()[0].double().numpy()
        # Same kind of start as one already taken: same cluster, head within 60°, same side up.
        if not any(c == ci and R[:, 2] @ G[:, 2] >= 0.5 and R[:, 1] @ G[:, 1] >= 0.0 for _, c, G in out):
            out.append((h, ci, R))
        if len(out) == n:
            break
    # Every candidate patient gets its best start refined, so that the choice between them
    # (_on_the_patient) compares refined fits.
    for ci in sorted({c for _, c in hyps} - {c for _, c, _ in out}):
        h = next(h for h, c in hyps if c == ci)
        out.append((h, ci, h.params.R_world_body()[0].double().numpy()))
    return [(h, ci) for h, ci, _ in out]


def _on_the_patient(refined: list[tuple[Hypothesis, int]], config: SearchConfig) -> tuple[Hypothesis, int]:
    """The best refined hypothesis on the first-ranked candidate (the largest, most central object),
    unless another candidate's fits clearly better (by ``config.candidate_margin``).

    Two person-sized objects are often two people (the patient and a bystander, or the person
    holding the sensor): both fit a body well, so the lower cost alone would as often fit the
    bystander; the capture is centred on the patient. Furniture taken first fits a body badly.
    """
    best = refined[0]
    first = next((hc for hc in refined if hc[1] == 0), None)
    if first is not None and first[0].cost(config) - best[0].cost(config) < config.candidate_margin:
        return first
    return best


def _turned_around(body: BodyModel, params: BodyParams) -> BodyParams:
    """The body turned 180° about its own cranial axis through its centre: front and back swapped."""
    R = params.R_world_body()[0].double().numpy()
    centre = body.posed(params).vertices.mean(axis=0)
    turn = Rotation.from_rotvec(np.pi * R[:, 2]).as_matrix()
    return _moved(params, turn, centre - turn @ centre)


def _anterior(params: BodyParams) -> np.ndarray:
    return -params.R_world_body()[0].double().numpy()[:, 1]


def _margin(best: Hypothesis, ranked: list[Hypothesis], config: SearchConfig) -> float:
    """Cost gap to the best refined rival that differs in posture or faces more than 90° away."""
    a = _anterior(best.params)
    rivals = [h for h in ranked[1:] if h.refined and (h.posture != best.posture or a @ _anterior(h.params) < 0)]
    if not rivals:
        return float("inf")
    return float(min(h.cost(config) for h in rivals) - best.cost(config))


__all__ = ["Hypothesis", "SearchConfig", "SearchResult", "find_patient", "search_posture"]
