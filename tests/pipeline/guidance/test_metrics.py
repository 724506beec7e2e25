"""The paper's error metrics on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.guidance import (
    GuidanceError,
    pose_errors,
    position_error,
    spin_error,
    thorax_from_sternal_probe,
    tilt_error,
    torso_rotation_error,
)


def rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def pose(R: np.ndarray, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_position_error():
    assert position_error([0, 0, 0], [0.03, 0.04, 0]) == pytest.approx(0.05)
    assert position_error([1, 2, 3], [1, 2, 3]) == 0.0


def test_tilt_error_is_the_angle_between_probe_normals():
    assert tilt_error(np.eye(3), rot("x", 30)) == pytest.approx(np.deg2rad(30))
    assert tilt_error(np.eye(3), rot("y", -50)) == pytest.approx(np.deg2rad(50))
    # A spin about the beam does not tilt; a flipped beam is 180°.
    assert tilt_error(np.eye(3), rot("z", 70)) == pytest.approx(0.0, abs=1e-7)
    assert tilt_error(np.eye(3), rot("x", 180)) == pytest.approx(np.pi)
    # Poses work as well as rotations.
    assert tilt_error(pose(np.eye(3)), pose(rot("x", 10), (1, 2, 3))) == pytest.approx(np.deg2rad(10))


def test_spin_error_projects_view_plane_normals_on_the_thoracic_plane():
    z = np.array([0.0, 0.0, 1.0])
    assert spin_error(np.eye(3), rot("z", 40), z) == pytest.approx(np.deg2rad(40))
    # Tilting about x leaves the view-plane normal x unchanged.
    assert spin_error(np.eye(3), rot("x", 35), z) == pytest.approx(0.0, abs=1e-7)
    # x_b = (1,1,1)/√3 projects onto (1,1,0)/√2: 45° from x_a = (1,0,0).
    x_b = np.array([1.0, 1.0, 1.0]) / np.sqrt(3)
    y_b = np.cross([0.0, 0.0, 1.0], x_b)
    y_b /= np.linalg.norm(y_b)
    R_b = np.stack([x_b, y_b, np.cross(x_b, y_b)], axis=1)
    assert spin_error(np.eye(3), R_b, z) == pytest.approx(np.deg2rad(45))
    # The plane's normal need not be unit length; on another plane the same pair spins differently.
    assert spin_error(np.eye(3), R_b, 5 * z) == pytest.approx(np.deg2rad(45))
    assert spin_error(np.eye(3), R_b, np.array([0.0, 1.0, 0.0])) == pytest.approx(np.deg2rad(45))


def test_spin_undefined_when_view_plane_normal_is_the_thoracic_normal():
    with pytest.raises(GuidanceError, match="undefined"):
        spin_error(np.eye(3), rot("z", 10), np.array([1.0, 0.0, 0.0]))
    with pytest.raises(GuidanceError):
        spin_error(np.eye(3), np.eye(3), np.zeros(3))


def test_torso_rotation_error():
    # Predicted thorax frame: a supine patient on a bed along world +x (x left = -y_W, y cranial = +x_W, z up).
    R_a = np.stack([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], axis=1)
    T_a = pose(R_a, (0.5, 0.1, 1.0))
    # Reference leaning 10° about the patient's left-right axis: tilt only.
    tilt, spin = torso_rotation_error(T_a, pose(R_a @ rot("x", 10)))
    assert tilt == pytest.approx(np.deg2rad(10)) and spin == pytest.approx(0.0, abs=1e-7)
    # Reference turned 7° about the chest normal: spin only.
    tilt, spin = torso_rotation_error(T_a, pose(R_a @ rot("z", 7)))
    assert tilt == pytest.approx(0.0, abs=1e-7) and spin == pytest.approx(np.deg2rad(7))
    # Rolled 20° about the long axis: the normal tilts 20°, and x tilts out of the plane but keeps its heading.
    tilt, spin = torso_rotation_error(T_a, pose(R_a @ rot("y", 20)))
    assert tilt == pytest.approx(np.deg2rad(20)) and spin == pytest.approx(0.0, abs=1e-7)


def test_sternal_probe_gives_the_thorax_frame():
    R_t = rot("xyz", [10, -20, 35])
    x, y, z = R_t.T
    # The operator's probe on the sternum: beam into the chest, marker cranial, so x_probe = y × z = -x.
    R_p = np.stack([np.cross(y, -z), y, -z], axis=1)
    T = thorax_from_sternal_probe(pose(R_p, (1, 2, 3)))
    np.testing.assert_allclose(T[:3, :3], R_t, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    assert torso_rotation_error(pose(R_t), T) == pytest.approx((0.0, 0.0), abs=1e-7)
    # Marker caudal: the in-plane axis flips, the same thorax comes back.
    R_p2 = np.stack([np.cross(-y, -z), -y, -z], axis=1)
    np.testing.assert_allclose(thorax_from_sternal_probe(pose(R_p2), marker="caudal")[:3, :3], R_t, atol=1e-12)
    with pytest.raises(GuidanceError):
        thorax_from_sternal_probe(pose(R_p), marker="sideways")


def test_pose_errors_bundle():
    T_a = pose(np.eye(3), (0, 0, 0))
    T_b = pose(rot("z", 30), (0.0, 0.03, 0.04))
    e = pose_errors(T_a, T_b, np.array([0.0, 0.0, 1.0]))
    assert (
        e.position == pytest.approx(0.05)
        and e.tilt == pytest.approx(0.0, abs=1e-7)
        and e.spin == pytest.approx(np.deg2rad(30))
    )
    j = e.to_json()
    assert j["e_pos_mm"] == pytest.approx(50.0) and j["e_spin_deg"] == pytest.approx(30.0)
    with pytest.raises(GuidanceError):
        pose_errors(np.eye(3), T_b, np.array([0.0, 0.0, 1.0]))
    with pytest.raises(GuidanceError):
        position_error([0, 0], [0, 0, 0])
    with pytest.raises(GuidanceError):
        tilt_error(np.eye(2), np.eye(3))


def test_a_matrix_that_is_not_a_rotation_is_refused_not_measured():
    """A mirrored or scaled frame has no tilt or spin; the errors would be numbers with no meaning."""
    with pytest.raises(GuidanceError, match="^R_b: not a rotation"):
        tilt_error(np.eye(3), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(GuidanceError, match="^T_thorax_a: not a rigid transform"):
        torso_rotation_error(pose(np.eye(3) * 1.1), pose(np.eye(3)))
    with pytest.raises(GuidanceError, match="^T_world_probe: not a rigid transform"):
        thorax_from_sternal_probe(pose(np.diag([-1.0, 1.0, 1.0])))
