"""Faces in a coloured cloud (SIMULATION: a real face photograph textured onto simulated points)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.body import load_body_model
from pipeline.registration.config import SearchConfig
from pipeline.registration.face_cue import FaceSighting, HeadLandmarks, face_agreement, find_faces, splat
from pipeline.registration.posture_search import Hypothesis, _moved
from pipeline.registration.visibility import DepthView, VisibilityTerms

FACE = Path(__file__).parent / "data" / "face.png"
SENSOR = np.array([0.3, -0.2, 1.2])


def _textured_patch(
    image: np.ndarray, centre: np.ndarray, side: float, spacing: float = 0.002
) -> tuple[np.ndarray, np.ndarray]:
    """Points on a vertical square (normal along −y, toward the sensor) carrying ``image`` in its
    middle half, on a grey ground: (N,3) points, (N,3) uint8 RGB."""
    n = int(round(side / spacing))
    u, v = np.meshgrid(np.arange(n), np.arange(n))  # u: +x (image right), v: −z (image down)
    points = np.stack([u.ravel() * spacing - side / 2, np.zeros(n * n), side / 2 - v.ravel() * spacing], axis=1)
    colors = np.full((n * n, 3), 90, np.uint8)
    h, w = image.shape[:2]
    r, c = (v.ravel() - n // 4) * h // (n // 2), (u.ravel() - n // 4) * w // (n // 2)
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    colors[inside] = image[r[inside], c[inside]]
    return points + centre, colors


@pytest.fixture(scope="module")
def face() -> np.ndarray:
    bgr = cv2.imread(str(FACE))
    assert bgr is not None, f"{FACE} is missing"
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _seen(points: np.ndarray, colors: np.ndarray, origin: np.ndarray = SENSOR) -> list[FaceSighting]:
    return find_faces(points, colors, np.broadcast_to(origin, points.shape))


def test_a_face_looking_at_the_sensor_is_found_where_it_is(face):
    centre = SENSOR + [0.1, 2.0, -0.1]
    points, colors = _textured_patch(face, centre, 0.36)
    seen = _seen(points, colors)
    assert seen, "the cascade finds the face"
    toward = (SENSOR - centre) / np.linalg.norm(SENSOR - centre)
    for s in seen:
        assert np.linalg.norm(s.position - centre) < 0.04
        assert s.looks @ toward > 0.95
        np.testing.assert_allclose(s.origin, SENSOR, atol=1e-3)


@pytest.mark.parametrize("quarter_turns", [1, 2, 3])
def test_a_face_turned_in_the_image_is_found_too(face, quarter_turns):
    """A lying patient's face is sideways or upside down in the sensor's image."""
    centre = SENSOR + [0.0, 1.8, 0.0]
    points, colors = _textured_patch(np.rot90(face, quarter_turns).copy(), centre, 0.36)
    seen = _seen(points, colors)
    assert seen
    assert min(np.linalg.norm(s.position - centre) for s in seen) < 0.04


def test_a_cloud_without_a_face_has_no_sighting(face):
    centre = SENSOR + [0.0, 2.0, 0.0]
    points, _ = _textured_patch(face, centre, 0.36)
    noise = np.random.default_rng(0).integers(60, 200, (len(points), 3)).astype(np.uint8)
    assert _seen(points, noise) == []
    assert _seen(points, np.full_like(noise, 128)) == []
    assert find_faces(points[:0], noise[:0], np.zeros((0, 3))) == []


def test_a_face_sized_picture_of_no_person_is_rejected(face):
    """A face 0.8 m wide (a poster) is no patient's face."""
    centre = SENSOR + [0.0, 2.6, 0.0]
    points, colors = _textured_patch(face, centre, 1.6, spacing=0.006)
    assert _seen(points, colors) == []
    small, small_colors = _textured_patch(face, centre, 0.36)
    assert _seen(small, small_colors), "the same picture at a face's size is found"


def test_splat_draws_the_nearer_of_two_points_on_one_ray():
    view = DepthView.looking_at(np.zeros(3), np.array([0.0, 2.0, 0.0]))
    points = np.array([[0.0, 2.0, 0.0], [0.0, 1.0, 0.0]])
    colors = np.array([[255, 0, 0], [0, 255, 0]], np.uint8)
    image, index = splat(view, points, colors)
    pix, _ = view.project(points)
    assert pix[0].tolist() == pix[1].tolist()
    assert index[pix[1, 0], pix[1, 1]] == 1
    assert image[pix[1, 0], pix[1, 1]].tolist() == [0, 255, 0]


@pytest.fixture(scope="module")
def anny():
    return load_body_model("anny")


def test_the_rest_poses_face_looks_anterior(anny):
    head = HeadLandmarks.of(anny)
    centre, looks = head.face(anny.posed(anny.default_params()).vertices)
    assert looks @ np.array([0.0, -1.0, 0.0]) > 0.8, "B is LPS: anterior is −y"
    assert centre[2] > 0.4, "the head is cranial of the pelvis"


def test_a_face_seen_disagrees_with_the_body_turned_around(anny):
    head = HeadLandmarks.of(anny)
    params = anny.default_params()
    vertices = anny.posed(params).vertices
    centre, looks = head.face(vertices)
    seen = [FaceSighting(centre + 0.08 * looks, looks, centre + 2.0 * looks)]
    agreeing = face_agreement(seen, head, vertices)
    assert (agreeing.seen, agreeing.near, agreeing.disagreeing, agreeing.share) == (1, 1, 0, 0.0)

    turn = Rotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix()
    turned = anny.posed(_moved(params, turn, centre - turn @ centre)).vertices
    against = face_agreement(seen, head, turned)
    assert (against.near, against.disagreeing, against.share) == (1, 1, 1.0)

    far = [FaceSighting(centre + [0.0, 0.0, -1.0], looks, centre + 2.0 * looks)]
    assert face_agreement(far, head, turned).near == 0
    assert face_agreement([], head, turned).share == 0.0


def test_a_face_seen_from_the_side_says_nothing_about_the_facing(anny):
    head = HeadLandmarks.of(anny)
    vertices = anny.posed(anny.default_params()).vertices
    centre, _ = head.face(vertices)
    from_the_left = [FaceSighting(centre, np.array([1.0, 0.0, 0.0]), centre + [2.0, 0.0, 0.0])]
    assert face_agreement(from_the_left, head, vertices).disagreeing == 0


def test_a_start_against_the_faces_seen_costs_more(anny):
    terms = VisibilityTerms(0.02, 0.015, 0.9, 0.02, 0.9, 0.1, 500)
    params = anny.default_params()
    config = SearchConfig()
    plain = Hypothesis("supine", np.zeros(3), params, terms)
    against = Hypothesis("supine", np.zeros(3), params, terms, face=1.0)
    assert against.cost(config) - plain.cost(config) == pytest.approx(config.face_weight)
