"""The body-model optimiser shared by the prior fit and the point-cloud fit.

Minimises, over a staged schedule of free parameters (global → torso → all),

    L = Σ_terms λ_t · mean_i ω_i Huber(dist(p_i, v_{k(i)}))          surface terms
        + λ_pose ‖θ − θ0‖² + λ_prior PosePrior(θ) + λ_shape S(β)      regularisers
        + λ_joints Σ_j ‖J_j − J*_j‖²                                  joint targets

where v_{k(i)} is the nearest model vertex to target point p_i *of the same
body part* (or of any part for an unlabelled term), recomputed every few
iterations. Because the mesh (~2 cm vertex spacing on the torso) is sparser
than the cloud, dist is measured mostly to the vertex's tangent plane:
dist² = (nᵀr)² + α‖r − (nᵀr)n‖², r = p − v.

Every summand is a :class:`TermSpec` the caller lists; :func:`fit` binds each to the body
model (:class:`LossTerm`) and runs one loop over them, so a new term needs no change here.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import roma
import torch
import trimesh
from scipy.spatial import cKDTree

from pipeline.body import PART_INDEX, PART_NAMES, POSE_JOINTS, BodyModel, BodyOutput, BodyParams

AXIAL_JOINTS = ("spine_lower", "spine_middle", "spine_upper", "neck", "head", "left_collar", "right_collar")
TORSO_PART_IDS = (PART_INDEX["upper_torso"], PART_INDEX["lower_torso"])
_TANGENTIAL = 0.1  # α: weight of the tangential residual
_SOFTMIN = 0.003  # m, temperature of the smooth minimum of the body's height above the bed
_FACING = 0.2  # a vertex faces the sensors when nᵀview exceeds this


class ParamGroup(enum.Flag):
    """Parameter groups a stage may free: combine them with ``|``."""

    NONE = 0
    GLOBAL = enum.auto()  # orientation and translation
    SHAPE = enum.auto()
    AXIAL = enum.auto()  # spine, neck, head and collars (:data:`AXIAL_JOINTS`)
    LIMBS = enum.auto()  # every other pose joint


GLOBAL = ParamGroup.GLOBAL
TORSO = ParamGroup.GLOBAL | ParamGroup.SHAPE | ParamGroup.AXIAL
EVERYTHING = TORSO | ParamGroup.LIMBS


@dataclass(frozen=True)
class Stage:
    """One step of the schedule: which parameter groups move, for how long, how fast."""

    name: str
    iterations: int
    lr: float
    free: ParamGroup


@dataclass(frozen=True)
class FitSettings:
    """What every term of one fit shares.

    Attributes:
        huber_k: Huber threshold of the surface distances (m); also the unit that puts the
            quadratic terms (bed support, joints) on the surface terms' scale, d²/(2k).
        torso_weight: Relative weight of torso points in every labelled surface term.
        correspondence_every: Iterations between nearest-vertex updates.
    """

    huber_k: float
    torso_weight: float = 1.0
    correspondence_every: int = 5


@dataclass(frozen=True)
class Surface:
    """The model surface when correspondences are updated (detached, float64).

    Attributes:
        vertices: (V,3) vertex positions in W.
        normals: (V,3) unit vertex normals.
    """

    vertices: np.ndarray
    normals: np.ndarray


@dataclass(frozen=True)
class Posed:
    """The differentiable model at one iteration, what every term reads.

    Attributes:
        params: The current parameters (batch 1).
        vertices: (V,3) posed vertices in W.
        joints: (J,3) posed joints in W.
    """

    params: BodyParams
    vertices: torch.Tensor
    joints: torch.Tensor


class LossTerm(Protocol):
    """One summand of the loss, bound to a body model."""

    @property
    def name(self) -> str:
        """Its key in the loss breakdown."""

    def rematch(self, surface: Surface) -> None:
        """Update the correspondences to ``surface`` (nothing for a regulariser)."""

    def value(self, posed: Posed) -> torch.Tensor | None:
        """The weighted term, or None when it has nothing to compare this iteration."""


class TermSpec(Protocol):
    """What a caller lists: a term's data and weight, independent of the body model."""

    @property
    def weight(self) -> float:
        """λ of the term; a zero-weight term is left out (it adds nothing but its NaNs)."""

    def bind(self, body: BodyModel, settings: FitSettings) -> LossTerm:
        """The term for ``body``, with its tensors in the body's dtype."""


@dataclass
class FitLog:
    """Loss per stage (first and last value) and the final breakdown."""

    stages: dict[str, tuple[float, float]] = field(default_factory=dict)
    terms: dict[str, float] = field(default_factory=dict)


def huber(d: torch.Tensor, k: float) -> torch.Tensor:
    a = d.abs()
    return torch.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))


def _distance(r: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Mostly point-to-plane: √((nᵀr)² + α‖r_tangential‖²)."""
    rn = (r * n).sum(-1)
    tang = r - rn[:, None] * n
    return torch.sqrt(rn * rn + _TANGENTIAL * (tang * tang).sum(-1) + 1e-12)


# --- data terms -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SurfaceTerm:
    """Target points the model surface should pass through.

    Attributes:
        name: For the loss breakdown (``bparts``, ``orphans``, ``prior``...).
        points: (N,3) target points in W.
        labels: (N,) part per point, or None to match the nearest vertex of any part.
        weight: λ of the term.
    """

    name: str
    points: np.ndarray
    labels: np.ndarray | None
    weight: float

    def bind(self, body: BodyModel, settings: FitSettings) -> LossTerm:
        w = np.ones(len(self.points))
        if self.labels is not None:
            w[np.isin(self.labels, TORSO_PART_IDS)] = settings.torso_weight
        points = torch.as_tensor(self.points, dtype=body.dtype)
        weights = torch.as_tensor(w / w.sum(), dtype=body.dtype)
        return _SurfaceLoss(self, body.part_labels, points, weights, settings.huber_k)


class _SurfaceLoss:
    """Each target point to its nearest vertex of its own part (KD-trees per part)."""

    def __init__(
        self, spec: SurfaceTerm, vertex_labels: np.ndarray, points: torch.Tensor, weights: torch.Tensor, huber_k: float
    ):
        self.name = spec.name
        self.spec = spec
        self.part_vertices = {p: np.flatnonzero(vertex_labels == p) for p in range(len(PART_NAMES))}
        self.points, self.weights, self.huber_k = points, weights, huber_k
        self.vertex = torch.zeros(0, dtype=torch.int64)
        self.normals = torch.zeros(0, 3, dtype=points.dtype)

    def rematch(self, surface: Surface) -> None:
        labels, targets = self.spec.labels, self.spec.points
        if labels is None:
            idx = cKDTree(surface.vertices).query(targets)[1]
        else:
            idx = np.zeros(len(targets), dtype=np.int64)
            for p in np.unique(labels):
                vi = self.part_vertices.get(int(p))
                if vi is None or len(vi) == 0:
                    continue  # a part the model lacks: those points keep vertex 0
                sel = np.flatnonzero(labels == p)
                idx[sel] = vi[cKDTree(surface.vertices[vi]).query(targets[sel])[1]]
        self.vertex = torch.as_tensor(idx)
        self.normals = torch.as_tensor(surface.normals, dtype=self.points.dtype)[self.vertex]

    def value(self, posed: Posed) -> torch.Tensor:
        d = _distance(self.points - posed.vertices[self.vertex], self.normals)
        return self.spec.weight * (self.weights * huber(d, self.huber_k)).sum() / self.huber_k


@dataclass(frozen=True, eq=False)
class ScanTerm:
    """The other direction: every model vertex facing ``view`` should lie on the scan.

    Unlike a :class:`SurfaceTerm`, scan points that no vertex needs (bedding beside the head,
    clutter) pull nothing, so it suits a body placed without part labels.

    Attributes:
        name: For the loss breakdown.
        points: (N,3) scan points in W.
        normals: (N,3) their unit normals (sign free).
        view: (3,) unit direction toward the sensors; vertices with nᵀview > 0.2 take part.
        max_distance: Correspondences longer than this (m) are dropped.
        weight: λ of the term.
    """

    name: str
    points: np.ndarray
    normals: np.ndarray
    view: np.ndarray
    max_distance: float
    weight: float

    def bind(self, body: BodyModel, settings: FitSettings) -> LossTerm:
        return _ScanLoss(self, body.dtype, settings.huber_k)


class _ScanLoss:
    """Each facing vertex to its nearest scan point within ``max_distance``."""

    def __init__(self, spec: ScanTerm, dtype: torch.dtype, huber_k: float):
        self.name = spec.name
        self.spec = spec
        self.tree = cKDTree(spec.points)
        self.points = torch.as_tensor(spec.points, dtype=dtype)
        self.normals = torch.as_tensor(spec.normals, dtype=dtype)
        self.huber_k = huber_k
        self.vertex = self.point = torch.zeros(0, dtype=torch.int64)

    def rematch(self, surface: Surface) -> None:
        facing = np.flatnonzero(surface.normals @ self.spec.view > _FACING)
        d, q = self.tree.query(surface.vertices[facing], distance_upper_bound=self.spec.max_distance)
        ok = np.isfinite(d)
        self.vertex, self.point = torch.as_tensor(facing[ok]), torch.as_tensor(q[ok])

    def value(self, posed: Posed) -> torch.Tensor | None:
        if not len(self.vertex):
            return None
        d = _distance(posed.vertices[self.vertex] - self.points[self.point], self.normals[self.point])
        return self.spec.weight * huber(d, self.huber_k).mean() / self.huber_k


# --- regularisers -----------------------------------------------------------------------------


class _Regulariser:
    """A term with no correspondences: :meth:`rematch` does nothing."""

    def rematch(self, surface: Surface) -> None:
        pass


@dataclass(frozen=True, eq=False)
class PosePull:
    """λ‖θ − θ0‖²: keeps the pose near a reference (the fused priors').

    Attributes:
        theta0: (1,P,3) the reference pose.
        weight: λ of the term.
    """

    theta0: torch.Tensor
    weight: float

    def bind(self, body: BodyModel, settings: FitSettings) -> LossTerm:
        return _PosePullLoss(self.theta0.detach().to(body.dtype), self.weight)


@dataclass(frozen=True)
class _PosePullLoss(_Regulariser):
    theta0: torch.Tensor
    weight: float
    name: str = "pose"

    def value(self, posed: Posed) -> torch.Tensor:
        return self.weight * (posed.params.pose - self.theta0).square().sum()


@dataclass(frozen=True)
class PosePrior:
    """λ · the body model's pose prior: keeps the joints within their plausible range."""

    weight: float

    def bind(self, body: BodyModel, settings: FitSettings) -> LossTerm:
        return _PosePriorLoss(body, self.weight)


@dataclass(frozen=True, eq=False)
class _PosePriorLoss(_Regulariser):
    body: BodyModel
    weight: float
    name: str = "pose_prior"

    def value(self, posed: Posed) -> torch.Tensor:
        return self.weight * self.body.pose_prior(posed.params.pose).sum()


@dataclass(frozen=True)
class ShapePenalty:
    """λ · the body model's shape penalty: the wall at its shape bounds, a pull toward the mean."""

    weight: float

    def bind(self, body: BodyModel, settings: FitSettings) -> LossTerm:
        return _ShapeLoss(body, self.weight)


@dataclass(frozen=True, eq=False)
class _ShapeLoss(_Regulariser):
    body: BodyModel
    weight: float
    name: str = "shape"

    def value(self, posed: Posed) -> torch.Tensor:
        return self.weight * self.body.shape_penalty(posed.params.shape).sum()


@dataclass(frozen=True, eq=False)
class BedSupport:
    """A lying patient rests on the bed: the body may not sink below nᵀx = ``offset``, and its
    lowest point may not float more than ``gap`` above it (quadratic in the violation).

    Attributes:
        normal: (3,) unit normal of the bed, up.
        offset: Offset of the lowest allowed surface along ``normal`` (m).
        gap: Largest allowed height of the body's lowest point above that surface (m).
        weight: λ of the term.
    """

    normal: np.ndarray
    offset: float
    gap: float
    weight: float

    def bind(self, body: BodyModel, settings: FitSettings) -> LossTerm:
        normal = torch.as_tensor(self.normal, dtype=body.dtype)
        return _SupportLoss(normal, float(self.offset), float(self.gap), self.weight, settings.huber_k)


@dataclass(frozen=True, eq=False)
class _SupportLoss(_Regulariser):
    normal: torch.Tensor
    offset: float
    gap: float
    weight: float
    huber_k: float
    name: str = "support"

    def value(self, posed: Posed) -> torch.Tensor:
        height = posed.vertices @ self.normal - self.offset
        sunk = torch.relu(-height).square().mean()
        lowest = -_SOFTMIN * torch.logsumexp(-height / _SOFTMIN, dim=0)  # a smooth min
        floating = torch.relu(lowest - self.gap).square()
        return self.weight * (sunk + floating) / (2 * self.huber_k)


@dataclass(frozen=True, eq=False)
class JointTargets:
    """Target joint positions, in the units of a surface term inside the Huber threshold: d²/(2k).

    Attributes:
        positions: (J,3) target joint positions in W; NaN rows are ignored.
        weight: λ of the term.
    """

    positions: np.ndarray
    weight: float

    def bind(self, body: BodyModel, settings: FitSettings) -> LossTerm:
        ok = np.all(np.isfinite(self.positions), axis=1)
        targets = torch.as_tensor(self.positions[ok], dtype=body.dtype)
        return _JointLoss(torch.as_tensor(np.flatnonzero(ok)), targets, self.weight, settings.huber_k)


@dataclass(frozen=True, eq=False)
class _JointLoss(_Regulariser):
    joints: torch.Tensor
    targets: torch.Tensor
    weight: float
    huber_k: float
    name: str = "joints"

    def value(self, posed: Posed) -> torch.Tensor:
        return self.weight * (posed.joints[self.joints] - self.targets).square().sum(-1).mean() / (2 * self.huber_k)


# --- the loop ---------------------------------------------------------------------------------


class _Variables:
    """The optimised tensors: an orientation increment (so that the rotation stays smooth near
    any start), translation, pose and shape; the local shape stays fixed."""

    def __init__(self, body: BodyModel, init: BodyParams):
        dtype = body.dtype
        self.orient0 = init.global_orient.detach().to(dtype)
        self.d_orient = torch.zeros(1, 3, dtype=dtype, requires_grad=True)
        self.translation = init.translation.detach().to(dtype).clone().requires_grad_(True)
        self.pose = init.pose.detach().to(dtype).clone().requires_grad_(True)
        self.shape = init.shape.detach().to(dtype).clone().requires_grad_(True)
        self.local = init.local_shape.detach().to(dtype)
        self.lo, self.hi = (b.to(dtype) for b in body.shape_bounds)
        self.axial_rows = torch.tensor([n in AXIAL_JOINTS for n in POSE_JOINTS], dtype=dtype)[None, :, None]

    def params(self) -> BodyParams:
        # R_world_body = R(d_orient) · R0, composed through quaternions: the axis-angle of the
        # product matrix (roma's Horn eigenvector) took 2–4 ms of every step with its backward.
        orient = roma.rotvec_composition([self.d_orient, self.orient0])
        return BodyParams(orient, self.translation, self.pose, self.shape, self.local)

    def free(self, groups: ParamGroup) -> list[torch.Tensor]:
        tensors = []
        if ParamGroup.GLOBAL in groups:
            tensors += [self.d_orient, self.translation]
        if ParamGroup.SHAPE in groups:
            tensors.append(self.shape)
        if groups & (ParamGroup.AXIAL | ParamGroup.LIMBS):
            tensors.append(self.pose)
        return tensors

    def pose_mask(self, groups: ParamGroup) -> torch.Tensor:
        """1 on the pose rows ``groups`` frees, 0 on the others (they share one tensor)."""
        mask = torch.zeros_like(self.pose)
        if ParamGroup.AXIAL in groups:
            mask = mask + self.axial_rows
        if ParamGroup.LIMBS in groups:
            mask = mask + (1 - self.axial_rows)
        return mask

    def step(self, optimiser: torch.optim.Optimizer, pose_mask: torch.Tensor) -> None:
        if self.pose.grad is not None:
            self.pose.grad *= pose_mask
        optimiser.step()
        with torch.no_grad():
            self.shape.copy_(torch.maximum(torch.minimum(self.shape, self.hi), self.lo))


def _pose(
    body: BodyModel,
    params: BodyParams,
    terms: Sequence[LossTerm],
    rematch: bool,
    in_body_frame: BodyOutput | None = None,
) -> Posed:
    """The model at ``params``; with ``rematch``, every term's correspondences updated to it.

    ``in_body_frame``: the body already posed in B at ``params``' pose and shape, when only the
    global transform is free (it is then only moved, an exact shortcut).
    """
    out = body(params) if in_body_frame is None else body.placed(in_body_frame, params)
    posed = Posed(params, out.vertices[0], out.joints[0])
    if rematch:
        vertices = posed.vertices.detach().double().numpy()
        normals = np.array(trimesh.Trimesh(vertices, body.faces, process=False).vertex_normals)
        surface = Surface(vertices, normals)
        for term in terms:
            term.rematch(surface)
    return posed


def _values(terms: Sequence[LossTerm], posed: Posed) -> dict[str, torch.Tensor]:
    values = ((term.name, term.value(posed)) for term in terms)
    return {name: value for name, value in values if value is not None}


def fit(
    body: BodyModel,
    init: BodyParams,
    terms: Sequence[TermSpec],
    stages: Sequence[Stage],
    settings: FitSettings,
    progress: Callable[[float], None] | None = None,
) -> tuple[BodyParams, FitLog]:
    """Fit ``body`` to ``terms`` from ``init`` through ``stages``.

    Args:
        body: The body model.
        init: Initial parameters (batch 1).
        terms: The summands of the loss: data terms (:class:`SurfaceTerm`, :class:`ScanTerm`)
            and regularisers, summed in this order; zero-weight ones are left out.
        stages: The schedule.
        settings: What the terms share.
        progress: Called with the fraction of iterations done.

    Raises:
        ValueError: when two terms share a name (the loss breakdown would lose one).
    """
    bound = [t.bind(body, settings) for t in terms if t.weight != 0]
    names = [t.name for t in bound]
    if len(set(names)) != len(names):
        raise ValueError(f"fit terms need distinct names for the loss breakdown, got {names}")
    x = _Variables(body, init)
    log = FitLog()
    total = max(sum(s.iterations for s in stages), 1)
    done = 0
    for stage in stages:
        tensors = x.free(stage.free)
        if not tensors or stage.iterations == 0:
            continue
        mask = x.pose_mask(stage.free)
        optimiser = torch.optim.Adam(tensors, lr=stage.lr)
        posed_in_b = None
        if stage.free in GLOBAL:  # pose and shape fixed: the body is posed once and only moved
            with torch.no_grad():
                posed_in_b = body.in_body_frame(x.params())
        first = last = float("nan")
        for it in range(stage.iterations):
            posed = _pose(body, x.params(), bound, it % settings.correspondence_every == 0, posed_in_b)
            values = list(_values(bound, posed).values())
            loss = values[0]
            for value in values[1:]:  # in order, as sum() would (and typed as a tensor)
                loss = loss + value
            optimiser.zero_grad()
            loss.backward()
            x.step(optimiser, mask)
            last = float(loss.detach())
            first = last if it == 0 else first
            done += 1
            if progress is not None:
                progress(done / total)
        log.stages[stage.name] = (first, last)
    with torch.no_grad():
        final = x.params()
        log.terms = {k: float(v) for k, v in _values(bound, _pose(body, final, bound, rematch=True)).items()}
    return final.detach(), log
