"""Small rigid-geometry helpers shared by the pipeline stages.

Conventions (see docs/conventions.md): metres and radians; ``T_a_b`` is a 4x4
homogeneous transform mapping points from frame b to frame a; rotations are
3x3 matrices or quaternions in wxyz order.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import PipgError

#: The one tolerance of :func:`check_rigid` and :func:`check_rotation`: the largest entry of
#: |RᵀR − I|, |det R − 1| and (for a 4x4) |last row − [0, 0, 0, 1]| a matrix may have.
#: Why 1e-4: poses arrive as JSON or text with a few decimals and as float32 products of
#: engines; 1e-4 accepts those roundings and still refuses any scale, shear or mirror a
#: person could make (a 1% scale is an error of 2e-2).
RIGID_TOL = 1e-4

#: Which check a matrix failed (:attr:`NotRigidError.defect`).
RigidDefect = Literal["numbers", "shape", "finite", "last_row", "rotation"]


class NotRigidError(PipgError, ValueError):
    """A matrix given as a rotation or a rigid transform is not one.

    One error type for every boundary (capture, data channel, HTTP, store, console),
    each of which converts it into its own error with the same message.

    Attributes:
        name: The field the matrix came from, as the message names it.
        defect: Which check failed, for callers that add advice (e.g. about left-handed frames).
    """

    def __init__(self, message: str, name: str, defect: RigidDefect):
        super().__init__(message)
        self.name = name
        self.defect = defect


def rotation_error(R: np.ndarray) -> float:
    """How far a (3,3) matrix is from a proper rotation: max |RᵀR − I| and |det − 1|."""
    R = np.asarray(R, dtype=np.float64)
    return float(max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0)))


def rotation_angle(R: np.ndarray) -> float:
    """The angle (rad, in [0, π]) of a (3,3) rotation: how far it turns anything, e.g. ``R_a.T @ R_b``."""
    R = np.asarray(R, dtype=np.float64)
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def _finite_matrix(value: Any, name: str, size: int) -> np.ndarray:
    """``value`` as a finite float64 (size,size) array, or :class:`NotRigidError` naming ``name``."""
    not_numeric = f"{name} is not numeric: it must be a {size}x{size} matrix of numbers"
    if isinstance(value, np.ndarray) and value.dtype.kind == "c":  # float64 would silently drop the imaginary part
        raise NotRigidError(f"{not_numeric}, got complex ones", name, "numbers")
    try:
        M = np.array(value, dtype=np.float64)  # a copy: the caller's array stays the caller's
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond float64
        raise NotRigidError(not_numeric, name, "numbers") from None
    if M.shape != (size, size):
        raise NotRigidError(f"{name} must be a {size}x{size} matrix, got shape {M.shape}", name, "shape")
    if not np.isfinite(M).all():
        bad = int(M.size - np.count_nonzero(np.isfinite(M)))
        raise NotRigidError(f"{name} has {bad} non-finite entries (NaN or inf)", name, "finite")
    return M


def _check_proper_rotation(R: np.ndarray, name: str, part: str) -> None:
    err = rotation_error(R)
    if err > RIGID_TOL:
        raise NotRigidError(
            f"{name}: {part} is not orthonormal with determinant +1, i.e. not a proper rotation "
            f"(error {err:.2g}, tolerance {RIGID_TOL:g})",
            name,
            "rotation",
        )


def check_rotation(R: Any, name: str) -> np.ndarray:
    """``R`` as a (3,3) float64 proper rotation (a new array), within :data:`RIGID_TOL`.

    Raises:
        NotRigidError: naming ``name`` and what is wrong (not numbers, shape, non-finite,
            not orthonormal with determinant +1).
    """
    R = _finite_matrix(R, name, 3)
    _check_proper_rotation(R, name, "not a rotation: it")
    return R


def check_rigid(T: Any, name: str) -> np.ndarray:
    """``T`` as a (4,4) float64 rigid transform (a new array), within :data:`RIGID_TOL`.

    Rigid: a proper rotation (orthonormal, determinant +1: no scale, shear or mirror) and
    a last row of [0, 0, 0, 1]. Every place that accepts a pose checks it here, so they
    agree on what a pose is and say the same thing when it is not one.

    Raises:
        NotRigidError: naming ``name`` and what is wrong (not numbers, shape, non-finite,
            last row, rotation part).
    """
    T = _finite_matrix(T, name, 4)
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOL:
        message = f"{name}: not a rigid transform: last row must be [0, 0, 0, 1], got {T[3].tolist()}"
        raise NotRigidError(message, name, "last_row")
    _check_proper_rotation(T[:3, :3], name, "not a rigid transform: its rotation part")
    return T


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4,4) homogeneous transform from a (3,3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4,4) transform, without a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4,4) transform to (N,3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def transform_directions(T: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Rotate (N,3) directions (normals, axes) by the rotation part of T."""
    return directions @ T[:3, :3].T


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """Unit vectors along ``axis``; zero vectors stay zero."""
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v, dtype=np.float64), where=n > 0)


def matrix_to_wxyz(R: np.ndarray) -> np.ndarray:
    """(3,3) rotation to a (4,) unit quaternion in wxyz order (viser's order)."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def wxyz_to_matrix(wxyz: np.ndarray) -> np.ndarray:
    """(4,) wxyz quaternion to a (3,3) rotation matrix."""
    w, x, y, z = wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def look_at(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """``T_world_camera`` of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = normalize(np.asarray(target, float) - np.asarray(eye, float))
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along `up`
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = normalize(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Closest rotation matrix (SVD projection) to a near-rotation."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt
