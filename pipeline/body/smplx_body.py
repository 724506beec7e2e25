"""SMPL-X through the ``smplx`` package, from user-supplied model files.

SMPL-X's model files are not redistributable: each user registers at
https://smpl-x.is.tue.mpg.de, accepts the licence and downloads them. PIPG
finds them in the directory given by the ``model_dir`` argument or the
``PIPG_SMPLX_DIR`` environment variable (``SMPLX_NEUTRAL.npz``, also accepted
under a ``smplx/`` subfolder or as ``.pkl``).

SMPL-X's native frame is x left, y up, z anterior; it is rotated into the
canonical frame B (x left, y posterior, z cranial) with the pelvis at the origin.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from pipeline.body.model import BodyModel
from pipeline.body.parts import JOINT_NAMES, POSE_JOINTS, bone_parts, labels_from_skinning
from pipeline.errors import BodyModelError

SMPLX_DIR_VARIABLE = "PIPG_SMPLX_DIR"
SMPLX_URL = "https://smpl-x.is.tue.mpg.de"

# fmt: off
#: SMPL-X's 55 joints (body 0-21, jaw, eyes, 15 per hand).
SMPLX_JOINTS: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye", "right_eye",
    *(f"left_hand_{i}" for i in range(15)),
    *(f"right_hand_{i}" for i in range(15)),
)
# fmt: on
_POSE_JOINTS = {
    "spine_lower": "spine1",
    "spine_middle": "spine2",
    "spine_upper": "spine3",
    "neck": "neck",
    "head": "head",
    "left_collar": "left_collar",
    "right_collar": "right_collar",
    "left_shoulder": "left_shoulder",
    "right_shoulder": "right_shoulder",
    "left_elbow": "left_elbow",
    "right_elbow": "right_elbow",
    "left_wrist": "left_wrist",
    "right_wrist": "right_wrist",
    "left_hip": "left_hip",
    "right_hip": "right_hip",
    "left_knee": "left_knee",
    "right_knee": "right_knee",
    "left_ankle": "left_ankle",
    "right_ankle": "right_ankle",
}
_CANONICAL_JOINTS = {**{n: n for n in JOINT_NAMES}, "spine": "spine2", "thorax": "spine3"}
_PART_ROOTS = {
    "pelvis": "lower_torso",
    "spine2": "upper_torso",
    "neck": "neck",
    "head": "head",
    "left_shoulder": "left_upper_arm",
    "right_shoulder": "right_upper_arm",
    "left_elbow": "left_forearm",
    "right_elbow": "right_forearm",
    "left_wrist": "left_hand",
    "right_wrist": "right_hand",
    "left_hip": "left_thigh",
    "right_hip": "right_thigh",
    "left_knee": "left_calf",
    "right_knee": "right_calf",
    "left_ankle": "left_foot",
    "right_ankle": "right_foot",
}
# Rows: B axes in SMPL-X native coordinates (B = R_BN · native).
_R_BN = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def find_smplx_file(model_dir: str | os.PathLike[str] | None, gender: str = "neutral") -> Path:
    """Locate the SMPL-X model file, or raise a :class:`BodyModelError` that says how to get it."""
    where = model_dir or os.environ.get(SMPLX_DIR_VARIABLE)
    how = (
        f"SMPL-X model files need a licence registration at {SMPLX_URL}; download them and set "
        f"{SMPLX_DIR_VARIABLE} to the folder holding SMPLX_{gender.upper()}.npz"
    )
    if not where:
        raise BodyModelError(f"SMPL-X is not configured: {SMPLX_DIR_VARIABLE} is not set. {how}.")
    root = Path(where)
    names = [f"SMPLX_{gender.upper()}.npz", f"SMPLX_{gender.upper()}.pkl"]
    candidates = [root / n for n in names] + [root / "smplx" / n for n in names]
    if root.is_file():
        candidates.insert(0, root)
    for c in candidates:
        if c.is_file():
            return c
    raise BodyModelError(f"no SMPL-X model file found in {root} (looked for {', '.join(names)}). {how}.")


class SmplxBody(BodyModel):
    """SMPL-X behind the :class:`BodyModel` interface.

    Args:
        model_dir: Folder (or file) of the SMPL-X model; defaults to ``$PIPG_SMPLX_DIR``.
        gender: ``"neutral"``, ``"male"`` or ``"female"``.
        num_betas: Number of shape coefficients to fit.
        dtype: Floating dtype of the computation.
    """

    name = "smplx"

    def __init__(
        self,
        model_dir: str | os.PathLike[str] | None = None,
        gender: str = "neutral",
        num_betas: int = 10,
        dtype: torch.dtype = torch.float32,
    ):
        import smplx

        path = find_smplx_file(model_dir, gender)
        try:
            model = smplx.SMPLX(
                str(path),
                ext=path.suffix[1:],
                gender=gender,
                num_betas=num_betas,
                use_pca=False,
                flat_hand_mean=True,
                dtype=dtype,
            )
        except Exception as e:  # the smplx loader raises whatever numpy/pickle raise
            raise BodyModelError(f"{path}: not a usable SMPL-X model file ({type(e).__name__}: {e})") from None
        n_joints = model.J_regressor.shape[0]
        if n_joints != len(SMPLX_JOINTS):
            raise BodyModelError(f"{path}: expected {len(SMPLX_JOINTS)} joints, the file has {n_joints}")
        self.dtype = dtype
        self._model = model
        self._betas = model.num_betas
        self.shape_names = tuple(f"beta{i}" for i in range(self._betas))
        self.local_shape_names = ()
        self.faces = np.asarray(model.faces, dtype=np.int64)
        self._pose_idx = torch.tensor([SMPLX_JOINTS.index(_POSE_JOINTS[n]) for n in POSE_JOINTS])
        self._joint_idx = torch.tensor([SMPLX_JOINTS.index(_CANONICAL_JOINTS[n]) for n in JOINT_NAMES])
        parents = [int(p) for p in model.parents]
        weights = model.lbs_weights.double().numpy()
        self.part_labels = labels_from_skinning(weights, bone_parts(SMPLX_JOINTS, parents, _PART_ROOTS))
        self._R_BN = _R_BN.to(dtype)

    @property
    def mean_shape(self) -> torch.Tensor:
        return torch.zeros(self._betas, dtype=self.dtype)

    @property
    def shape_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.full((self._betas,), -3.0, dtype=self.dtype), torch.full((self._betas,), 3.0, dtype=self.dtype)

    def shape_penalty(self, shape: torch.Tensor) -> torch.Tensor:
        """‖β‖² (betas are unit-variance PCA coefficients) plus the bounds wall."""
        return shape.square().sum(-1) + self.bounds_wall(shape)

    def _posed_in_body_frame(
        self, pose: torch.Tensor, shape: torch.Tensor, local_shape: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        from smplx.lbs import lbs

        m = self._model
        B = pose.shape[0]
        full = torch.zeros(B, len(SMPLX_JOINTS), 3, dtype=self.dtype)
        # Axis-angles rotate as vectors: B-frame axes -> native axes.
        full = full.index_copy(1, self._pose_idx, pose @ self._R_BN)
        v, j = lbs(
            shape,
            full.reshape(B, -1),
            m.v_template,
            m.shapedirs,
            m.posedirs,
            m.J_regressor,
            m.parents,
            m.lbs_weights,
        )
        origin = j[:, :1]
        R = self._R_BN.T
        return (v - origin) @ R, (j[:, self._joint_idx] - origin) @ R
