"""Stage 4, prior fit: one body model fitted to all the (registered) prior meshes at once.

This is where the views agree on one shape: a single parameter set explains
every prior, so its pose θ0 and shape β0 are the fused prior that the
point-cloud fit is pulled toward and initialised from. In the RGB-only
configuration (paper, Table 2) it is the result.

Initialisation (paper: "initial global body transformation from part
centroids"): the rotation and translation that align the model's part
centroids with the priors' (Kabsch), the limbs pointed along the fused joints
(analytic IK), then the centroids aligned once more.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from pipeline.body import BodyModel, BodyParams, PosedBody
from pipeline.body.ik import LIMB_SEGMENTS, limb_pose
from pipeline.body.parts import JOINT_INDEX
from pipeline.registration.config import PriorFitConfig
from pipeline.registration.errors import RegistrationError
from pipeline.registration.fitting import (
    EVERYTHING,
    GLOBAL,
    FitLog,
    FitSettings,
    JointTargets,
    PosePrior,
    ShapePenalty,
    Stage,
    SurfaceTerm,
    TermSpec,
    fit,
)
from pipeline.registration.fusion import FusedJoints
from pipeline.registration.priors import ViewPrior
from pipeline.registration.segmentation import stack_priors


@dataclass(frozen=True, eq=False)
class PriorFit:
    """The fused prior: body parameters explaining all priors, and their mesh."""

    params: BodyParams
    body: PosedBody
    log: FitLog


def part_centroids(vertices: np.ndarray, labels: np.ndarray) -> dict[int, np.ndarray]:
    return {int(p): vertices[labels == p].mean(axis=0) for p in np.unique(labels)}


def align_centroids(body: BodyModel, params: BodyParams, targets: dict[int, np.ndarray]) -> BodyParams:
    """``params`` with the global rotation and translation that best align the part centroids (Kabsch)."""
    local = params.detach()
    local.global_orient = torch.zeros_like(local.global_orient)
    local.translation = torch.zeros_like(local.translation)
    posed = body.posed(local)
    mine = part_centroids(posed.vertices, posed.part_labels)
    common = sorted(set(mine) & set(targets))
    if len(common) < 3:
        raise RegistrationError(f"the priors show too few body parts ({len(common)}) to place the body")
    a = np.array([targets[p] for p in common])
    b = np.array([mine[p] for p in common])
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    R, _ = Rotation.align_vectors(a - ca, b - cb)
    Rm = R.as_matrix()
    t = ca - Rm @ cb
    return local.with_transform(
        torch.as_tensor(Rm, dtype=local.global_orient.dtype)[None],
        torch.as_tensor(t, dtype=local.translation.dtype)[None],
    )


def initial_params(body: BodyModel, priors: list[ViewPrior], joints: FusedJoints) -> BodyParams:
    """Mean shape, global transform from part centroids, limbs along the fused joints."""
    verts, labels = stack_priors(priors)
    targets = part_centroids(verts, labels)
    params = align_centroids(body, body.default_params(), targets)
    R = params.R_world_body()[0].double().numpy()
    t = params.translation[0].double().numpy()
    jb = (joints.positions - t) @ R  # W -> B
    rest = body.posed(body.default_params())
    directions = {}
    for joint, (a, b) in LIMB_SEGMENTS.items():
        d = jb[JOINT_INDEX[b]] - jb[JOINT_INDEX[a]]
        if np.all(np.isfinite(d)) and np.linalg.norm(d) > 0.05:
            directions[joint] = d
    params.pose = torch.as_tensor(limb_pose(rest.joints, directions), dtype=params.pose.dtype)[None]
    return align_centroids(body, params, targets)


def fit_priors(
    body: BodyModel,
    priors: list[ViewPrior],
    joints: FusedJoints,
    config: PriorFitConfig,
    rng: np.random.Generator,
    progress=None,
) -> PriorFit:
    """Fit one body model to all priors (shared shape and pose).

    A single prior that carries this body model's parameters (the ``pointcloud`` provider's)
    is its own fused prior: there is nothing to fuse.
    """
    if len(priors) == 1 and priors[0].params is not None:
        return PriorFit(params=priors[0].params, body=body.posed(priors[0].params), log=FitLog())
    pts, labs = [], []
    for p in priors:
        take = rng.choice(len(p.vertices), min(config.max_vertices_per_view, len(p.vertices)), replace=False)
        pts.append(p.vertices[take])
        labs.append(p.part_labels[take])
    term = SurfaceTerm("prior", np.concatenate(pts), np.concatenate(labs), 1.0)
    init = initial_params(body, priors, joints)
    stages = [
        Stage("global", config.iterations[0], config.learning_rates[0], GLOBAL),
        Stage("all", config.iterations[1], config.learning_rates[1], EVERYTHING),
    ]
    terms: list[TermSpec] = [
        term,
        PosePrior(config.w_pose_prior),
        ShapePenalty(config.w_shape),
        JointTargets(joints.positions, config.w_joints),
    ]
    params, log = fit(body, init, terms, stages, FitSettings(huber_k=config.huber), progress)
    return PriorFit(params=params, body=body.posed(params), log=log)


__all__ = ["PriorFit", "align_centroids", "fit_priors", "initial_params"]
