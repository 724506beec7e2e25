"""Limb placement: arms and legs held away from the template's found from a one-sided scan; unseen limbs left alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from pipeline.body import JOINT_INDEX, PART_INDEX, POSE_INDEX
from pipeline.body.ik import limb_pose
from pipeline.postures import FAMILIES
from pipeline.registration.limb_placement import (
    _INSIDE_COST,
    _SUNK_TOLERANCE,
    LIMBS,
    _Evidence,
    _grid,
    _knee_axis,
    _LimbScorer,
    place_limbs,
)
from pipeline.registration.scene_analysis import Plane

AT_SIDES = {k: np.asarray(v) for k, v in FAMILIES["standing"].segments.items() if "shoulder" in k or "elbow" in k}


def _posed(anny, segments):
    """The mean body standing in B (z up, facing −y), its limbs along ``segments`` (the others at rest)."""
    params = anny.default_params()
    rest = anny.posed(params).joints
    params.pose = torch.as_tensor(limb_pose(rest, segments), dtype=params.pose.dtype)[None]
    return params


def _seen(anny, params, sensor, n=60_000):
    """Points a depth sensor at ``sensor`` sees of the body (ray-cast: self-occlusion honoured)."""
    posed = anny.posed(params)
    mesh = trimesh.Trimesh(posed.vertices, anny.faces, process=False)
    rng = np.random.default_rng(0)
    lo, hi = mesh.bounds
    targets = rng.uniform(lo, hi, (n, 3))
    dirs = targets - sensor
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits, _, _ = mesh.ray.intersects_location(np.broadcast_to(sensor, dirs.shape), dirs, multiple_hits=False)
    return hits


def _wrist(anny, params, side):
    return anny.posed(params).joints[JOINT_INDEX[f"{side}_wrist"]]


FOLDED_AND_FORWARD = {
    "left_shoulder": np.array([0.2, -0.5, -0.85]),  # left forearm across the chest
    "left_elbow": np.array([-0.85, -0.35, 0.4]),
    "right_shoulder": np.array([-0.1, -0.95, -0.3]),  # right arm held forward
    "right_elbow": np.array([-0.05, -0.99, 0.0]),
}


def test_a_folded_arm_and_an_arm_held_forward_are_found_from_the_front(anny):
    truth = _posed(anny, FOLDED_AND_FORWARD)
    start = _posed(anny, AT_SIDES)
    sensor = np.array([0.3, -2.5, 0.4])
    points = _seen(anny, truth, sensor)
    placed = place_limbs(anny, start, points, points, np.broadcast_to(sensor, points.shape), 0.25, limbs=("arm",))
    for side in ("left", "right"):
        before = np.linalg.norm(_wrist(anny, start, side) - _wrist(anny, truth, side))
        after = np.linalg.norm(_wrist(anny, placed.params, side) - _wrist(anny, truth, side))
        assert before > 0.25
        assert after < 0.08, f"{side} wrist {after * 100:.0f} cm from the truth"
        assert placed.moved[f"{side}_arm"] and placed.gain[f"{side}_arm"] > 0
    # Only the arms move.
    keep = [i for name, i in POSE_INDEX.items() if not name.endswith(("shoulder", "elbow"))]
    assert torch.equal(placed.params.pose[0, keep], start.pose[0, keep])
    for name in ("global_orient", "translation", "shape"):
        assert torch.equal(getattr(placed.params, name), getattr(start, name))


def test_an_arm_the_sensor_cannot_see_stays_where_the_start_put_it(anny):
    # Seen from the patient's left, the right arm hangs behind the trunk: nothing says where it is.
    truth = _posed(anny, {**AT_SIDES, **{k: v for k, v in FOLDED_AND_FORWARD.items() if k.startswith("left")}})
    start = _posed(anny, AT_SIDES)
    sensor = np.array([2.5, 0.0, 0.3])
    points = _seen(anny, truth, sensor)
    placed = place_limbs(anny, start, points, points, np.broadcast_to(sensor, points.shape), 0.25, limbs=("arm",))
    assert np.linalg.norm(_wrist(anny, placed.params, "right") - _wrist(anny, start, "right")) < 0.05
    assert np.linalg.norm(_wrist(anny, placed.params, "left") - _wrist(anny, truth, "left")) < 0.08


def test_a_body_already_right_is_left_as_it_is(anny):
    truth = _posed(anny, {**FOLDED_AND_FORWARD, **KNEE_DRAWN_UP})
    sensor = np.array([0.3, -2.5, 0.4])
    points = _seen(anny, truth, sensor)
    placed = place_limbs(anny, truth, points, points, np.broadcast_to(sensor, points.shape), 0.25)
    for side in ("left", "right"):
        assert np.linalg.norm(_wrist(anny, placed.params, side) - _wrist(anny, truth, side)) < 0.05
        assert np.linalg.norm(_ankle(anny, placed.params, side) - _ankle(anny, truth, side)) < 0.05


def _ankle(anny, params, side):
    return anny.posed(params).joints[JOINT_INDEX[f"{side}_ankle"]]


# The left knee drawn up (hip and knee flexed 90°), as a patient on their side or seated has it.
KNEE_DRAWN_UP = {"left_hip": np.array([0.1, -1.0, 0.0]), "left_knee": np.array([0.0, 0.0, -1.0])}


def test_a_knee_drawn_up_is_found_from_the_side_and_only_the_leg_moves(anny):
    truth = _posed(anny, {**AT_SIDES, **KNEE_DRAWN_UP})
    start = _posed(anny, AT_SIDES)
    sensor = np.array([2.5, -1.0, 0.2])  # the patient's left, a little in front
    points = _seen(anny, truth, sensor)
    placed = place_limbs(anny, start, points, points, np.broadcast_to(sensor, points.shape), 0.25, limbs=("leg",))
    before = np.linalg.norm(_ankle(anny, start, "left") - _ankle(anny, truth, "left"))
    after = np.linalg.norm(_ankle(anny, placed.params, "left") - _ankle(anny, truth, "left"))
    assert before > 0.4
    assert after < 0.08, f"left ankle {after * 100:.0f} cm from the truth"
    assert np.linalg.norm(_ankle(anny, placed.params, "right") - _ankle(anny, start, "right")) < 0.05
    assert set(placed.gain) == {"left_leg", "right_leg"}
    keep = [i for name, i in POSE_INDEX.items() if not name.endswith(("hip", "knee"))]
    assert torch.equal(placed.params.pose[0, keep], start.pose[0, keep])


@pytest.mark.parametrize("limb", sorted(LIMBS))
def test_each_limb_grid_is_mirrored_between_sides_and_within_its_range(limb):
    left, right = _grid(LIMBS[limb], "left"), _grid(LIMBS[limb], "right")
    mirror = np.array([-1.0, 1.0, 1.0])
    assert len(left) == len(right) > 50
    for (ul, fl), (ur, fr) in zip(left, right):
        np.testing.assert_allclose(ul * mirror, ur, atol=1e-12)
        np.testing.assert_allclose(fl * mirror, fr, atol=1e-12)
        assert LIMBS[limb].reachable(ul, fl)
        np.testing.assert_allclose([np.linalg.norm(ul), np.linalg.norm(fl)], 1.0, atol=1e-9)


def test_a_knee_bends_backward_only():
    # Straight down, and with the hip flexed 90°: the calf may swing back, not forward.
    reachable = LIMBS["leg"].reachable
    for thigh in (np.array([0.0, 0.0, -1.0]), np.array([0.0, -1.0, 0.0])):
        back = np.cross(_knee_axis(thigh), thigh)
        for angle in (30.0, 90.0):
            a = np.radians(angle)
            assert reachable(thigh, np.cos(a) * thigh + np.sin(a) * back)
            assert not reachable(thigh, np.cos(a) * thigh - np.sin(a) * back)
    assert not reachable(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))  # a thigh up the trunk


def test_unknown_limbs_are_refused_by_name(anny):
    params = anny.default_params()
    points = anny.posed(params).vertices
    with pytest.raises(ValueError, match="unknown limb 'tail'"):
        place_limbs(anny, params, points, points, points + 2.0, 0.25, limbs=("tail",))


def test_an_arm_sunk_into_the_mattress_costs_like_one_inside_the_trunk(anny):
    # Hidden in the mattress, an arm escapes every visibility term: its sunk share is what costs.
    # The left arm held out sideways and down, clear of the trunk; the mattress at the wrist's height.
    out = np.array([0.8, 0.0, -0.6])
    params = _posed(anny, {**AT_SIDES, "left_shoulder": out, "left_elbow": out})
    posed = anny.posed(params)
    sensor = np.array([0.3, -2.5, 0.4])
    points = _seen(anny, params, sensor)
    normals = np.asarray(trimesh.Trimesh(posed.vertices, anny.faces, process=False).vertex_normals)
    arm = np.isin(posed.part_labels, [PART_INDEX[f"left_{p}"] for p in ("upper_arm", "forearm", "hand")])
    wrist = _wrist(anny, params, "left")
    mattress = Plane(normal=np.array([0.0, 0.0, 1.0]), offset=float(wrist[2]), inliers=0)
    shoulder = posed.joints[JOINT_INDEX["left_shoulder"]]
    seen = _Evidence(points, cKDTree(points), points, np.broadcast_to(sensor, points.shape), 0.25)
    reach = LIMBS["arm"].reach
    free = _LimbScorer(posed, normals, arm, shoulder, reach, seen)
    on_mattress = _LimbScorer(posed, normals, arm, shoulder, reach, dataclasses.replace(seen, support=mattress))
    sunk = np.mean(mattress.height(posed.vertices[arm]) < -_SUNK_TOLERANCE)
    assert sunk > 0.05
    gap = on_mattress.cost(posed.vertices[arm], normals[arm]) - free.cost(posed.vertices[arm], normals[arm])
    assert gap == pytest.approx(_INSIDE_COST * sunk)
