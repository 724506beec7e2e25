"""Fine adjustment keeps the probe on the skin, its tilt and contact offset, and the expert's spin.

Most checks use a spherical "trunk" (a real PosedBody whose every vertex is upper torso): its
closest points and normals are known exactly, so the invariants are tested without slack. One
slow test repeats them on the demo's fitted body.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from console.adjust import (
    MAX_ADJUSTMENT_M,
    AdjustmentError,
    SkinAdjuster,
    displacement,
    skin_frame,
)
from pipeline.anatomy import body_surface
from pipeline.body import PART_INDEX, PosedBody
from pipeline.geometry import make_transform

RADIUS = 0.15
CENTRE = np.array([0.3, -0.1, 0.9])


@pytest.fixture(scope="module")
def ball() -> PosedBody:
    m = trimesh.creation.icosphere(subdivisions=6, radius=RADIUS)
    v = np.asarray(m.vertices) + CENTRE
    return PosedBody(v, np.asarray(m.faces), np.full(len(v), PART_INDEX["upper_torso"]), np.zeros((19, 3)))


def probe_on_ball(direction, tilt_deg: float, spin_deg: float, offset: float) -> np.ndarray:
    """A probe touching the ball at ``direction``, beam tilted from the inward normal, pressed ``offset`` in."""
    n = np.asarray(direction, float) / np.linalg.norm(direction)
    contact = CENTRE + RADIUS * n
    S = skin_frame(contact, n, [0.0, 0.0, 1.0])
    R_rel = Rotation.from_euler("zx", [spin_deg, tilt_deg], degrees=True).as_matrix()
    T = S.copy()
    T[:3, :3] = S[:3, :3] @ R_rel
    T[:3, 3] = contact + offset * T[:3, 2]
    return T


def angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_an_untouched_gizmo_gives_the_proposal_back(ball):
    proposal = probe_on_ball([0.3, -1.0, 0.8], tilt_deg=25, spin_deg=40, offset=0.003)
    adj = SkinAdjuster(ball, proposal)
    T, skin = adj.snap(adj.T_world_skin)
    np.testing.assert_allclose(T, proposal, atol=1e-9)
    np.testing.assert_allclose(skin, adj.T_world_skin, atol=1e-9)


def test_sliding_keeps_the_probe_on_the_skin_with_its_tilt_and_offset(ball):
    proposal = probe_on_ball([0.0, -1.0, 0.6], tilt_deg=30, spin_deg=-20, offset=0.004)
    adj = SkinAdjuster(ball, proposal)
    n0 = adj.T_world_skin[:3, 2]
    rng = np.random.default_rng(1)
    for _ in range(10):
        g = adj.T_world_skin.copy()
        # slide in the tangent plane, and lift or sink the gizmo off the skin: it comes back
        g[:3, 3] += adj.T_world_skin[:3, :2] @ rng.uniform(-0.04, 0.04, 2) + rng.uniform(-0.05, 0.05) * n0
        T, skin = adj.snap(g)
        radial = (skin[:3, 3] - CENTRE) / np.linalg.norm(skin[:3, 3] - CENTRE)
        assert np.linalg.norm(skin[:3, 3] - CENTRE) == pytest.approx(RADIUS, abs=2e-4), (
            "the skin frame sits on the skin"
        )
        # (the facets of the ball tilt the footprint-averaged normal by up to ~1°)
        assert angle(skin[:3, 2], -radial) < 1.0, "its +z is the inward normal"
        assert angle(T[:3, 2], -radial) == pytest.approx(30, abs=1.0), "the beam keeps its tilt to the normal"
        assert angle(T[:3, 2], skin[:3, 2]) == pytest.approx(angle(proposal[:3, 2], n0), abs=1e-6)
        depth = RADIUS - np.linalg.norm(T[:3, 3] - CENTRE)
        assert depth == pytest.approx(0.004 * np.cos(np.radians(30)), abs=1e-4), "pressed in as deep as the proposal"
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)


@pytest.mark.parametrize("spin", [-90.0, -15.0, 10.0, 60.0])
def test_turning_the_gizmo_spins_the_probe_about_the_normal(ball, spin):
    proposal = probe_on_ball([0.5, -1.0, 0.2], tilt_deg=0, spin_deg=0, offset=0.003)
    adj = SkinAdjuster(ball, proposal)
    T, _ = adj.snap(adj.spun(np.radians(spin)))
    # Spinning moves neither the probe nor its beam (beyond 0.1 mm and 0.2°: the facets).
    np.testing.assert_allclose(T[:3, 3], proposal[:3, 3], atol=1e-4)
    assert angle(T[:3, 2], proposal[:3, 2]) < 0.2
    m0, m1 = proposal[:3, 1], T[:3, 1]
    signed = np.degrees(np.arctan2(np.cross(m0, m1) @ proposal[:3, 2], m0 @ m1))
    assert signed == pytest.approx(spin, abs=0.05)
    d = displacement(proposal, T)
    assert d.distance < 1e-4 and np.degrees(d.angle) == pytest.approx(abs(spin), abs=0.05)


def test_gizmo_tilts_are_ignored_only_the_spin_counts(ball):
    proposal = probe_on_ball([0.0, -1.0, 0.0], tilt_deg=20, spin_deg=0, offset=0.003)
    adj = SkinAdjuster(ball, proposal)
    tilted = adj.T_world_skin @ make_transform(Rotation.from_euler("x", 35, degrees=True).as_matrix(), np.zeros(3))
    T, _ = adj.snap(tilted)
    np.testing.assert_allclose(T, proposal, atol=1e-9)


def test_the_displacement_limit_is_the_services():
    T = np.eye(4)
    far = make_transform(np.eye(3), [MAX_ADJUSTMENT_M + 0.001, 0, 0])
    near = make_transform(np.eye(3), [MAX_ADJUSTMENT_M - 0.001, 0, 0])
    assert not displacement(T, far).within_limit
    assert displacement(T, near).within_limit


def test_bad_poses_are_refused(ball):
    with pytest.raises(AdjustmentError, match="rigid"):
        SkinAdjuster(ball, np.diag([2.0, 1.0, 1.0, 1.0]))
    adj = SkinAdjuster(ball, probe_on_ball([0, -1, 0], 0, 0, 0.003))
    with pytest.raises(AdjustmentError, match="4x4"):
        adj.snap(np.eye(3))


@pytest.mark.slow
def test_adjusting_a_real_target_keeps_it_on_the_fitted_skin(registration):
    result, _ = registration
    surface = body_surface(result.body)
    rng = np.random.default_rng(0)
    for target in result.targets:
        adj = SkinAdjuster(result.body, target.T_world_probe)
        np.testing.assert_allclose(adj.snap(adj.T_world_skin)[0], target.T_world_probe, atol=1e-9)
        tilt0 = angle(target.T_world_probe[:3, 2], adj.T_world_skin[:3, 2])
        g = adj.spun(rng.uniform(-1, 1))
        g[:3, 3] += adj.T_world_skin[:3, :2] @ rng.uniform(-0.03, 0.03, 2)
        T, skin = adj.snap(g)
        _, dist = surface.closest(skin[:3, 3][None])
        assert dist[0] < 1e-6, f"{target.plane}: the contact point is on the skin"
        assert angle(T[:3, 2], skin[:3, 2]) == pytest.approx(tilt0, abs=1e-6), (
            f"{target.plane}: same tilt to the normal"
        )
        _, depth0 = surface.closest(target.T_world_probe[:3, 3][None])
        _, depth = surface.closest(T[:3, 3][None])
        assert depth[0] == pytest.approx(depth0[0], abs=1e-3), f"{target.plane}: pressed in as deep as the proposal"
