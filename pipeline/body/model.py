"""The body-model interface the registration fits and the simulator samples.

A :class:`BodyModel` maps :class:`BodyParams` (global rigid transform, joint
rotations, shape) to a posed mesh and canonical joints in the world frame W,
differentiably in torch. Implementations only provide the posed body in the
canonical frame B (see :mod:`pipeline.body.parts`); the global transform
``T_world_body`` is applied here, once, for every model.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field, fields, replace
from typing import Any, Protocol

import numpy as np
import roma
import torch
import trimesh

from pipeline.body.parts import JOINT_NAMES, PART_INDEX, PART_NAMES, POSE_JOINTS, TORSO_PARTS
from pipeline.errors import BodyModelError


@dataclass
class BodyParams:
    """Batched body-model parameters (tensors of one dtype and device).

    Attributes:
        global_orient: (B,3) axis-angle of R_world_body.
        translation: (B,3) t_world_body in metres (W position of the pelvis).
        pose: (B,P,3) axis-angles of :data:`POSE_JOINTS`, each relative to its
            parent and expressed in B-aligned axes of the rest pose.
        shape: (B,S) model-specific shape coefficients (``BodyModel.shape_names``).
        local_shape: (B,L) optional local shape changes (L may be 0).
    """

    global_orient: torch.Tensor
    translation: torch.Tensor
    pose: torch.Tensor
    shape: torch.Tensor
    local_shape: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.global_orient.shape[0])

    def tensors(self) -> list[torch.Tensor]:
        return [getattr(self, f.name) for f in fields(self)]

    def map(self, fn: Any) -> BodyParams:
        """A copy with ``fn`` applied to every tensor."""
        return BodyParams(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def detach(self) -> BodyParams:
        return self.map(lambda t: t.detach().clone())

    def R_world_body(self) -> torch.Tensor:
        """(B,3,3) rotation of the body frame in W."""
        return roma.rotvec_to_rotmat(self.global_orient)

    def to_json(self, index: int = 0) -> dict[str, Any]:
        """One batch element as plain lists (for result.json)."""
        return {f.name: getattr(self, f.name)[index].detach().cpu().double().numpy().tolist() for f in fields(self)}

    @staticmethod
    def from_json(d: dict[str, Any], dtype: torch.dtype = torch.float32) -> BodyParams:
        try:
            return BodyParams(**{f.name: torch.tensor([d[f.name]], dtype=dtype) for f in fields(BodyParams)})
        except (KeyError, TypeError, ValueError) as e:
            raise BodyModelError(f"body parameters are malformed ({e})") from None

    def with_transform(self, R_world_body: torch.Tensor, t_world_body: torch.Tensor) -> BodyParams:
        """A copy placed at another global transform ((B,3,3) rotation, (B,3) translation)."""
        return replace(self, global_orient=roma.rotmat_to_rotvec(R_world_body), translation=t_world_body)


@dataclass
class BodyOutput:
    """A posed body in W.

    Attributes:
        vertices: (B,V,3) mesh vertices in metres.
        joints: (B,J,3) canonical joints, :data:`JOINT_NAMES` order.
    """

    vertices: torch.Tensor
    joints: torch.Tensor

    def joint(self, name: str) -> torch.Tensor:
        """(B,3) position of a canonical joint."""
        return self.joints[:, JOINT_NAMES.index(name)]


@dataclass(frozen=True, eq=False)
class PosedBody:
    """One posed body in W as plain arrays: what the registration hands to anatomy and guidance.

    Attributes:
        vertices: (V,3) float64 mesh vertices in metres.
        faces: (F,3) int64 triangles.
        part_labels: (V,) int part index per vertex into :data:`PART_NAMES`.
        joints: (J,3) float64 canonical joints, :data:`JOINT_NAMES` order.
        model_name: The body model that produced it.
        shape: Named shape coefficients (e.g. Anny's ``gender``: 0 male, 1 female).
    """

    vertices: np.ndarray
    faces: np.ndarray
    part_labels: np.ndarray
    joints: np.ndarray
    model_name: str = "unknown"
    shape: dict[str, float] = field(default_factory=dict)

    def joint(self, name: str) -> np.ndarray:
        """(3,) position of a canonical joint."""
        return self.joints[JOINT_NAMES.index(name)]

    def part_mask(self, part: str) -> np.ndarray:
        return self.part_labels == PART_INDEX[part]

    @property
    def torso_mask(self) -> np.ndarray:
        return np.isin(self.part_labels, [PART_INDEX[p] for p in TORSO_PARTS])

    def trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


class PosePrior(Protocol):
    """A pose prior hook: a plausibility penalty on joint rotations (lower is more plausible).

    A learned prior (e.g. VPoser, when its weights are installed) plugs in here.
    """

    def __call__(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,P,3) axis-angles -> (B,) penalty."""
        ...


class GaussianPosePrior:
    """Independent zero-mean Gaussian on each joint's axis-angle, with per-joint spread.

    Why: without a learned prior, the spine, neck and collars must stay close to
    rest (they are hard to observe on a bed) while limbs may move freely.
    """

    def __init__(self, sigma: dict[str, float] | None = None, default_sigma: float = 1.0):
        sig = {n: default_sigma for n in POSE_JOINTS}
        sig.update(sigma or {})
        self.inv_var = torch.tensor([1.0 / sig[n] ** 2 for n in POSE_JOINTS])

    def __call__(self, pose: torch.Tensor) -> torch.Tensor:
        w = self.inv_var.to(pose)
        return (pose.square().sum(-1) * w).sum(-1)


DEFAULT_POSE_PRIOR = GaussianPosePrior(
    {
        "spine_lower": 0.25,
        "spine_middle": 0.25,
        "spine_upper": 0.25,
        "neck": 0.35,
        "head": 0.4,
        "left_collar": 0.2,
        "right_collar": 0.2,
    }
)


class BodyModel(abc.ABC):
    """A differentiable parametric human body model.

    Attributes:
        name: Model name (``"anny"``, ``"smplx"``).
        faces: (F,3) int64 triangle indices.
        part_labels: (V,) int16 part index per vertex into :data:`PART_NAMES`,
            derived from the skinning weights.
        torso_mask: (V,) bool, vertices of the upper and lower torso.
        shape_names: Names of the shape coefficients.
        local_shape_names: Names of the local shape changes (may be empty).
        pose_prior: The pose prior hook used by the fitting.
    """

    name: str
    faces: np.ndarray
    part_labels: np.ndarray
    shape_names: tuple[str, ...]
    local_shape_names: tuple[str, ...] = ()
    pose_prior: PosePrior = DEFAULT_POSE_PRIOR
    dtype: torch.dtype = torch.float32

    part_names = PART_NAMES
    joint_names = JOINT_NAMES
    pose_joint_names = POSE_JOINTS

    @property
    def num_vertices(self) -> int:
        return int(self.part_labels.shape[0])

    @property
    def torso_mask(self) -> np.ndarray:
        return np.isin(self.part_labels, [PART_INDEX[p] for p in TORSO_PARTS])

    def part_mask(self, part: str) -> np.ndarray:
        return self.part_labels == PART_INDEX[part]

    @property
    @abc.abstractmethod
    def mean_shape(self) -> torch.Tensor:
        """(S,) the population-mean shape coefficients."""

    @property
    @abc.abstractmethod
    def shape_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(S,) lower and upper bounds of plausible adult shape coefficients."""

    @abc.abstractmethod
    def _posed_in_body_frame(
        self, pose: torch.Tensor, shape: torch.Tensor, local_shape: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,P,3), (B,S), (B,L) -> vertices (B,V,3) and joints (B,J,3) in B, pelvis at the origin."""

    def bounds_wall(self, shape: torch.Tensor) -> torch.Tensor:
        """(B,S) -> (B,) steep quadratic wall outside :attr:`shape_bounds`."""
        lo, hi = (b.to(shape) for b in self.shape_bounds)
        return 100.0 * (torch.relu(lo - shape) + torch.relu(shape - hi)).square().sum(-1)

    def shape_penalty(self, shape: torch.Tensor) -> torch.Tensor:
        """(B,S) -> (B,) penalty on extreme shapes: squared distance from the mean in units of the
        plausible range, plus the bounds wall."""
        lo, hi = (b.to(shape) for b in self.shape_bounds)
        z = (shape - self.mean_shape.to(shape)) / (hi - lo)
        return z.square().sum(-1) + self.bounds_wall(shape)

    def default_params(self, batch_size: int = 1) -> BodyParams:
        """Rest pose, mean shape, identity global transform."""
        z = lambda *s: torch.zeros(batch_size, *s, dtype=self.dtype)  # noqa: E731
        return BodyParams(
            global_orient=z(3),
            translation=z(3),
            pose=z(len(POSE_JOINTS), 3),
            shape=self.mean_shape.to(self.dtype).expand(batch_size, -1).clone(),
            local_shape=z(len(self.local_shape_names)),
        )

    def forward(self, params: BodyParams) -> BodyOutput:
        """Posed mesh and joints in W (differentiable in every parameter)."""
        return self.placed(self.in_body_frame(params), params)

    def in_body_frame(self, params: BodyParams) -> BodyOutput:
        """Posed mesh and joints in B, pelvis at the origin: what the pose and shape decide.

        With :meth:`placed`, this is :meth:`forward` in two halves: a fit that moves only the
        global transform computes this once and places it at every step, instead of posing the
        whole model again.
        """
        B = params.batch_size
        if params.pose.shape != (B, len(POSE_JOINTS), 3):
            raise BodyModelError(f"pose must have shape ({B}, {len(POSE_JOINTS)}, 3), got {tuple(params.pose.shape)}")
        if params.shape.shape != (B, len(self.shape_names)):
            raise BodyModelError(
                f"shape must have shape ({B}, {len(self.shape_names)}), got {tuple(params.shape.shape)}"
            )
        if params.local_shape.shape != (B, len(self.local_shape_names)):
            raise BodyModelError(
                f"local_shape must have shape ({B}, {len(self.local_shape_names)}), "
                f"got {tuple(params.local_shape.shape)}"
            )
        v, j = self._posed_in_body_frame(
            params.pose.to(self.dtype), params.shape.to(self.dtype), params.local_shape.to(self.dtype)
        )
        return BodyOutput(vertices=v, joints=j)

    def placed(self, in_body_frame: BodyOutput, params: BodyParams) -> BodyOutput:
        """A body posed in B (:meth:`in_body_frame`) moved into W by ``params``' global transform."""
        R = params.R_world_body().to(self.dtype)
        t = params.translation.to(self.dtype)[:, None]
        v, j = in_body_frame.vertices, in_body_frame.joints
        return BodyOutput(vertices=v @ R.transpose(1, 2) + t, joints=j @ R.transpose(1, 2) + t)

    __call__ = forward

    def posed(self, params: BodyParams, index: int = 0) -> PosedBody:
        """One batch element as a :class:`PosedBody` (no gradients)."""
        with torch.no_grad():
            out = self.forward(params)
        return PosedBody(
            vertices=out.vertices[index].double().numpy(),
            faces=self.faces,
            part_labels=self.part_labels,
            joints=out.joints[index].double().numpy(),
            model_name=self.name,
            shape={n: float(v) for n, v in zip(self.shape_names, params.shape[index].detach().tolist())},
        )

    def trimesh(self, params: BodyParams, index: int = 0) -> trimesh.Trimesh:
        """The posed mesh of one batch element, in W."""
        return self.posed(params, index).trimesh()
