"""Arm placement: arms held away from the template's found from a one-sided scan; unseen arms left alone."""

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
from pipeline.registration.arm_placement import _INSIDE_COST, _SUNK_TOLERANCE, _ArmScorer, _Evidence, _grid, place_arms
from pipeline.registration.scene_analysis import Plane

AT_SIDES = {k: np.asarray(v) for k, v in FAMILIES["standing"].segments.items() if "shoulder" in k or "elbow" in k}


def _posed(anny, segments):
    """The mean body standing in B (z up, facing −y), its arms along ``segments``."""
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
    placed = place_arms(anny, start, points, points, np.broadcast_to(sensor, points.shape), 0.25)
    for side in ("left", "right"):
        before = np.linalg.norm(_wrist(anny, start, side) - _wrist(anny, truth, side))
        after = np.linalg.norm(_wrist(anny, placed.params, side) - _wrist(anny, truth, side))
        assert before > 0.25
        assert after < 0.08, f"{side} wrist {after * 100:.0f} cm from the truth"
        assert placed.moved[side] and placed.gain[side] > 0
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
    placed = place_arms(anny, start, points, points, np.broadcast_to(sensor, points.shape), 0.25)
    assert np.linalg.norm(_wrist(anny, placed.params, "right") - _wrist(anny, start, "right")) < 0.05
    assert np.linalg.norm(_wrist(anny, placed.params, "left") - _wrist(anny, truth, "left")) < 0.08


def test_a_body_already_right_is_left_as_it_is(anny):
    truth = _posed(anny, FOLDED_AND_FORWARD)
    sensor = np.array([0.3, -2.5, 0.4])
    points = _seen(anny, truth, sensor)
    placed = place_arms(anny, truth, points, points, np.broadcast_to(sensor, points.shape), 0.25)
    for side in ("left", "right"):
        assert np.linalg.norm(_wrist(anny, placed.params, side) - _wrist(anny, truth, side)) < 0.05


def test_the_grid_of_arm_directions_is_mirrored_between_sides():
    left, right = _grid("left"), _grid("right")
    mirror = np.array([-1.0, 1.0, 1.0])
    assert len(left) == len(right) > 100
    for (ul, fl), (ur, fr) in zip(left, right):
        np.testing.assert_allclose(ul * mirror, ur, atol=1e-12)
        np.testing.assert_allclose(fl * mirror, fr, atol=1e-12)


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
    free = _ArmScorer(posed, normals, arm, shoulder, seen)
    on_mattress = _ArmScorer(posed, normals, arm, shoulder, dataclasses.replace(seen, support=mattress))
    sunk = np.mean(mattress.height(posed.vertices[arm]) < -_SUNK_TOLERANCE)
    assert sunk > 0.05
    gap = on_mattress.cost(posed.vertices[arm], normals[arm]) - free.cost(posed.vertices[arm], normals[arm])
    assert gap == pytest.approx(_INSIDE_COST * sunk)
