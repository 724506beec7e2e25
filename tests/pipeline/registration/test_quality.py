"""The quality gate (SIMULATION captures): right fits pass, wrong ones are named."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.body import PosedBody, load_body_model
from pipeline.registration.face_cue import FaceSighting, HeadLandmarks
from pipeline.registration.posture_search import Hypothesis, SearchResult
from pipeline.registration.quality import _claimed_object, assess_quality
from pipeline.registration.scene_analysis import support_mask
from pipeline.registration.visibility import VisibilityTerms

pytestmark = pytest.mark.slow


def _moved(body: PosedBody, R: np.ndarray, t: np.ndarray, about: np.ndarray) -> PosedBody:
    return dataclasses.replace(
        body, vertices=(body.vertices - about) @ R.T + about + t, joints=(body.joints - about) @ R.T + about + t
    )


def _inputs(body_registrations, posture="supine"):
    case, reg = body_registrations[posture]
    pts = np.asarray(case.capture.pointcloud.points, np.float64)
    eligible = ~support_mask(pts, reg.support.plane)
    return case, reg, pts, case.capture.ray_origins(), eligible


@pytest.mark.parametrize("posture", ["supine", "left_lateral"])
def test_the_registration_of_a_simulated_patient_passes(body_registrations, posture):
    _, reg = body_registrations[posture]
    assert reg.quality is not None
    assert reg.quality.ok, reg.quality.reasons
    assert reg.quality.to_json()["reasons"] == []


def test_a_body_turned_head_to_foot_is_refused_by_name(body_registrations):
    case, reg, pts, origins, eligible = _inputs(body_registrations)
    centre = reg.body.vertices.mean(axis=0)
    turned = _moved(reg.body, Rotation.from_rotvec([0, 0, np.pi]).as_matrix(), np.zeros(3), centre)
    q = assess_quality(turned, pts, origins, reg.point_labels, eligible, reg.support, "supine")
    assert not q.ok
    assert q.visible_distance_mm > reg.quality.visible_distance_mm
    assert any("left and right" in r or "visible surface" in r for r in q.reasons)


def test_a_body_floating_above_the_bed_is_refused(body_registrations):
    case, reg, pts, origins, eligible = _inputs(body_registrations)
    lifted = _moved(reg.body, np.eye(3), np.array([0.0, 0.0, 0.25]), np.zeros(3))
    q = assess_quality(lifted, pts, origins, reg.point_labels, eligible, reg.support, "supine")
    assert not q.ok
    assert not q.support_plausible
    assert q.free_space_violation > reg.quality.free_space_violation


def test_a_body_fitted_onto_furniture_is_refused(body_registrations):
    case, reg, pts, origins, eligible = _inputs(body_registrations)
    # A cabinet beside the bed: points on the top and the sides of a 1.8 x 0.6 x 0.5 m box.
    rng = np.random.default_rng(0)
    size = np.array([1.8, 0.6, 0.5])
    box = rng.uniform(0, 1, (20000, 3)) * size
    face = rng.integers(0, 5, len(box))  # 0: top; 1-4: the four sides
    box[face == 0, 2] = size[2]
    box[face == 1, 0], box[face == 2, 0] = 0.0, size[0]
    box[face == 3, 1], box[face == 4, 1] = 0.0, size[1]
    box += [pts[:, 0].min(), pts[:, 1].max() + 1.0, 0.0]
    scene = np.vstack([pts, box])
    scene_origins = np.vstack([origins, np.broadcast_to(box.mean(axis=0) + [0, 0, 2.0], box.shape)])
    on_box = _moved(reg.body, np.eye(3), box.mean(axis=0) - reg.body.vertices.mean(axis=0) + [0, 0, 0.35], np.zeros(3))
    labels = np.concatenate([np.full(len(pts), -1), np.zeros(len(box), int) + 2])  # the fit claimed the box as torso
    q = assess_quality(on_box, scene, scene_origins, labels, np.ones(len(scene), bool), reg.support, "supine")
    assert not q.ok
    assert q.explained_fraction < 0.6 or q.scan_distance_mm > 25


def _search_with_faces(reg, eligible, faces):
    """The prior-free start's outcome as the gate reads it: the patient's points and the faces seen."""
    terms = VisibilityTerms(0.02, 0.015, 0.9, 0.02, 0.9, 0.1, 500)
    best = Hypothesis(reg.posture, np.zeros(3), reg.params, terms, refined=True)
    patient = np.flatnonzero(eligible & (reg.point_labels >= 0))
    head = HeadLandmarks.of(load_body_model(reg.body_model))
    return SearchResult(best, [best], reg.support, patient, float("inf"), faces=faces, head=head), head


def test_a_body_looking_away_from_the_face_seen_is_refused(body_registrations):
    case, reg, pts, origins, eligible = _inputs(body_registrations)
    probe, head = _search_with_faces(reg, eligible, [])
    centre, looks = head.face(reg.body.vertices)
    sensor = centre + 2.0 * looks
    toward = dataclasses.replace(probe, faces=[FaceSighting(centre + 0.08 * looks, looks, sensor)])
    q = assess_quality(reg.body, pts, origins, reg.point_labels, eligible, reg.support, "supine", toward)
    assert q.ok, q.reasons
    assert (q.faces_near_head, q.faces_disagreeing) == (1, 0)

    behind = centre - 0.08 * looks  # the back of the head, seen as a face looking away from the body's face
    away = dataclasses.replace(probe, faces=[FaceSighting(behind, -looks, centre - 2 * looks)])
    q = assess_quality(reg.body, pts, origins, reg.point_labels, eligible, reg.support, "supine", away)
    assert not q.ok
    assert (q.faces_near_head, q.faces_disagreeing) == (1, 1)
    assert any("front and back swapped" in r for r in q.reasons)
    assert q.to_json()["faces_disagreeing"] == 1


def test_without_the_prior_free_start_no_faces_are_measured(body_registrations):
    assert body_registrations["supine"][1].quality.faces_near_head is None


def test_a_body_fitted_to_an_object_off_the_capture_centre_is_refused_by_name(body_registrations):
    # The search fell back to a second person-sized object because the central one fitted worse:
    # a bystander, or a patient it could not fit. The fit itself may be good; the choice is not sure.
    case, reg, pts, origins, eligible = _inputs(body_registrations)
    central, _ = _search_with_faces(reg, eligible, [])
    q = assess_quality(reg.body, pts, origins, reg.point_labels, eligible, reg.support, "supine", central)
    assert q.ok, q.reasons
    assert not q.off_centre
    beside = dataclasses.replace(central, candidate=1)
    q = assess_quality(reg.body, pts, origins, reg.point_labels, eligible, reg.support, "supine", beside)
    assert not q.ok
    assert q.off_centre and q.to_json()["off_centre"] is True
    assert any("off the capture's centre" in r for r in q.reasons)


def test_a_prior_free_fit_seen_only_from_the_side_is_not_trusted(body_registrations):
    # From a profile a body and the same body turned around explain the points almost alike, so
    # the prior-free start's facing cannot be trusted there, however well the body fits.
    case, reg, pts, origins, eligible = _inputs(body_registrations)
    search, _ = _search_with_faces(reg, eligible, [])
    q = assess_quality(reg.body, pts, origins, reg.point_labels, eligible, reg.support, "supine", search)
    assert q.ok, q.reasons
    assert q.facing_view_deg < 60  # the simulated headset looked down onto the supine chest, obliquely

    body = reg.body
    left = body.joint("left_shoulder") - body.joint("right_shoulder")
    side_on = np.broadcast_to(body.joint("spine") + 2.0 * left / np.linalg.norm(left), origins.shape)
    q = assess_quality(body, pts, side_on, reg.point_labels, eligible, reg.support, "supine", search)
    assert q.facing_view_deg > 80
    assert not q.ok
    assert any("only from the side" in r for r in q.reasons)
    # A start from priors gets its facing from the views' mesh recovery: measured, not gated.
    q = assess_quality(body, pts, side_on, reg.point_labels, eligible, reg.support, "supine")
    assert not any("only from the side" in r for r in q.reasons)


def test_the_object_a_fit_claims_holds_all_its_points_and_none_of_furniture_apart(anny):
    # More points than the neighbourhood graph takes: the rest join the group of their nearest node.
    body = anny.posed(anny.default_params())
    on_body = body.trimesh().sample(30_000, seed=0)
    rng = np.random.default_rng(0)
    right_end = body.vertices[:, 0].max()
    chair = rng.uniform([0, 0, 0], [0.4, 0.4, 0.8], (15_000, 3)) + [right_end + 0.12, -0.2, -0.8]  # 12 cm beside
    pts = np.vstack([on_body, chair])
    labels = np.full(len(pts), -1)
    labels[: len(on_body) : 3] = 2  # a third of the body's points were labelled by the segmentation
    claimed = _claimed_object(pts, np.ones(len(pts), bool), labels, body)
    assert np.array_equal(claimed, np.arange(len(on_body)))
