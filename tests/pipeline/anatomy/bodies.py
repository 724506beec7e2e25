"""Anny bodies placed on a bed in each posture, for the anatomy and guidance tests.

The bed runs along world +x with the head toward +x; R_world_body's columns are
the images of the body axes (B: x left, y posterior, z cranial).
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.body import BodyModel, PosedBody

#: R_world_body per posture (columns: x_B, y_B, z_B in W).
POSTURE_ROTATIONS: dict[str, np.ndarray] = {
    "supine": np.array([(0, -1, 0), (0, 0, -1), (1, 0, 0)], dtype=float).T,
    "left_lateral": np.array([(0, 0, -1), (0, 1, 0), (1, 0, 0)], dtype=float).T,
    "right_lateral": np.array([(0, 0, 1), (0, -1, 0), (1, 0, 0)], dtype=float).T,
}
TRANSLATION = np.array([0.4, -0.1, 0.85])


def posed(body: BodyModel, posture: str = "supine", **shape: float) -> tuple[PosedBody, np.ndarray]:
    """A posed body and its (4,4) T_world_body; ``shape`` overrides Anny phenotype coefficients."""
    p = body.default_params()
    for k, v in shape.items():
        p.shape[0, body.shape_names.index(k)] = v
    R = POSTURE_ROTATIONS[posture]
    p = p.with_transform(
        torch.tensor(R, dtype=p.shape.dtype)[None], torch.tensor(TRANSLATION, dtype=p.shape.dtype)[None]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, TRANSLATION
    return body.posed(p), T


def stature(body: PosedBody, T_world_body: np.ndarray) -> float:
    """Extent (m) of the body along its cranial axis (the standing height of Anny's rest pose)."""
    z = (body.vertices - T_world_body[:3, 3]) @ T_world_body[:3, 2]
    return float(np.ptp(z))
