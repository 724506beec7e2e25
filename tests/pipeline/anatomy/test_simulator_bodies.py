"""The skeleton fit on the simulator's ground-truth bodies (posed, rolled, varied phenotypes), not
only on rigidly re-posed rest poses: anatomical order, sides and the thorax frame against the
body's own posture, and the lateral bodies that the fit failed on before d03a911."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.anatomy import ICS_SPACES, LINES, SIDES, ics_name
from tests.pipeline.anatomy.sim_bodies import CASES, REGRESSION_SEEDS, SimBody, case_id, gt_body, sim_body

UP = np.array([0.0, 0.0, 1.0])  # W +z, opposite to gravity: the bed normal (docs/conventions.md)
BED_AXIS = np.array([1.0, 0.0, 0.0])  # the bed runs along W +x, head end at +x


@pytest.fixture(scope="session", params=CASES, ids=case_id)
def sim(request) -> SimBody:
    """One simulator body with its skeleton and targets (built once per process, see sim_bodies)."""
    return sim_body(*request.param)


def roll_about_bed_axis(v: np.ndarray) -> float:
    """Angle (deg) of ``v``'s transverse component from W +z, right-handed about the bed axis W +x."""
    return float(np.degrees(np.arctan2(np.cross(UP, v) @ BED_AXIS, v @ UP)))


def test_the_fast_builder_gives_synthesizes_body_and_guidance():
    """gt_body is ``synthesize(...).scene.body``; ``ground_truth_guidance`` gives the same skeleton and targets."""
    from pipeline.synthetic.generate import preset, synthesize

    posture, seed = "left_lateral", REGRESSION_SEEDS[0]
    case = synthesize(preset("small", posture=posture, seed=seed))
    body, R = gt_body(posture, seed)
    np.testing.assert_array_equal(case.scene.body.vertices, body.vertices)
    np.testing.assert_array_equal(case.scene.body.joints, body.joints)
    np.testing.assert_array_equal(case.scene.body_params.R_world_body()[0].double().numpy(), R)
    skeleton, targets = case.ground_truth_guidance()
    mine = sim_body(posture, seed)
    assert set(skeleton.landmarks) == set(mine.skeleton.landmarks)
    for k, v in skeleton.landmarks.items():
        np.testing.assert_allclose(v, mine.skeleton.landmarks[k], atol=1e-12)
    assert [t.plane for t in targets] == list(mine.targets)
    for t in targets:
        np.testing.assert_allclose(t.T_world_probe, mine.targets[t.plane].T_world_probe, atol=1e-12)


@pytest.mark.parametrize("posture", ["left_lateral", "right_lateral"])
@pytest.mark.parametrize("seed", REGRESSION_SEEDS)
def test_lateral_bodies_that_failed_before_d03a911(posture, seed):
    """Tightly curved midline skin (breasts falling to the side) folded the sternum's offset curve
    back up: "the fitted sternum does not run caudally from the jugular notch" (AnatomyError)."""
    sim = sim_body(posture, seed)  # raises AnatomyError on a fit failure
    sk, m = sim.skeleton, sim.skeleton.measurements
    levels = sk.lines["sternum"] @ sim.cranial
    # Notch to tip, caudally along the body's own axis (the fit's axis is a few degrees off it: a
    # sub-millimetre rise between two points 7 mm apart is that tilt, not a fold).
    assert (np.diff(levels) < 0.001).all(), np.diff(levels)
    L = sk.landmarks
    chord = np.linalg.norm(L["xiphisternal_joint"] - L["jugular_notch"])
    assert chord > 0.85 * (m["manubrium_length"] + m["sternal_body_length"])
    assert (L["jugular_notch"] - L["xiphoid"]) @ sim.cranial > 0.7 * m["sternum_length"]


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_manubrium_is_as_long_as_it_should_be(case):
    """The manubrium is nearly straight: its chord is close to the length the fit lays it out with.

    On three lateral bodies the offset curve under tightly curved skin used to begin with a purely
    posterior step at the notch that was counted as bone, leaving the sternal angle ~10 mm high.
    """
    sk = sim_body(*case).skeleton
    L = sk.landmarks
    chord = np.linalg.norm(L["sternal_angle"] - L["jugular_notch"])
    assert chord > 0.9 * sk.measurements["manubrium_length"], (chord, sk.measurements["manubrium_length"])


def test_landmarks_in_anatomical_order(sim):
    """Along the body's own cranial axis (not the skeleton's): notch > sternal angle > xiphoid, ICS downward."""
    L, up = sim.skeleton.landmarks, sim.cranial

    def level(name):
        return float(L[name] @ up)

    chain = ["jugular_notch", "sternal_angle", "xiphisternal_joint", "xiphoid", "subxiphoid"]
    levels = [level(n) for n in chain]
    assert all(a > b + 0.01 for a, b in zip(levels, levels[1:], strict=False)), dict(zip(chain, levels, strict=True))
    for side in SIDES:
        for line in LINES:
            lv = [level(ics_name(k, side, line)) for k in ICS_SPACES]
            assert all(a > b for a, b in zip(lv, lv[1:], strict=False)), (side, line, lv)
        assert level(ics_name(2, side, "sternal_border")) < level("sternal_angle")
    lv = [level(f"t{k}") for k in range(1, 13)]
    assert all(a > b for a, b in zip(lv, lv[1:], strict=False)), lv


def test_patient_left_is_on_the_left(sim):
    sk, left = sim.skeleton, sim.left
    L = sk.landmarks
    for line in LINES:
        for k in ICS_SPACES:
            lt, rt = L[ics_name(k, "left", line)], L[ics_name(k, "right", line)]
            assert (lt - rt) @ left > 0.02, (line, k)
            assert sk.to_thorax(lt)[0] > 0 > sk.to_thorax(rt)[0], (line, k)
    assert (L["pmi"] - L["sternal_angle"]) @ left > 0.04
    assert (L["left_shoulder"] - L["right_shoulder"]) @ left > 0.2
    assert (L["left_axilla"] - L["right_axilla"]) @ left > 0.12
    assert sk.left @ left > np.cos(np.deg2rad(10))


def test_thorax_frame_follows_the_roll(sim):
    """Supine: the chest faces up; lateral: sideways, by the body's (randomly rolled) orientation."""
    sk = sim.skeleton
    anterior = sk.anterior
    body_roll = roll_about_bed_axis(-sim.posterior)
    thorax_roll = roll_about_bed_axis(anterior)
    assert thorax_roll == pytest.approx(body_roll, abs=10.0)
    # The sternum leans back from the trunk axis (10–35°), which tilts the anterior axis cranially.
    assert sk.cranial @ BED_AXIS > 0.8
    if sim.posture == "supine":
        assert abs(thorax_roll) < 15.0
        assert anterior @ UP > np.cos(np.deg2rad(45))
        assert abs(sk.left @ UP) < np.sin(np.deg2rad(15))
    else:
        assert abs(anterior @ UP) < np.sin(np.deg2rad(25)), anterior  # horizontal
        down = "left" if sim.posture == "left_lateral" else "right"  # the side the patient lies on
        assert (sk.left if down == "left" else -sk.left) @ -UP > np.cos(np.deg2rad(25))
        # Anterior faces the bed's -y side in left lateral decubitus (B +y maps to W +y), +y in right.
        assert thorax_roll == pytest.approx(90.0 if down == "left" else -90.0, abs=30.0)
