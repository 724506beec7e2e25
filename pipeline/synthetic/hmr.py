"""Simulated human-mesh-recovery priors: stand-ins for SAM 3D Body (SIMULATION).

Per view, the patient as a monocular mesh-recovery network would see it: the
fitting body model (no local changes, no soft tissue) with a shape error shared
by all views, a per-view pose and orientation error, a small lateral error and
a systematic depth bias along the camera's optical axis — the error the
paper's depth-constrained ICP exists to remove. Meshes are expressed in the
view's true camera frame, as a network would predict them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from pipeline.body import JOINT_NAMES, PART_NAMES, POSE_INDEX, BodyParams, shared_anny
from pipeline.capture import PriorMesh
from pipeline.geometry import invert_transform, transform_points

SOURCE = "simulated-hmr (simulation)"
_AXIAL = ("spine_lower", "spine_middle", "spine_upper", "neck", "head", "left_collar", "right_collar")


@dataclass(frozen=True)
class HMRConfig:
    """Error model of the simulated mesh recovery.

    Attributes:
        depth_bias_mean: Mean offset (m) along each view's optical axis (+ = too far).
        depth_bias_sd: Per-view spread of that offset (m).
        lateral_sd: Per-view position error across the optical axis (m).
        shape_sd: Error of each shape coefficient, shared by all views.
        pose_sd_deg: Per-view rotation error of each limb joint.
        axial_pose_sd_deg: Per-view rotation error of the spine, neck and collar joints.
        orient_sd_deg: Per-view error of the global orientation.
    """

    depth_bias_mean: float = 0.06
    depth_bias_sd: float = 0.025
    lateral_sd: float = 0.008
    shape_sd: float = 0.06
    pose_sd_deg: float = 6.0
    axial_pose_sd_deg: float = 2.0
    orient_sd_deg: float = 2.0


@dataclass(frozen=True, eq=False)
class SimulatedPriors:
    """The priors and the errors drawn for them (ground truth of the simulation)."""

    priors: tuple[PriorMesh, ...]
    depth_bias: np.ndarray  # (n_views,) metres along each optical axis


def simulate_priors(
    gt_params: BodyParams,
    view_ids: list[str],
    true_poses: list[np.ndarray],
    config: HMRConfig,
    rng: np.random.Generator,
) -> SimulatedPriors:
    """One prior mesh per view.

    Args:
        gt_params: Ground-truth parameters of the patient in W (synthetic model's shape and pose).
        view_ids: Ids of the views.
        true_poses: True ``T_world_camera`` of each view.
        config: Error model.
        rng: Random source.
    """
    body = shared_anny()
    base = gt_params.detach()
    shape = base.shape[:, : len(body.shape_names)] + torch.as_tensor(
        rng.normal(0, config.shape_sd, len(body.shape_names)), dtype=base.shape.dtype
    )
    lo, hi = body.shape_bounds
    shape = torch.maximum(torch.minimum(shape, hi), lo)
    pose_sd = np.array(
        [math.radians(config.axial_pose_sd_deg if n in _AXIAL else config.pose_sd_deg) for n in POSE_INDEX]
    )
    R_gt = Rotation.from_rotvec(base.global_orient[0].double().numpy())
    pelvis = base.translation[0].double().numpy()

    biases = rng.normal(config.depth_bias_mean, config.depth_bias_sd, len(view_ids))
    priors = []
    for vid, T_wc, bias in zip(view_ids, true_poses, biases):
        d = T_wc[:3, 2]
        lateral = rng.normal(0, config.lateral_sd, 3)
        lateral -= d * (lateral @ d)
        p = BodyParams(
            global_orient=torch.as_tensor(
                (Rotation.from_rotvec(rng.normal(0, math.radians(config.orient_sd_deg), 3)) * R_gt).as_rotvec()[None],
                dtype=body.dtype,
            ),
            translation=torch.as_tensor((pelvis + lateral + bias * d)[None], dtype=body.dtype),
            pose=base.pose.to(body.dtype)
            + torch.as_tensor(rng.normal(size=(1, len(pose_sd), 3)) * pose_sd[None, :, None], dtype=body.dtype),
            shape=shape.to(body.dtype),
            local_shape=torch.zeros(1, 0, dtype=body.dtype),
        )
        posed = body.posed(p)
        T_cw = invert_transform(T_wc)
        priors.append(
            PriorMesh(
                view=vid,
                vertices=transform_points(T_cw, posed.vertices).astype(np.float32),
                faces=body.faces.astype(np.int32),
                part_labels=body.part_labels,
                part_names=PART_NAMES,
                joints=transform_points(T_cw, posed.joints).astype(np.float32),
                joint_names=JOINT_NAMES,
                source=SOURCE,
                params={
                    "body_model": np.array("anny"),
                    "shape": p.shape[0].numpy().astype(np.float32),
                    "pose": p.pose[0].numpy().astype(np.float32),
                },
            )
        )
    return SimulatedPriors(priors=tuple(priors), depth_bias=biases)
