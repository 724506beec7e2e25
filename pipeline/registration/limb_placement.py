"""Where the limbs are: a search over leg and arm directions for a placed body, before the fit.

A posture template holds its arms at its sides and its legs as the posture usually has them.
Real people fold their arms, hold them forward or put a hand on a hip; they kneel, cross their
legs or draw one knee up when they lie on their side. A depth scan does not say which point
belongs to which part: the segmentation labels every point by the nearest part of the start,
so arm points in front of the chest become torso points, the fit swells the torso onto them and
leaves the arms where the template put them (on the real development scans, over half of the
arm points were nearest to the fitted torso). A gradient fit from the template cannot reach
folded arms or a knee drawn up.

So each limb, the other limbs and the trunk held fixed, is tried along a grid of directions of
its two segments within its joints' range: upper arm and forearm (shoulder, elbow), thigh and
calf (hip, knee; the knee bends one way only, so a body turned back to front cannot bend its
legs like the scan's). The cost is the visibility-aware search cost of
:mod:`pipeline.registration.visibility` (visible vertices on points, points near the body, no
point behind the body) with what the rest of the body adds computed once, plus a cost for limb
vertices inside the rest of the body (a limb hidden there would escape every other term) and a
small one per degree turned (a limb no sensor sees stays where it was). That cost is peaked: an
arm 4 cm in front of the chest hides the chest's points. So the grid is ranked by its distances
alone with the limb turned rigidly (cheap), the best snapped onto the points by an articulated
ICP, the best of those posed by the body model (one batch) and improved by a pattern search.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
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
Pair = tuple[np.ndarray, np.ndarray]  # (upper segment, lower segment) unit directions
_SNAPPED = 12  # best grid candidates (by their distances) snapped onto the points
_SHORTLIST = 8  # best snapped candidates (by the rigid limb's cost) scored with the body model
_APART = np.cos(np.radians(20.0))  # shortlisted candidates differ by 20° in a segment
_KEEP = 2  # best shortlisted candidates refined by the pattern search
_ICP_ITERATIONS = 4
_INSIDE_TOLERANCE = 0.01  # m a limb vertex may sink into the rest of the body (soft tissue, blending)
_INSIDE_COST = 0.05  # m of cost per unit share of limb vertices inside the rest of the body (or the mattress)
_SUNK_TOLERANCE = 0.04  # m a limb vertex of a lying body may sink below the mattress' visible top
_ICP_REACH = (0.10, 0.04)  # m, longest correspondence of the articulated ICP, first and last iteration
_STEPS_DEG = (15.0, 7.5)
_PASSES = 2  # pattern-search moves per step size
_MAX_NEAR_POINTS = 1000  # points within the limb's reach that score a candidate
_LIMB_STRIDE = 3  # every third limb vertex scores a candidate (they are ~1 cm apart, the depth pixels 2.5 cm)
_MIN_GAIN = 0.0005  # m of cost a new layout must gain over the limb as it is
# m of cost per 180° that each segment turns away from where it was: a limb the sensor cannot
# see (behind the body) costs the same anywhere there, and should stay where the start put it.
_TURN_COST = 0.0015


def _arm_reachable(u: np.ndarray, f: np.ndarray) -> bool:
    """Whether a left arm can point its upper arm along ``u`` and its forearm along ``f`` (in B).

    Not through the chest or straight back, and the elbow within its range (flexion to 150°).
    Outside this range an arm can hide inside the trunk, where nothing contradicts it.
    """
    return bool(u[0] > -0.35 and u[1] < 0.75 and u @ f > np.cos(np.radians(150)))


def _knee_axis(u: np.ndarray) -> np.ndarray:
    """The left knee's hinge axis for a thigh along ``u`` (in B): B's left axis, square to the thigh."""
    k = np.array([1.0, 0.0, 0.0]) - u[0] * u
    return k / np.linalg.norm(k)


def _leg_reachable(u: np.ndarray, f: np.ndarray) -> bool:
    """Whether a left leg can point its thigh along ``u`` and its calf along ``f`` (in B).

    The hip flexes to 120°, extends to 30° and abducts freely but adducts little (a thigh through
    the other leg hides there); the knee is a hinge that bends the calf backward only, to 135°,
    with a little play about its other axes; and the calf does not point toward the head (a
    straight leg raised past the hamstrings' range, or a heel folded onto the buttock, where the
    calf hides behind the thigh and the mattress: seen on simulated lateral fits).
    """
    if not (u[0] > -0.35 and u[1] < 0.5 and u[2] < 0.5 and f[2] < 0.1):
        return False
    k = _knee_axis(u)
    backward = np.cross(k, u)  # where a bending knee takes the calf
    return bool(u @ f > np.cos(np.radians(135)) and f @ backward > -0.15 and abs(f @ k) < 0.35)


def _arm_grid() -> list[Pair]:
    """(upper arm, forearm) direction pairs in B for the left arm.

    Upper-arm directions spread over the sphere (a Fibonacci lattice), less those through the
    chest or straight back; each with a straight arm and with the forearm bent forward, across
    the body, up, down or outward, within the elbow's range (flexion to 150°).
    """
    n = 28
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    uppers = np.column_stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z])
    uppers = uppers[[_arm_reachable(u, u) for u in uppers]]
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
            if _arm_reachable(u, f) and u @ f < np.cos(0.2):
                pairs.append((u, f))
    return pairs


def _leg_grid() -> list[Pair]:
    """(thigh, calf) direction pairs in B for the left leg: the hip flexed from −20° to 120° and
    abducted from −15° to 45°, each with the knee straight or bent by 45°, 90° or 130°, as far as
    :func:`_leg_reachable` allows."""
    pairs: list[Pair] = []
    for flexion in (-20.0, 0.0, 30.0, 60.0, 90.0, 120.0):
        for abduction in (-15.0, 0.0, 20.0, 45.0):
            f_rad, a_rad = np.radians(flexion), np.radians(abduction)
            u = np.array([np.sin(a_rad) * np.cos(f_rad), -np.sin(f_rad), -np.cos(a_rad) * np.cos(f_rad)])
            u = u / np.linalg.norm(u)
            for knee in (0.0, 45.0, 90.0, 130.0):
                f = Rotation.from_rotvec(np.radians(knee) * _knee_axis(u)).apply(u)
                if _leg_reachable(u, f):
                    pairs.append((u, f))
    return pairs


@dataclass(frozen=True, eq=False)
class Limb:
    """One kind of limb the search places.

    Attributes:
        name: ``arm`` or ``leg``.
        joints: Its root, middle and end joints (without the side), e.g. shoulder, elbow, wrist.
        parts: Its parts, the upper segment's first (without the side).
        reach: m from the root joint: points beyond cannot be explained by the limb.
        reachable: Whether the left limb can point its segments along (upper, lower) (in B).
        grid: The left limb's (upper, lower) directions tried (in B); the right's mirror them.
        keep_seen: Share of the limb's visible vertices a new layout must keep visible. The cost's
            visible term is a mean over what the sensors see, so moving a poorly explained limb
            where no sensor sees it (behind the body, into the mattress' shadow) always gains: a
            leg hidden under the other one moved away on simulated lateral fits. Arms: 0 (an arm
            in front of the chest is often right to hide the chest's points).
    """

    name: str
    joints: tuple[str, str, str]
    parts: tuple[str, str, str]
    reach: float
    reachable: Callable[[np.ndarray, np.ndarray], bool]
    grid: tuple[Pair, ...]
    keep_seen: float = 0.0


LIMBS: Mapping[str, Limb] = {
    "leg": Limb(
        name="leg",
        joints=("hip", "knee", "ankle"),
        parts=("thigh", "calf", "foot"),
        reach=1.05,
        reachable=_leg_reachable,
        grid=tuple(_leg_grid()),
        keep_seen=0.8,
    ),
    "arm": Limb(
        name="arm",
        joints=("shoulder", "elbow", "wrist"),
        parts=("upper_arm", "forearm", "hand"),
        reach=0.95,
        reachable=_arm_reachable,
        grid=tuple(_arm_grid()),
    ),
}
_MIRROR = np.array([-1.0, 1.0, 1.0])


def _grid(limb: Limb, side: str) -> list[Pair]:
    """The limb's (upper, lower) directions in B for one side; the right's mirror the left's."""
    if side == "right":
        return [(u * _MIRROR, f * _MIRROR) for u, f in limb.grid]
    return list(limb.grid)


@dataclass(frozen=True, eq=False)
class _Evidence:
    """What a limb layout is scored against (see :func:`place_limbs`'s arguments)."""

    body_points: np.ndarray
    body_tree: cKDTree
    scene_points: np.ndarray
    scene_origins: np.ndarray
    free_space_weight: float
    support: Plane | None = None


class _LimbScorer:
    """The search cost of a body whose one limb moves, the rest of the body fixed.

    The same cost as :meth:`VisibilityTerms.cost` of the whole body, with what the rest of the
    body contributes computed once (only that the limb may hide some of the rest from a sensor is
    left out), plus the share of limb vertices inside the rest of the body.
    """

    def __init__(
        self,
        posed: PosedBody,
        normals: np.ndarray,
        limb: np.ndarray,
        root: np.ndarray,
        reach: float,
        evidence: _Evidence,
    ):
        body_points, body_tree = evidence.body_points, evidence.body_tree
        self.body_tree = body_tree
        self.free_space_weight = evidence.free_space_weight
        self.support = evidence.support
        rest = posed.vertices[~limb]
        rest_normals = normals[~limb]
        self.rest_tree, self.rest_normals = cKDTree(rest), rest_normals
        # Points farther than the limb's reach keep their distance to the rest of the body.
        d_rest, _ = cKDTree(rest).query(body_points, distance_upper_bound=TRUNCATE)
        d_rest = np.minimum(d_rest, TRUNCATE)
        near = np.flatnonzero(np.linalg.norm(body_points - root, axis=1) < reach)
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
            # Only points near the limb's reach in the image, not yet behind the rest, can change.
            view = seen.view
            spix, _ = view.project(root[None])
            radius = view.focal * reach / max(float(np.linalg.norm(root - view.origin)), 0.3)
            near_limb = (seen.pixels[:, 0] >= 0) & (np.linalg.norm(seen.pixels - spix, axis=1) < radius)
            open_ = ~seen.behind & near_limb
            self.views.append((view, seen.buffer, seen.pixels[open_], seen.depths[open_], seen.covered[open_]))
        d, _ = body_tree.query(rest[rest_visible], distance_upper_bound=TRUNCATE)
        self.visible_sum, self.n_visible = float(np.minimum(d, TRUNCATE).sum()), int(rest_visible.sum())

    def cost(self, limb: np.ndarray, normals: np.ndarray, free_space: bool = True) -> float:
        """The whole body's search cost (m) with the limb's (A,3) vertices at ``limb`` (normals ``normals``)."""
        return self.terms(limb, normals, free_space)[0]

    def terms(self, limb: np.ndarray, normals: np.ndarray, free_space: bool = True) -> tuple[float, int]:
        """:meth:`cost`, and how many of the limb's vertices a sensor sees."""
        visible = np.zeros(len(limb), dtype=bool)
        inside, behind = self.inside, self.behind
        for view, rest_buf, ppix, pdepth, covered in self.views:
            lpix, ldepth = view.project(limb)
            limb_buf = view.depth_buffer(lpix, ldepth)
            front = np.minimum(limb_buf, rest_buf)
            facing = np.einsum("ij,ij->i", normals, view.origin - limb) > 0
            visible |= facing & (lpix[:, 0] >= 0) & (ldepth <= DepthView.lookup(front, lpix) + VISIBLE_SLACK)
            surface = DepthView.lookup(limb_buf, ppix)
            on_limb = np.isfinite(surface)
            inside += int(np.sum(on_limb & ~covered))
            behind += int(np.sum(on_limb & (pdepth > surface + FREE_SPACE_MARGIN)))
        visible_sum, n_visible = self.visible_sum, self.n_visible
        if visible.any():
            d, _ = self.body_tree.query(limb[visible], distance_upper_bound=TRUNCATE)
            visible_sum += float(np.minimum(d, TRUNCATE).sum())
            n_visible += int(visible.sum())
        d_limb, _ = cKDTree(limb).query(self.points, distance_upper_bound=TRUNCATE)
        points_sum = self.points_far_sum + self.near_scale * float(np.minimum(self.d_rest, d_limb).sum())
        free = behind / inside if inside and free_space else 0.0
        # A limb inside the rest of the body hides from every term above: its share of vertices inside costs.
        _, q = self.rest_tree.query(limb)
        depth = np.einsum("ij,ij->i", limb - self.rest_tree.data[q], self.rest_normals[q])
        hidden = depth < -_INSIDE_TOLERANCE
        if self.support is not None:  # or inside the mattress, which hides it from every sensor too
            hidden |= self.support.height(limb) < -_SUNK_TOLERANCE
        inside_share = float(np.mean(hidden))
        cost = (
            visible_sum / max(n_visible, 1)
            + points_sum / self.n_points
            + self.free_space_weight * free
            + _INSIDE_COST * inside_share
        )
        return cost, int(visible.sum())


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


class _RigidLimb:
    """A limb's posed vertices turned rigidly to new segment directions: the upper segment about
    the root joint, the lower segment (and the hand or foot) about the middle joint.

    Much cheaper than evaluating the body model, and the same up to the blending at the joints,
    so the search scores hundreds of candidates with it and poses the body model once at the end.
    """

    def __init__(self, posed: PosedBody, normals: np.ndarray, mask: np.ndarray, limb: Limb, side: str):
        self.index = np.flatnonzero(mask)[::_LIMB_STRIDE]
        self.vertices, self.normals = posed.vertices[self.index], normals[self.index]
        self.upper = posed.part_labels[self.index] == PART_INDEX[f"{side}_{limb.parts[0]}"]
        root, middle, end = (posed.joints[JOINT_INDEX[f"{side}_{n}"]] for n in limb.joints)
        self.root, self.middle = root, middle
        self.u0 = normalize(middle - root)
        self.f0 = normalize(end - middle)

    def moved(self, u: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A,3) vertices and (A,3) normals of the limb with its upper segment along ``u`` and lower
        segment along ``f`` (unit directions in W)."""
        Ru = rotation_between(self.u0, u)
        v = self.root + Ru.apply(self.vertices - self.root)
        n = Ru.apply(self.normals)
        middle = self.root + Ru.apply(self.middle - self.root)
        Rf = rotation_between(Ru.apply(self.f0), f)
        lower = ~self.upper
        v[lower] = middle + Rf.apply(v[lower] - middle)
        n[lower] = Rf.apply(n[lower])
        return v, n

    def snapped(
        self, u: np.ndarray, f: np.ndarray, scorer: _LimbScorer, iterations: int = _ICP_ITERATIONS
    ) -> tuple[np.ndarray, np.ndarray]:
        """(u, f) moved onto the points by an articulated ICP: the upper segment turned about the root
        joint, then the lower about the middle joint, each by the rotation (Kabsch about the joint)
        that best maps its vertices facing a sensor onto their nearest points, and the points nearer
        to the limb than to the rest of the body onto their nearest limb vertex.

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
                d_limb, j_limb = cKDTree(v).query(scorer.points, distance_upper_bound=reach)
                claimed = np.isfinite(d_limb) & (d_limb < scorer.d_rest)
                claimed[claimed] = segment[j_limb[claimed]]
                src = np.vstack([v[src_idx[ok]], v[j_limb[claimed]]])
                dst = np.vstack([scorer.body_tree.data[j[ok]], scorer.points[claimed]])
                if len(src) < 10:
                    continue
                pivot = (
                    self.root
                    if segment is self.upper
                    else self.root + rotation_between(self.u0, u).apply(self.middle - self.root)
                )
                H = (src - pivot).T @ (dst - pivot)
                U, _, Vt = np.linalg.svd(H)
                D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
                turn = Vt.T @ D @ U.T
                if segment is self.upper:
                    u, f = normalize(turn @ u), normalize(turn @ f)  # the lower segment turns with the upper
                else:
                    f = normalize(turn @ f)
        return u, f


class _LimbSearch:
    """The search for one limb of a placed body, the rest of the body held fixed."""

    def __init__(
        self,
        body: BodyModel,
        params: BodyParams,
        rest_joints: np.ndarray,
        limb: Limb,
        side: str,
        evidence: _Evidence,
    ):
        self.body, self.params, self.rest_joints, self.limb, self.side = body, params, rest_joints, limb, side
        self.R = params.R_world_body()[0].double().numpy()
        self.mirror = np.array([1.0, 1.0, 1.0]) if side == "left" else _MIRROR
        posed = body.posed(params)
        mask = np.isin(posed.part_labels, [PART_INDEX[f"{side}_{p}"] for p in limb.parts])
        normals = np.asarray(trimesh.Trimesh(posed.vertices, body.faces, process=False).vertex_normals)
        self.rigid = _RigidLimb(posed, normals, mask, limb, side)
        self.scorer = _LimbScorer(posed, normals, mask, self.rigid.root, limb.reach, evidence)
        self.limb_index = np.flatnonzero(mask)
        local = np.full(len(mask), -1)
        local[self.limb_index] = np.arange(len(self.limb_index))
        self.limb_faces = local[body.faces[np.all(mask[body.faces], axis=1)]]
        self.scoring = np.searchsorted(self.limb_index, self.rigid.index)  # the scoring vertices among the limb's
        self.min_seen = 0.0  # visible limb vertices a layout must keep (set by run from the limb as it is)

    def reachable(self, u: np.ndarray, f: np.ndarray) -> bool:
        return self.limb.reachable(self.mirror * (self.R.T @ u), self.mirror * (self.R.T @ f))

    def turn_cost(self, u: np.ndarray, f: np.ndarray) -> float:
        turn = np.arccos(np.clip(u @ self.rigid.u0, -1, 1)) + np.arccos(np.clip(f @ self.rigid.f0, -1, 1))
        return _TURN_COST * float(turn) / np.pi

    def rigid_cost(self, u: np.ndarray, f: np.ndarray) -> float:
        return self.scorer.cost(*self.rigid.moved(u, f)) + self.turn_cost(u, f)

    def body_costs(self, pairs: Sequence[Pair]) -> np.ndarray:
        """The cost of each (upper, lower) pair (W) with the limb posed by the body model (one batch)."""
        with torch.no_grad():
            batch = self.posed_with(pairs)
            verts = self.body(batch).vertices.double().numpy()[:, self.limb_index]
        normals = _vertex_normals(verts, self.limb_faces)
        k = self.scoring
        costs = np.full(len(pairs), np.inf)
        for i, (v, n, (u, f)) in enumerate(zip(verts, normals, pairs)):
            if self.reachable(u, f):
                cost, seen = self.scorer.terms(v[k], n[k])
                if seen >= self.min_seen:
                    costs[i] = cost + self.turn_cost(u, f)
        return costs

    def posed_with(self, pairs: Sequence[Pair]) -> BodyParams:
        """A batch of the body, one per (upper, lower) pair (W) of this limb."""
        batch = self.params.map(lambda t: t.detach().repeat(len(pairs), *([1] * (t.dim() - 1))))
        joints = (f"{self.side}_{self.limb.joints[0]}", f"{self.side}_{self.limb.joints[1]}")
        for b, (u, f) in enumerate(pairs):
            pose = limb_pose(self.rest_joints, {joints[0]: self.R.T @ u, joints[1]: self.R.T @ f})
            for j in joints:
                batch.pose[b, POSE_INDEX[j]] = torch.as_tensor(pose[POSE_INDEX[j]], dtype=batch.pose.dtype)
        return batch

    def shortlist(self) -> list[Pair]:
        """Distinct promising pairs (W): the grid ranked by its distances alone (free space is what
        makes the cost peaked), the best snapped onto the points, then ranked by the whole cost."""
        grid: list[Pair] = [(self.R @ u, self.R @ f) for u, f in _grid(self.limb, self.side)]  # B -> W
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
        """The body with this limb placed and the cost it gains, or (None, 0) when the limb stays."""
        baseline, seen = self.scorer.terms(self.rigid.vertices, self.rigid.normals)
        self.min_seen = self.limb.keep_seen * seen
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


@dataclass(frozen=True, eq=False)
class LimbPlacement:
    """The outcome.

    Attributes:
        params: The body with its limbs placed (the input's other parameters unchanged).
        gain: Per limb (``left_leg``, ``right_arm``, ...), the cost (m) the move gained (0 when kept).
    """

    params: BodyParams
    gain: Mapping[str, float]

    @property
    def moved(self) -> Mapping[str, bool]:
        """Per limb, whether it was moved."""
        return {name: gain > 0 for name, gain in self.gain.items()}


def place_limbs(
    body: BodyModel,
    params: BodyParams,
    body_points: np.ndarray,
    scene_points: np.ndarray,
    scene_origins: np.ndarray,
    free_space_weight: float,
    body_tree: cKDTree | None = None,
    support: Plane | None = None,
    limbs: Sequence[str] = ("leg", "arm"),
) -> LimbPlacement:
    """The limbs of ``params`` moved to the directions that best explain the cloud (see the module docstring).

    Args:
        body: The body model.
        params: A body placed on the patient (batch size 1); its trunk is kept.
        body_points: (M,3) the patient's points in W.
        scene_points: (N,3) the points that constrain free space, with (N,3) ``scene_origins``.
        free_space_weight: Weight of the free-space share in the cost (m per unit share), as in the search.
        body_tree: A KD-tree of ``body_points``, when the caller has one.
        support: The plane a lying body rests on: a limb sunk below it (hidden in the mattress,
            so no other term sees it) costs like one inside the trunk. None for other postures.
        limbs: Which kinds of limb to place, in order (keys of :data:`LIMBS`); each one's left,
            then its right. The legs go first: they hold more of the points.
    """
    unknown = [name for name in limbs if name not in LIMBS]
    if unknown:
        raise ValueError(f"unknown limb {unknown[0]!r}; choose from {', '.join(LIMBS)}")
    evidence = _Evidence(
        body_points, body_tree or cKDTree(body_points), scene_points, scene_origins, free_space_weight, support
    )
    current = params.detach()
    rest_joints = body.posed(body.default_params()).joints  # limb_pose's reference
    gain: dict[str, float] = {}
    for name in limbs:
        for side in SIDES:
            placed, gain[f"{side}_{name}"] = _LimbSearch(body, current, rest_joints, LIMBS[name], side, evidence).run()
            if placed is not None:
                current = placed
    return LimbPlacement(current, gain)


__all__ = ["LIMBS", "SIDES", "Limb", "LimbPlacement", "place_limbs"]
