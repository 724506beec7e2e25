"""The prior-free start on cloud-only captures (SIMULATION): posture, facing and the patient among clutter."""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np
import pytest

from pipeline.body import JOINT_NAMES, load_body_model
from pipeline.capture import Capture
from pipeline.postures import classify_posture
from pipeline.registration.config import SearchConfig
from pipeline.registration.posture_search import _turned_around, search_posture
from pipeline.synthetic.generate import preset, synthesize
from pipeline.synthetic.scene import OBJECT_INDEX, SceneConfig

pytestmark = pytest.mark.slow

#: (posture, seed, scene): a lying patient among clutter, a seated one beside a bystander,
#: one standing in an empty room.
CASES = {
    "supine": ("supine", 4, SceneConfig(clutter=("table", "monitor", "person"))),
    "seated": ("seated", 3, SceneConfig(clutter=("person", "table"))),
    "standing": ("standing", 1, SceneConfig(bed=False)),
}


def _cloud_only(capture: Capture) -> Capture:
    """The capture as a depth-only sensor would send it: no views, no priors, no hint; sensor origins kept."""
    return dataclasses.replace(capture, views=(), priors=(), posture_hint=None)


@pytest.fixture(scope="module")
def searches():
    body = load_body_model("anny")
    out = {}
    for name, (posture, seed, scene) in CASES.items():
        case = synthesize(replace(preset("small", posture=posture, seed=seed), scene=scene))
        capture = _cloud_only(case.capture)
        pts = np.asarray(capture.pointcloud.points, np.float64)
        out[name] = (case, body, search_posture(body, pts, capture.ray_origins(), np.random.default_rng(0)))
    return out


def _axes(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    j = dict(zip(JOINT_NAMES, joints))
    cranial = j["thorax"] - j["pelvis"]
    cranial /= np.linalg.norm(cranial)
    left = j["left_hip"] - j["right_hip"]
    anterior = np.cross(left, cranial)
    return cranial, anterior / np.linalg.norm(anterior)


@pytest.mark.parametrize("name", CASES)
def test_the_start_has_the_patients_posture_and_facing(searches, name):
    case, body, result = searches[name]
    start = body.posed(result.best.params)
    up = result.support.up
    assert classify_posture(dict(zip(JOINT_NAMES, start.joints)), up) == CASES[name][0]
    cranial, anterior = _axes(start.joints)
    true_cranial, true_anterior = _axes(case.scene.body.joints)
    assert np.degrees(np.arccos(np.clip(cranial @ true_cranial, -1, 1))) < 35
    assert np.degrees(np.arccos(np.clip(anterior @ true_anterior, -1, 1))) < 60, "facing the right way"


@pytest.mark.parametrize("name", CASES)
def test_the_patient_is_found_among_clutter_and_bystanders(searches, name):
    case, _, result = searches[name]
    objects = case.point_objects[result.patient]
    assert np.mean(objects == OBJECT_INDEX["patient"]) > 0.8
    assert np.mean(objects == OBJECT_INDEX["person"]) < 0.05, "not the bystander"


def test_the_pillow_under_a_supine_head_is_taken_out_of_the_patient(searches):
    # It touches the head and joins the cluster: a quarter of the patient's points, pulling the start
    # towards the head end. Taken out, the bed's share of the patient is what the mattress' edge adds.
    case, _, result = searches["supine"]
    assert result.bedding is not None
    assert any("pillow" in note for note in result.notes)
    points = np.asarray(case.capture.pointcloud.points, np.float64)
    on_bed = case.point_objects == OBJECT_INDEX["bed"]
    held = result.bedding.contains(points)
    assert np.mean(held[on_bed & (points[:, 2] > result.support.plane.offset + 0.03)]) > 0.8, "the pillow's points"
    assert np.mean(held[case.point_objects == OBJECT_INDEX["patient"]]) < 0.03, "hardly any of the patient's"
    assert np.mean(case.point_objects[result.patient] == OBJECT_INDEX["bed"]) < 0.05
    for name in ("seated", "standing"):
        assert searches[name][2].bedding is None, f"no bedding for a {name} patient"


def test_runner_up_of_another_facing_scores_worse(searches):
    _, _, result = searches["supine"]
    assert result.margin > 0.0
    assert result.hypotheses[0] is result.best and result.best.refined


def test_a_second_person_beside_the_patient_is_not_fitted(searches):
    """Two person-sized objects both fit a body; the one the capture centres on is the patient.

    Seen on real scans: the person holding the sensor, seated beside a standing patient, fitted
    better than the patient and was registered instead.
    """
    case, body, _ = searches["standing"]
    capture = _cloud_only(case.capture)
    pts = np.asarray(capture.pointcloud.points, np.float64)
    origins = capture.ray_origins()
    on_patient = np.flatnonzero(case.point_objects == OBJECT_INDEX["patient"])
    rng = np.random.default_rng(1)
    bystander = rng.choice(on_patient, int(0.8 * len(on_patient)), replace=False)  # smaller: partly seen
    shift = np.array([1.3, 0.0, 0.0])
    both = np.vstack([pts, pts[bystander] + shift])
    result = search_posture(body, both, np.vstack([origins, origins[bystander]]), np.random.default_rng(0))
    fitted = both[result.patient]
    assert np.mean(np.isin(result.patient, on_patient)) > 0.8, "the patient's own points"
    assert abs(np.median(fitted[:, 0]) - np.median(pts[on_patient, 0])) < 0.2


@pytest.mark.parametrize("name", CASES)
def test_the_start_turned_around_was_refined_alike_and_fits_worse(searches, name):
    # The facing check: with the start facing the right way (above), the same body with front and
    # back swapped, refined alike, must cost more, and the cheaper of the two is the one kept.
    _, _, result = searches[name]
    assert result.facing is not None
    assert result.best.cost(SearchConfig()) == pytest.approx(min(result.facing))
    assert max(result.facing) > min(result.facing) + 0.002


def test_turning_around_swaps_front_and_back_in_place():
    body = load_body_model("anny")
    params = body.default_params()
    once = _turned_around(body, params)
    twice = _turned_around(body, once)
    a, b = body.posed(params), body.posed(once)
    np.testing.assert_allclose(b.vertices.mean(axis=0), a.vertices.mean(axis=0), atol=1e-5)
    R0, R1 = params.R_world_body()[0].double().numpy(), once.R_world_body()[0].double().numpy()
    np.testing.assert_allclose(R1[:, 2], R0[:, 2], atol=1e-6)  # the same cranial axis
    np.testing.assert_allclose(R1[:, 1], -R0[:, 1], atol=1e-6)  # anterior and posterior swapped
    np.testing.assert_allclose(body.posed(twice).vertices, a.vertices, atol=1e-5)
