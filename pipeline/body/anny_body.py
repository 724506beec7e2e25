"""Anny, the embedded default body model (NAVER's ``anny`` package; code Apache-2.0, assets CC0).

Anny's native frame already is the canonical frame B (x left, y posterior,
z cranial), so only the pelvis is moved to the origin: with an identity root
delta, Anny puts its root bone head there.

Anny builds its model data once and caches it (about a minute on 2 cores, then
milliseconds). The cache lives in ``$ANNY_CACHE_DIR``, by default
``~/.cache/pipg/anny``; ``python -m pipeline.body warm`` builds it ahead of use.
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import roma
import torch

from pipeline.body.model import BodyModel
from pipeline.body.parts import JOINT_NAMES, POSE_JOINTS, bone_parts, labels_from_skinning

log = logging.getLogger(__name__)

#: Anny's phenotype coefficients, each in [0, 1] (gender 0 = male, 1 = female;
#: age anchors: 1/3 child, 2/3 young adult, 1 old).
PHENOTYPES: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
_MEAN_PHENOTYPE = (0.5, 2.0 / 3.0, 0.5, 0.5, 0.5, 0.5)
# Adults only: age from late teens up. Weight may extrapolate past Anny's heaviest anchor (1.0)
# to represent obese patients (BMI above ~26 at mid height).
_PHENOTYPE_LO = (0.0, 0.55, 0.0, 0.0, 0.0, 0.0)
_PHENOTYPE_HI = (1.0, 1.0, 1.0, 1.5, 1.0, 1.0)

_POSE_BONES = {
    "spine_lower": "spine04",
    "spine_middle": "spine02",
    "spine_upper": "spine01",
    "neck": "neck01",
    "head": "head",
    "left_collar": "clavicle.L",
    "right_collar": "clavicle.R",
    "left_shoulder": "upperarm01.L",
    "right_shoulder": "upperarm01.R",
    "left_elbow": "lowerarm01.L",
    "right_elbow": "lowerarm01.R",
    "left_wrist": "wrist.L",
    "right_wrist": "wrist.R",
    "left_hip": "upperleg01.L",
    "right_hip": "upperleg01.R",
    "left_knee": "lowerleg01.L",
    "right_knee": "lowerleg01.R",
    "left_ankle": "foot.L",
    "right_ankle": "foot.R",
}
_JOINT_BONES = {
    "pelvis": "root",
    "spine": "spine03",
    "thorax": "spine01",
    **{name: bone for name, bone in _POSE_BONES.items() if not name.startswith("spine_")},
}
# First bone of each part; every other bone belongs to its nearest listed ancestor.
_PART_ROOTS = {
    "root": "lower_torso",
    "spine02": "upper_torso",
    "neck01": "neck",
    "head": "head",
    "upperarm01.L": "left_upper_arm",
    "upperarm01.R": "right_upper_arm",
    "lowerarm01.L": "left_forearm",
    "lowerarm01.R": "right_forearm",
    "wrist.L": "left_hand",
    "wrist.R": "right_hand",
    "upperleg01.L": "left_thigh",
    "upperleg01.R": "right_thigh",
    "lowerleg01.L": "left_calf",
    "lowerleg01.R": "right_calf",
    "foot.L": "left_foot",
    "foot.R": "right_foot",
}


def anny_cache_dir() -> Path:
    """Where Anny's model cache lives: ``$ANNY_CACHE_DIR`` or ``~/.cache/pipg/anny``."""
    return Path(os.environ.get("ANNY_CACHE_DIR") or Path.home() / ".cache" / "pipg" / "anny")


class AnnyBody(BodyModel):
    """The Anny body model behind the :class:`BodyModel` interface.

    Args:
        local_changes: Names of Anny local shape changes to expose as
            ``local_shape`` (e.g. ``"torso-scale-depth-incr"``); empty for none.
        extrapolate_phenotypes: Let phenotype coefficients beyond [0, 1] extrapolate linearly
            (needed for the weights above 1 that :attr:`shape_bounds` allows).
        dtype: Floating dtype of the computation.
    """

    name = "anny"

    def __init__(
        self,
        local_changes: Sequence[str] = (),
        extrapolate_phenotypes: bool = True,
        dtype: torch.dtype = torch.float32,
    ):
        import anny
        import anny.paths

        cache = anny_cache_dir()
        cache.mkdir(parents=True, exist_ok=True)
        anny.paths.set_anny_cache_path(cache)
        local = list(local_changes) if local_changes else "none"
        log.info("loading Anny (cache %s)", cache)
        # "local-ref": deltas in world-aligned rest axes, so that a pose rotation vector
        # means the same in B for every joint (see pipeline.body.parts.POSE_JOINTS).
        self._anny = anny.Anny(
            skinning_method="lbs",
            local_changes=local,
            pose_parameterization="local-ref",
            extrapolate_phenotypes=extrapolate_phenotypes,
        ).to(dtype)
        self.dtype = dtype
        bones = list(self._anny.bone_labels)
        self._pose_bone_idx = torch.tensor([bones.index(_POSE_BONES[n]) for n in POSE_JOINTS])
        self._joint_bone_idx = torch.tensor([bones.index(_JOINT_BONES[n]) for n in JOINT_NAMES])
        self._identity = torch.eye(4, dtype=dtype).expand(1, len(bones), 4, 4)
        self.faces = self._anny.faces.numpy().astype(np.int64)
        self.local_shape_names = tuple(self._anny.local_change_labels)
        self.shape_names = PHENOTYPES
        if tuple(self._anny.phenotype_labels) != PHENOTYPES:
            raise RuntimeError(f"unexpected Anny phenotypes {self._anny.phenotype_labels}")

        idx = self._anny.vertex_bone_indices.numpy()
        weights = np.zeros((idx.shape[0], len(bones)))
        # add.at, not put: unused slots repeat an index with weight 0.
        np.add.at(weights, (np.arange(idx.shape[0])[:, None], idx), self._anny.vertex_bone_weights.double().numpy())
        parents = [int(p) for p in self._anny.bone_parents]
        self.part_labels = labels_from_skinning(weights, bone_parts(bones, parents, _PART_ROOTS))

    @property
    def mean_shape(self) -> torch.Tensor:
        return torch.tensor(_MEAN_PHENOTYPE, dtype=self.dtype)

    @property
    def shape_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.tensor(_PHENOTYPE_LO, dtype=self.dtype), torch.tensor(_PHENOTYPE_HI, dtype=self.dtype)

    def _posed_in_body_frame(
        self, pose: torch.Tensor, shape: torch.Tensor, local_shape: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B = pose.shape[0]
        deltas = self._identity.expand(B, -1, -1, -1).clone()
        deltas[:, self._pose_bone_idx, :3, :3] = roma.rotvec_to_rotmat(pose)
        out = self._anny(
            pose_parameters=deltas,
            phenotype_kwargs=shape,
            local_changes_kwargs=local_shape if self.local_shape_names else None,
        )
        joints = out["bone_poses"][:, self._joint_bone_idx, :3, 3]
        return out["vertices"], joints


@functools.cache
def shared_anny(local_changes: tuple[str, ...] = (), extrapolate_phenotypes: bool = True) -> AnnyBody:
    """One process-wide :class:`AnnyBody` per configuration (building one costs memory and time)."""
    return AnnyBody(local_changes=local_changes, extrapolate_phenotypes=extrapolate_phenotypes)
