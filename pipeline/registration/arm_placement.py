"""Where the arms are: a search over arm directions for a placed body, before the fit.

A posture template holds its arms at its sides. Real people fold them, hold them forward or
put a hand on a hip, and a depth scan does not say which point belongs to which part: the
segmentation labels every point by the nearest part of the start, so arm points in front of
the chest become torso points, the fit swells the torso onto them and leaves the arms where
the template put them (on the real development scans, over half of the arm points were
nearest to the fitted torso). A gradient fit from the template cannot reach folded arms.

So each arm, the other arm and the rest of the body held fixed, is tried along a grid of
upper-arm and forearm directions within the shoulder's and the elbow's range. The cost is the
visibility-aware search cost of :mod:`pipeline.registration.visibility` (visible vertices on
points, points near the body, no point behind the body) with what the rest of the body adds
computed once, plus a cost for arm vertices inside the trunk (an arm hidden there would escape
every other term) and a small one per degree turned (an arm no sensor sees stays where it was).
That cost is peaked: an arm 4 cm in front of the chest hides the chest's points. So the grid is
ranked by its distances alone with the arm turned rigidly (cheap), the best snapped onto the
points by an articulated ICP, the best of those posed by the body model (one batch) and
improved by a pattern search.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.body import PART_INDEX, POSE_INDEX, BodyModel, BodyParams, PosedBody
from pipeline.body.ik import limb_pose, rotation_between
from pipeline.body.parts import JOINT_INDEX
from pipeline.geometry import normalize
from pipeline.registration.scene_analysis import Plane
from pipeline.registration.visibility import FREE_SPACE_MARGIN, TRUNCATE, VISIBLE_SLACK, DepthView, surface_views

SIDES: tuple[str, ...] = ("left", "right")
Pair = tuple[np.ndarray, np.ndarray]  # (upper arm, forearm) unit directions
_ARM_PARTS = ("upper_arm", "forearm", "hand")
_REACH = 0.95  # m from the shoulder: points beyond cannot be explained by the arm
_SNAPPED = 12  # best grid candidates (by their distances) snapped onto the points
_SHORTLIST = 8  # best snapped candidates (by the rigid arm's cost) scored with the body model
_APART = np.cos(np.radians(20.0))  # shortlisted candidates differ by 20° in a segment
_KEEP = 2  # best shortlisted candidates refined by the pattern search
_ICP_ITERATIONS = 4
_INSIDE_TOLERANCE = 0.01  # m an arm vertex may sink into the rest of the body (soft tissue, blending)
_INSIDE_COST = 0.05  # m of cost per unit share of arm vertices inside the rest of the body (or the mattress)
_SUNK_TOLERANCE = 0.04  # m an arm vertex of a lying body may sink below the mattress' visible top
_ICP_REACH = (0.10, 0.04)  # m, longest correspondence of the articulated ICP, first and last iteration
_STEPS_DEG = (15.0, 7.5)
_PASSES = 2  # pattern-search moves per step size
_MAX_NEAR_POINTS = 1000  # points within the arm's reach that score a candidate
_ARM_STRIDE = 3  # every third arm vertex scores a candidate (they are ~1 cm apart, the depth pixels 2.5 cm)
_MIN_GAIN = 0.0005  # m of cost a new layout must gain over the arm as it is
# m of cost per 180° that each segment turns away from where it was: an arm the sensor cannot
# see (behind the body) costs the same anywhere there, and should stay where the start put it.
_TURN_COST = 0.0015


@dataclass(frozen=True, eq=False)
class ArmPlacement:
    """The outcome.

    Attributes:
        params: The body with its arms placed (the input's other parameters unchanged).
        gain: Per side, the cost (m) the move gained (0 when kept).
    """

    params: BodyParams
    gain: Mapping[str, float]

    @property
    def moved(self) -> Mapping[str, bool]:
        """Per side, whether that arm was moved."""
        return {side: gain > 0 for side, gain in self.gain.items()}


def _reachable(u: np.ndarray, f: np.ndarray) -> bool:
    """Whether a left arm can point its upper arm along ``u`` and its forearm along ``f`` (in B).

    Not through the chest or straight back, and the elbow within its range (flexion to 150°).
    Outside this range an arm can hide inside the trunk, where nothing contradicts it.
    """
    return bool(u[0] > -0.35 and u[1] < 0.75 and u @ f > np.cos(np.radians(150)))


def _grid(side: str) -> list[Pair]:
    """(upper arm, forearm) direction pairs in B for one arm; the right arm's mirror the left's.

    Upper-arm directions spread over the sphere (a Fibonacci lattice), less those through the
    chest or straight back; each with a straight arm and with the forearm bent forward, across
    the body, up, down or outward, within the elbow's range (flexion to 150°).
    """
    n = 28
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    uppers = np.column_stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z])
    uppers = uppers[[_reachable(u, u) for u in uppers]]
    forearm_options = [
        (0.0, -1.0, 0.0),  # forward
        (-0.7, -0.7, 0.0),  # across the body
        (-0.6, -0.3, 0.75),  # across the chest, up
        (0.0, 0.0, 1.0),  # up
        (0.0, 0.0, -1.0),  # down
        (0.7, -0.7, 0.0),  # outward
    ]
    pairs: list[Pair] = []
    for u in uppers:
        pairs.append((u, u))
        for f in normalize(np.array(forearm_options)):
            if _reachable(u, f) and u @ f < np.cos(0.2):
                pairs.append((u, f))
    if side == "right":
        mirror = np.array([-1.0, 1.0, 1.0])
        pairs = [(u * mirror, f * mirror) for u, f in pairs]
    return pairs


@dataclass(frozen=True, eq=False)
class _Evidence:
    """What an arm layout is scored against (see :func:`place_arms`'s arguments)."""

    body_points: np.ndarray
    body_tree: cKDTree
    scene_points: np.ndarray
    scene_origins: np.ndarray
    free_space_weight: float
    support: Plane | None = None


class _ArmScorer:
    """The search cost of a body whose one arm moves, the rest of the body fixed.

    The same cost as :meth:`VisibilityTerms.cost` of the whole body, with what the rest of the
    body contributes computed once (only that the arm may hide some of the rest from a sensor is
    left out), plus the share of arm vertices inside the rest of the body.
    """

    def __init__(
        self,
        posed: PosedBody,
        normals: np.ndarray,
        arm: np.ndarray,
        shoulder: np.ndarray,
        evidence: _Evidence,
    ):
        body_points, body_tree = evidence.body_points, evidence.body_tree
        self.body_tree = body_tree
        self.free_space_weight = evidence.free_space_weight
        self.support = evidence.support
        rest = posed.vertices[~arm]
        rest_normals = normals[~arm]
        self.rest_tree, self.rest_normals = cKDTree(rest), rest_normals
        # Points farther than the arm's reach keep their distance to the rest of the body.
        d_rest, _ = cKDTree(rest).query(body_points, distance_upper_bound=TRUNCATE)
        d_rest = np.minimum(d_rest, TRUNCATE)
        near = np.flatnonzero(np.linalg.norm(body_points - shoulder, axis=1) < _REACH)
        self.points_far_sum = float(d_rest.sum() - d_rest[near].sum())
        # The points within reach, subsampled: their distances are summed and scaled back.
        n_near = len(near)
        near = near[:: max(1, int(np.ceil(n_near / _MAX_NEAR_POINTS)))]
        self.near_scale = n_near / max(len(near), 1)
        self.points, self.d_rest = body_points[near], d_rest[near]
        self.n_points = len(body_points)
        self.views = []
        rest_visible = np.zeros(len(rest), dtype=bool)
        self.inside = self.behind = 0
        centre = posed.vertices.mean(axis=0)
        for seen in surface_views(rest, rest_normals, evidence.scene_points, evidence.scene_origins, centre):
            rest_visible |= seen.visible
            self.inside += int(seen.covered.sum())
            self.behind += int(seen.behind.sum())
            # Only points near the arm's reach in the image, not yet behind the rest, can change.
            view = seen.view
            spix, _ = view.project(shoulder[None])
            radius = view.focal * _REACH / max(float(np.linalg.norm(shoulder - view.origin)), 0.3)
            near_arm = (seen.pixels[:, 0] >= 0) & (np.linalg.norm(seen.pixels - spix, axis=1) < radius)
            open_ = ~seen.behind & near_arm
            self.views.append((view, seen.buffer, seen.pixels[open_], seen.depths[open_], seen.covered[open_]))
        d, _ = body_tree.query(rest[rest_visible], distance_upper_bound=TRUNCATE)
        self.visible_sum, self.n_visible = float(np.minimum(d, TRUNCATE).sum()), int(rest_visible.sum())

    def cost(self, arm: np.ndarray, normals: np.ndarray, free_space: bool = True) -> float:
        """The whole body's search cost (m) with the arm's (A,3) vertices at ``arm`` (normals ``normals``)."""
        visible = np.zeros(len(arm), dtype=bool)
        inside, behind = self.inside, self.behind
        for view, rest_buf, ppix, pdepth, covered in self.views:
            apix, adepth = view.project(arm)
            arm_buf = view.depth_buffer(apix, adepth)
            front = np.minimum(arm_buf, rest_buf)
            facing = np.einsum("ij,ij->i", normals, view.origin - arm) > 0
            visible |= facing & (apix[:, 0] >= 0) & (adepth <= DepthView.lookup(front, apix) + VISIBLE_SLACK)
            surface = DepthView.lookup(arm_buf, ppix)
            on_arm = np.isfinite(surface)
            inside += int(np.sum(on_arm & ~covered))
            behind += int(np.sum(on_arm & (pdepth > surface + FREE_SPACE_MARGIN)))
        visible_sum, n_visible = self.visible_sum, self.n_visible
        if visible.any():
            d, _ = self.body_tree.query(arm[visible], distance_upper_bound=TRUNCATE)
            visible_sum += float(np.minimum(d, TRUNCATE).sum())
            n_visible += int(visible.sum())
        d_arm, _ = cKDTree(arm).query(self.points, distance_upper_bound=TRUNCATE)
        points_sum = self.points_far_sum + self.near_scale * float(np.minimum(self.d_rest, d_arm).sum())
        free = behind / inside if inside and free_space else 0.0
        # An arm inside the trunk hides from every term above: its share of vertices inside costs.
        _, q = self.rest_tree.query(arm)
        depth = np.einsum("ij,ij->i", arm - self.rest_tree.data[q], self.rest_normals[q])
        hidden = depth < -_INSIDE_TOLERANCE
        if self.support is not None:  # or inside the mattress, which hides it from every sensor too
            hidden |= self.support.height(arm) < -_SUNK_TOLERANCE
        inside_share = float(np.mean(hidden))
        return (
            visible_sum / max(n_visible, 1)
            + points_sum / self.n_points
            + self.free_space_weight * free
            + _INSIDE_COST * inside_share
        )


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(B,V,3) area-weighted vertex normals (unnormalised: only their sign toward a sensor is used) of (B,V,3)."""
    tri = vertices[:, faces]  # (B,F,3,3)
    fn = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    batch, n = vertices.shape[:2]
    out = np.zeros((batch * n, 3))
    offset = n * np.arange(batch)[:, None]  # each batch element's vertices, one after the other
    for j in range(3):
        np.add.at(out, (faces[:, j][None] + offset).ravel(), fn.reshape(-1, 3))
    return out.reshape(batch, n, 3)


class _RigidArm:
    """An arm's posed vertices turned rigidly to new segment directions: the upper arm about the
    shoulder, the forearm and hand about the elbow.

    Much cheaper than evaluating the body model, and the same up to the blending at the joints,
    so the search scores hundreds of candidates with it and poses the body model once at the end.
    """

    def __init__(self, posed: PosedBody, normals: np.ndarray, arm: np.ndarray, side: str):
        self.index = np.flatnonzero(arm)[::_ARM_STRIDE]
        self.vertices, self.normals = posed.vertices[self.index], normals[self.index]
        self.upper = posed.part_labels[self.index] == PART_INDEX[f"{side}_upper_arm"]
        joint = {n: posed.joints[JOINT_INDEX[f"{side}_{n}"]] for n in ("shoulder", "elbow", "wrist")}
        self.shoulder, self.elbow, wrist = joint["shoulder"], joint["elbow"], joint["wrist"]
        self.u0 = normalize(self.elbow - self.shoulder)
        self.f0 = normalize(wrist - self.elbow)

    def moved(self, u: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A,3) vertices and (A,3) normals of the arm with its upper arm along ``u`` and forearm along
        ``f`` (unit directions in W)."""
        Ru = rotation_between(self.u0, u)
        v = self.shoulder + Ru.apply(self.vertices - self.shoulder)
        n = Ru.apply(self.normals)
        elbow = self.shoulder + Ru.apply(self.elbow - self.shoulder)
        Rf = rotation_between(Ru.apply(self.f0), f)
        lower = ~self.upper
        v[lower] = elbow + Rf.apply(v[lower] - elbow)
        n[lower] = Rf.apply(n[lower])
        return v, n

    def snapped(
        self, u: np.ndarray, f: np.ndarray, scorer: _ArmScorer, iterations: int = _ICP_ITERATIONS
    ) -> tuple[np.ndarray, np.ndarray]:
        """(u, f) moved onto the points by an articulated ICP: the upper arm turned about the shoulder,
        then the forearm about the elbow, each by the rotation (Kabsch about the joint) that best
        maps its vertices facing a sensor onto their nearest points, and the points nearer to the
        arm than to the rest of the body onto their nearest arm vertex.

        The search cost is peaked (an arm a few centimetres in front of the chest hides the chest's
        points), so grid directions are snapped onto the data before they are compared.
        Hand-written: an articulated ICP of two segments is a few lines of Kabsch.
        """
        for it in range(iterations):
            reach = _ICP_REACH[0] + (_ICP_REACH[1] - _ICP_REACH[0]) * it / max(iterations - 1, 1)
            for segment in (self.upper, ~self.upper):
                v, n = self.moved(u, f)
                facing = np.zeros(len(v), dtype=bool)
                for view, *_ in scorer.views:
                    facing |= np.einsum("ij,ij->i", n, view.origin - v) > 0
                src_idx = np.flatnonzero(segment & facing)
                d, j = scorer.body_tree.query(v[src_idx], distance_upper_bound=reach)
                ok = np.isfinite(d)
                d_arm, j_arm = cKDTree(v).query(scorer.points, distance_upper_bound=reach)
                claimed = np.isfinite(d_arm) & (d_arm < scorer.d_rest)
                claimed[claimed] = segment[j_arm[claimed]]
                src = np.vstack([v[src_idx[ok]], v[j_arm[claimed]]])
                dst = np.vstack([scorer.body_tree.data[j[ok]], scorer.points[claimed]])
                if len(src) < 10:
                    continue
                pivot = (
                    self.shoulder
                    if segment is self.upper
                    else self.shoulder + rotation_between(self.u0, u).apply(self.elbow - self.shoulder)
                )
                H = (src - pivot).T @ (dst - pivot)
                U, _, Vt = np.linalg.svd(H)
                D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
                turn = Vt.T @ D @ U.T
                if segment is self.upper:
                    u, f = normalize(turn @ u), normalize(turn @ f)  # the forearm turns with the upper arm
                else:
                    f = normalize(turn @ f)
        return u, f


class _ArmSearch:
    """The search for one arm of a placed body, the rest of the body held fixed."""

    def __init__(
        self,
        body: BodyModel,
        params: BodyParams,
        rest_joints: np.ndarray,
        side: str,
        evidence: _Evidence,
    ):
        self.body, self.params, self.rest_joints, self.side = body, params, rest_joints, side
        self.R = params.R_world_body()[0].double().numpy()
        self.mirror = np.array([1.0, 1.0, 1.0]) if side == "left" else np.array([-1.0, 1.0, 1.0])
        posed = body.posed(params)
        arm = np.isin(posed.part_labels, [PART_INDEX[f"{side}_{p}"] for p in _ARM_PARTS])
        normals = np.asarray(trimesh.Trimesh(posed.vertices, body.faces, process=False).vertex_normals)
        self.rigid = _RigidArm(posed, normals, arm, side)
        self.scorer = _ArmScorer(posed, normals, arm, self.rigid.shoulder, evidence)
        self.arm_index = np.flatnonzero(arm)
        local = np.full(len(arm), -1)
        local[self.arm_index] = np.arange(len(self.arm_index))
        self.arm_faces = local[body.faces[np.all(arm[body.faces], axis=1)]]
        self.scoring = np.searchsorted(self.arm_index, self.rigid.index)  # the scoring vertices among the arm's

    def reachable(self, u: np.ndarray, f: np.ndarray) -> bool:
        return _reachable(self.mirror * (self.R.T @ u), self.mirror * (self.R.T @ f))

    def turn_cost(self, u: np.ndarray, f: np.ndarray) -> float:
        turn = np.arccos(np.clip(u @ self.rigid.u0, -1, 1)) + np.arccos(np.clip(f @ self.rigid.f0, -1, 1))
        return _TURN_COST * float(turn) / np.pi

    def rigid_cost(self, u: np.ndarray, f: np.ndarray) -> float:
        return self.scorer.cost(*self.rigid.moved(u, f)) + self.turn_cost(u, f)

    def body_costs(self, pairs: Sequence[Pair]) -> np.ndarray:
        """The cost of each (upper arm, forearm) pair (W) with the arm posed by the body model (one batch)."""
        with torch.no_grad():
            batch = self.posed_with(pairs)
            verts = self.body(batch).vertices.double().numpy()[:, self.arm_index]
        normals = _vertex_normals(verts, self.arm_faces)
        k = self.scoring
        return np.array(
            [
                self.scorer.cost(v[k], n[k]) + self.turn_cost(u, f) if self.reachable(u, f) else np.inf
                for v, n, (u, f) in zip(verts, normals, pairs)
            ]
        )

    def posed_with(self, pairs: Sequence[Pair]) -> BodyParams:
        """A batch of the body, one per (upper arm, forearm) pair (W) of this arm."""
        batch = self.params.map(lambda t: t.detach().repeat(len(pairs), *([1] * (t.dim() - 1))))
        joints = (f"{self.side}_shoulder", f"{self.side}_elbow")
        for b, (u, f) in enumerate(pairs):
            pose = limb_pose(self.rest_joints, {joints[0]: self.R.T @ u, joints[1]: self.R.T @ f})
            for j in joints:
                batch.pose[b, POSE_INDEX[j]] = torch.as_tensor(pose[POSE_INDEX[j]], dtype=batch.pose.dtype)
        return batch

    def shortlist(self) -> list[Pair]:
        """Distinct promising pairs (W): the grid ranked by its distances alone (free space is what
        makes the cost peaked), the best snapped onto the points, then ranked by the whole cost."""
        grid: list[Pair] = [(self.R @ u, self.R @ f) for u, f in _grid(self.side)]  # B -> W
        order = np.argsort([self.scorer.cost(*self.rigid.moved(u, f), free_space=False) for u, f in grid])
        snapped = [self.rigid.snapped(grid[i][0], grid[i][1], self.scorer) for i in order[:_SNAPPED]]
        snapped = [(u, f) for u, f in snapped if self.reachable(u, f)]
        out: list[Pair] = []
        for i in np.argsort([self.rigid_cost(u, f) for u, f in snapped]):
            u, f = snapped[i]
            if all(u @ a < _APART or f @ b < _APART for a, b in out):
                out.append((u, f))
            if len(out) == _SHORTLIST:
                break
        return out

    def pattern_search(self, pair: Pair, cost: float) -> tuple[Pair, float]:
        """``pair`` improved by turning each segment about W's axes, coarse steps then fine."""
        u, f = pair
        for step in _STEPS_DEG:
            turns = [Rotation.from_rotvec(np.radians(sign * step) * axis) for axis in np.eye(3) for sign in (1.0, -1.0)]
            for _ in range(_PASSES):
                around = [(t.apply(u), f) for t in turns] + [(u, t.apply(f)) for t in turns]
                costs = self.body_costs(around)
                k = int(np.argmin(costs))
                if costs[k] >= cost:
                    break
                cost, (u, f) = float(costs[k]), around[k]
        return (u, f), cost

    def run(self) -> tuple[BodyParams | None, float]:
        """The body with this arm placed and the cost it gains, or (None, 0) when the arm stays."""
        baseline = self.scorer.cost(self.rigid.vertices, self.rigid.normals)
        shortlist = self.shortlist()
        if not shortlist:
            return None, 0.0
        costs = self.body_costs(shortlist)
        best_pair, best_cost = shortlist[0], np.inf
        for i in np.argsort(costs)[:_KEEP]:
            pair, cost = self.pattern_search(shortlist[i], float(costs[i]))
            if cost < best_cost:
                best_pair, best_cost = pair, cost
        if best_cost < baseline - _MIN_GAIN:
            return self.posed_with([best_pair]), float(baseline - best_cost)
        return None, 0.0


def place_arms(
    body: BodyModel,
    params: BodyParams,
    body_points: np.ndarray,
    scene_points: np.ndarray,
    scene_origins: np.ndarray,
    free_space_weight: float,
    body_tree: cKDTree | None = None,
    support: Plane | None = None,
) -> ArmPlacement:
    """The arms of ``params`` moved to the directions that best explain the cloud (see the module docstring).

    Args:
        body: The body model.
        params: A body placed on the patient (batch size 1); its torso and legs are kept.
        body_points: (M,3) the patient's points in W.
        scene_points: (N,3) the points that constrain free space, with (N,3) ``scene_origins``.
        free_space_weight: Weight of the free-space share in the cost (m per unit share), as in the search.
        body_tree: A KD-tree of ``body_points``, when the caller has one.
        support: The plane a lying body rests on: an arm sunk below it (hidden in the mattress,
            so no other term sees it) costs like one inside the trunk. None for other postures.
    """
    evidence = _Evidence(
        body_points, body_tree or cKDTree(body_points), scene_points, scene_origins, free_space_weight, support
    )
    current = params.detach()
    rest_joints = body.posed(body.default_params()).joints  # limb_pose's reference
    gain: dict[str, float] = {}
    for side in SIDES:
        placed, gain[side] = _ArmSearch(body, current, rest_joints, side, evidence).run()
        if placed is not None:
            current = placed
    return ArmPlacement(current, gain)


__all__ = ["ArmPlacement", "SIDES", "place_arms"]
