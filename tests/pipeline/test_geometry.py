"""The one rigid-transform check every pose boundary uses (pipeline.geometry.check_rigid)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import PipgError
from pipeline.geometry import RIGID_TOL, NotRigidError, check_rigid, check_rotation, make_transform, rotation_angle

RNG = np.random.default_rng(17)
#: Random proper rotations composed with random translations (metres): all rigid.
POSES = [make_transform(R, RNG.uniform(-3, 3, 3)) for R in Rotation.random(20, random_state=5).as_matrix()]


@pytest.mark.parametrize("T", POSES)
def test_a_rotation_composed_with_a_translation_is_rigid(T):
    out = check_rigid(T.tolist(), "T_world_probe")
    np.testing.assert_array_equal(out, T)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(check_rotation(T[:3, :3], "R"), T[:3, :3])


def test_the_result_is_a_copy():
    T = POSES[0].copy()
    check_rigid(T, "T")[0, 3] = 99.0
    np.testing.assert_array_equal(T, POSES[0])


def test_float32_and_rounded_poses_pass_within_the_tolerance():
    T = POSES[1]
    check_rigid(T.astype(np.float32), "T")
    check_rigid(np.round(T, 6), "T")


def _bad(T: np.ndarray) -> dict[str, np.ndarray]:
    shear = np.eye(4)
    shear[0, 1] = 0.05
    return {
        "reflection": T @ np.diag([1.0, 1.0, -1.0, 1.0]),  # a left-handed frame, e.g. unconverted Unity
        "scaled": T @ np.diag([1.01, 1.01, 1.01, 1.0]),
        "sheared": T @ shear,
        "projective": T + np.array([[0, 0, 0, 0]] * 3 + [[0, 0, 0.01, 0]]),
    }


@pytest.mark.parametrize("T", POSES[:5])
@pytest.mark.parametrize("kind", ["reflection", "scaled", "sheared", "projective"])
def test_reflections_scales_shears_and_projections_are_refused(T, kind):
    with pytest.raises(NotRigidError, match=r"^T_world_probe: not a rigid transform") as e:
        check_rigid(_bad(T)[kind], "T_world_probe")
    assert e.value.name == "T_world_probe"
    assert e.value.defect == ("last_row" if kind == "projective" else "rotation")


def test_a_reflection_is_not_a_rotation():
    with pytest.raises(NotRigidError, match=r"^R_a: not a rotation: it is not orthonormal with determinant \+1"):
        check_rotation(np.diag([1.0, 1.0, -1.0]), "R_a")


def test_just_inside_and_just_outside_the_tolerance():
    R = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    # A scale s = 1 + e has |det − 1| ≈ 3e, the largest of the errors.
    check_rigid(make_transform(R * (1 + 0.3 * RIGID_TOL), [1, 2, 3]), "T")  # 0.9 of the tolerance
    with pytest.raises(NotRigidError):
        check_rigid(make_transform(R * (1 + 0.4 * RIGID_TOL), [1, 2, 3]), "T")  # 1.2 of it


@pytest.mark.parametrize(
    "value, defect, message",
    [
        (np.eye(3), "shape", r"^view '1': T_world_camera must be a 4x4 matrix, got shape \(3, 3\)$"),
        (np.eye(4)[:3].tolist(), "shape", r"got shape \(3, 4\)"),
        ([[1, 2], [3]], "numbers", "^view '1': T_world_camera is not numeric"),
        ([["a"] * 4] * 4, "numbers", "4x4 matrix of numbers"),
        (None, "shape", r"got shape \(\)"),
        ([[10**400] * 4] * 4, "numbers", "is not numeric"),  # a JSON integer beyond float64
        (np.eye(4) * (1 + 0j), "numbers", "got complex ones"),
        (np.where(np.eye(4) > 0, np.nan, 0.0), "finite", r"^view '1': T_world_camera has 4 non-finite entries"),
        (np.full((4, 4), np.inf), "finite", "16 non-finite"),
    ],
)
def test_non_numeric_wrong_shaped_and_non_finite_matrices_name_the_field(value, defect, message):
    with pytest.raises(NotRigidError, match=message) as e:
        check_rigid(value, "view '1': T_world_camera")
    assert e.value.defect == defect


def test_the_error_is_a_value_error_and_a_pipg_error():
    """Callers that caught ValueError keep working; the CLI prints it as a message, not a traceback."""
    with pytest.raises(ValueError):
        check_rigid(np.eye(3), "T")
    with pytest.raises(PipgError):
        check_rigid(np.eye(3), "T")


def test_a_rotations_angle_is_how_far_it_turns():
    for theta in (0.0, 0.3, 2.0, np.pi):
        R = Rotation.from_rotvec(theta * np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])).as_matrix()
        assert rotation_angle(R) == pytest.approx(theta, abs=1e-6)
        assert rotation_angle(R.T @ R) == pytest.approx(0.0, abs=1e-6)
