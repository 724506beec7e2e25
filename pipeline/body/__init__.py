"""Parametric human body models behind one differentiable interface.

``AnnyBody`` is the embedded default (its assets ship with the ``anny``
package); ``SmplxBody`` loads user-supplied SMPL-X files. Both pose a mesh in
the world frame W from :class:`BodyParams` and label every vertex with one of
:data:`PART_NAMES`.
"""

from pipeline.body.anny_body import AnnyBody, anny_cache_dir, shared_anny
from pipeline.body.model import (
    DEFAULT_POSE_PRIOR,
    BodyModel,
    BodyOutput,
    BodyParams,
    GaussianPosePrior,
    PosedBody,
    PosePrior,
)
from pipeline.body.parts import (
    COARSE_PARTS,
    JOINT_INDEX,
    JOINT_NAMES,
    PART_INDEX,
    PART_NAMES,
    POSE_INDEX,
    POSE_JOINTS,
    TORSO_PARTS,
)
from pipeline.body.smplx_body import SMPLX_DIR_VARIABLE, SmplxBody, find_smplx_file
from pipeline.errors import BodyModelError

BODY_MODELS = ("anny", "smplx")


def load_body_model(name: str = "anny", **options: object) -> BodyModel:
    """The body model called ``name`` (``"anny"`` shares one instance per process).

    Raises:
        BodyModelError: for an unknown name or missing SMPL-X files.
    """
    if name == "anny":
        return shared_anny(tuple(options.get("local_changes", ())))  # type: ignore[arg-type]
    if name == "smplx":
        return SmplxBody(**options)  # type: ignore[arg-type]
    raise BodyModelError(f"unknown body model {name!r}; choose one of {', '.join(BODY_MODELS)}")


__all__ = [
    "AnnyBody",
    "BODY_MODELS",
    "BodyModel",
    "BodyOutput",
    "BodyParams",
    "COARSE_PARTS",
    "DEFAULT_POSE_PRIOR",
    "GaussianPosePrior",
    "JOINT_INDEX",
    "JOINT_NAMES",
    "PART_INDEX",
    "PART_NAMES",
    "POSE_INDEX",
    "POSE_JOINTS",
    "PosePrior",
    "PosedBody",
    "SMPLX_DIR_VARIABLE",
    "SmplxBody",
    "TORSO_PARTS",
    "anny_cache_dir",
    "find_smplx_file",
    "load_body_model",
    "shared_anny",
]
