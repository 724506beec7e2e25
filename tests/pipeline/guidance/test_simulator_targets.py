"""Probe targets on the simulator's ground-truth bodies (posed, rolled, varied phenotypes, arms
resting against the chest): on the skin, into the body, and by the guideline anchors."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh

from pipeline.anatomy.surface import TRUNK_PARTS
from pipeline.body import PART_INDEX
from pipeline.guidance import PLANES
from tests.pipeline.anatomy.sim_bodies import CASES, SimBody, case_id, sim_body
from tests.pipeline.guidance.anchors import DEG, check_guideline_anchors, contact, marker_to_landmark

OFFSET = 0.003  # place_probes' default contact offset (m), which the cached targets use


@pytest.fixture(scope="session", params=CASES, ids=case_id)
def sim(request) -> SimBody:
    """One simulator body with its skeleton and targets (built once per process, see sim_bodies)."""
    return sim_body(*request.param)


@functools.cache
def torso_skin(sim: SimBody) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The faces whose corners are all trunk (the chest and abdominal wall) and their outward normals."""
    faces = np.asarray(sim.body.faces)
    trunk = np.isin(sim.body.part_labels[faces], [PART_INDEX[p] for p in TRUNK_PARTS]).all(axis=1)
    mesh = trimesh.Trimesh(sim.body.vertices, faces[trunk], process=False)
    outward = 1.0 if sim.body.trimesh().volume >= 0 else -1.0
    return mesh, outward * np.asarray(mesh.face_normals)


def depth_under_trunk_skin(sim: SimBody, points: np.ndarray) -> np.ndarray:
    """(N,) signed depth (m) of W points under the trunk skin: distance to the nearest trunk face,
    positive on its inner side.

    Not ``trimesh.contains`` on the whole body: in the simulator an arm resting against the chest
    wall sinks into it (the supine left arm by up to 2.5 cm at the left phrenic point of seed
    1081530687), so the chest wall's skin there lies inside the arm and ray parity calls the points
    under it "outside"; for the same reason the arm's faces (even those at the trunk's border) are
    left out.
    """
    mesh, normals = torso_skin(sim)
    q, d, tri = trimesh.proximity.closest_point(mesh, points)
    side = np.einsum("ij,ij->i", q - points, normals[tri])
    return np.where(side >= 0, d, -d)


def test_every_plane_gets_a_target_on_the_skin_pushed_in_by_the_offset(sim):
    T = sim.targets
    assert tuple(T) == PLANES
    assert all(t.on_surface for t in T.values()), [p for p, t in T.items() if not t.on_surface]
    targets = list(T.values())
    skin = np.stack([contact(t, OFFSET) for t in targets])
    _, d_skin, _ = trimesh.proximity.closest_point(sim.body.trimesh(), skin)
    assert d_skin.max() < 0.001  # the contact point is on the skin
    depth = depth_under_trunk_skin(sim, np.stack([t.position for t in targets]))
    expected = np.array([OFFSET * -(t.beam @ t.surface_normal) for t in targets])
    assert np.abs(depth - expected).max() < 0.003, dict(zip(T, np.round(1e3 * (depth - expected), 2), strict=True))
    assert (depth > 0).all()


def test_beams_point_into_the_body(sim):
    for plane, t in sim.targets.items():
        n = t.surface_normal
        assert t.beam @ n < -0.05, plane  # beam enters the skin (SC4C: 15° to the wall, -0.26)
        # Going along the beam goes deeper under the trunk skin.
        step = 0.01
        d0, d1 = depth_under_trunk_skin(sim, np.stack([t.position, t.position + step * t.beam]))
        assert d1 - d0 > 0.5 * step * -(t.beam @ n), (plane, d0, d1)


def test_guideline_anchors(sim):
    check_guideline_anchors(sim.skeleton, sim.targets)


def test_targets_follow_the_patients_sides(sim):
    """Left-sided views lie on the patient's own left (B +x, after the simulator's roll), right on the right."""
    T, sk = sim.targets, sim.skeleton
    mid = sk.landmarks["sternal_angle"]
    for plane in ("plax", "a4c"):
        assert (T[plane].position - mid) @ sim.left > 0.01, plane
    for kind in ("ant_upper", "ant_lower", "lat", "cpa"):
        assert (T[f"lung_l_{kind}"].position - mid) @ sim.left > 0.05, kind
        assert (T[f"lung_r_{kind}"].position - mid) @ sim.left < -0.05, kind


@pytest.mark.parametrize("case", [c for c in CASES if c[0] == "supine"], ids=case_id)
def test_a4c_marker_points_toward_the_left_axilla(case):
    """The rule says "marker toward the left axilla"; it encodes 2 o'clock (rules.LEFT_AXILLA). On the
    probe face, that is within 45° of the direction to the skeleton's left axilla (14–38° on the
    supine simulator bodies of seeds 0..24, 23–38° on these)."""
    sim = sim_body(*case)
    assert marker_to_landmark(sim.targets["a4c"], sim.skeleton, "left_axilla") < 45 * DEG
