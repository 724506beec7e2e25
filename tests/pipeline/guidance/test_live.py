"""The live error of a tracked probe to its target: the paper's errors, the split a novice acts on, the
hint in the patient's terms, and "on target" after a dwell."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.geometry import make_transform
from pipeline.guidance.live import OnTarget, live_error
from pipeline.guidance.rules import GuidanceError

#: A supine patient, head toward W +x: thorax x left = W -y, y cranial = W +x, z anterior = W +z (up).
THORAX = make_transform(np.column_stack([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]]), np.array([0.0, 0.0, 1.0]))
LEFT, CRANIAL, ANTERIOR = THORAX[:3, 0], THORAX[:3, 1], THORAX[:3, 2]
#: The target: on the chest, the beam straight down into it, the marker toward the head.
TARGET = make_transform(np.column_stack([np.cross(CRANIAL, -ANTERIOR), CRANIAL, -ANTERIOR]), np.array([0.1, 0.05, 1.1]))


def moved(shift=(0.0, 0.0, 0.0), rotvec_probe=(0.0, 0.0, 0.0), rotvec_world=(0.0, 0.0, 0.0)) -> np.ndarray:
    R = Rotation.from_rotvec(rotvec_world).as_matrix() @ TARGET[:3, :3] @ Rotation.from_rotvec(rotvec_probe).as_matrix()
    return make_transform(R, TARGET[:3, 3] + np.asarray(shift))


def test_the_thorax_frame_of_the_tests_is_right_handed():
    assert np.linalg.det(THORAX[:3, :3]) == pytest.approx(1.0) and np.allclose(np.cross(LEFT, CRANIAL), ANTERIOR)


def test_on_the_target_every_error_is_nil():
    e = live_error(TARGET, TARGET, THORAX)
    assert e.position_mm == pytest.approx(0, abs=1e-9) and e.tilt_deg == pytest.approx(0, abs=1e-6)
    assert e.spin_deg == pytest.approx(0, abs=1e-6) and e.within() and e.hint() == ""


def test_a_probe_toward_the_feet_is_told_to_slide_toward_the_head():
    e = live_error(moved(-0.012 * CRANIAL + 0.004 * LEFT), TARGET, THORAX)
    assert e.position_mm == pytest.approx(np.hypot(12, 4)) and e.along_skin_mm == pytest.approx(e.position_mm)
    assert e.move_cranial_mm == pytest.approx(12) and e.move_left_mm == pytest.approx(-4)
    assert e.hint() == "slide 12 mm toward the head; slide 4 mm to the patient's right"


def test_a_probe_pressed_deeper_reads_a_positive_depth_and_nothing_to_slide():
    e = live_error(moved(-0.005 * ANTERIOR), TARGET, THORAX)
    assert e.depth_mm == pytest.approx(5) and e.along_skin_mm == pytest.approx(0, abs=1e-9)
    assert e.position_mm == pytest.approx(5) and e.hint() == ""


def test_a_probe_turned_clockwise_is_told_to_turn_back():
    """Turned 20° about its own beam, right-handed (clockwise as the operator looks along the beam)."""
    e = live_error(moved(rotvec_probe=(0, 0, np.deg2rad(20))), TARGET, THORAX)
    assert e.turn_deg == pytest.approx(-20) and e.spin_deg == pytest.approx(20)
    assert e.tilt_deg == pytest.approx(0, abs=1e-6) and e.hint() == "turn 20° counter-clockwise"


def test_a_beam_leaning_toward_the_head_is_told_to_tip_its_tail_toward_the_head():
    """Rotated 8° about the patient's left axis: the beam leans cranially, so the tail leans toward the feet."""
    T = moved(rotvec_world=np.deg2rad(8) * LEFT)
    assert (T[:3, 2] @ CRANIAL) > 0, "the beam leans toward the head"
    e = live_error(T, TARGET, THORAX)
    assert e.tilt_deg == pytest.approx(8) and e.tip_cranial_deg == pytest.approx(8)
    assert e.tip_left_deg == pytest.approx(0, abs=1e-9) and "tip the tail 8° toward the head" in e.hint()
    assert not e.within(angle_deg=5.0) and e.within()


def test_bad_poses_are_refused():
    with pytest.raises(GuidanceError):
        live_error(np.eye(3), TARGET, THORAX)
    with pytest.raises(GuidanceError):
        live_error(2 * TARGET, TARGET, THORAX)


def test_on_target_needs_a_second_within_the_thresholds():
    gate = OnTarget(position_mm=10, angle_deg=10, dwell_s=1.0)
    near = live_error(moved(0.006 * CRANIAL), TARGET, THORAX)
    far = live_error(moved(0.03 * CRANIAL), TARGET, THORAX)
    assert not gate.update(0.0, near) and not gate.update(0.9, near)
    assert gate.update(1.0, near) and gate.reached_now, "on target after 1 s"
    assert gate.update(1.5, near) and not gate.reached_now, "reached once"
    assert not gate.update(1.6, far) and not gate.update(1.7, None), "off target: the dwell starts again"
    assert not gate.update(2.0, near) and gate.update(3.0, near) and gate.reached_now
    with pytest.raises(GuidanceError):
        OnTarget(position_mm=0)
