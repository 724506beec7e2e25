import numpy as np
import pytest

from pipeline.registration.scene_analysis import (
    Plane,
    analyse_support,
    is_support,
    ransac_horizontal_plane,
    support_mask,
    within_outline,
)


def _slab(rng, n, z, size=(2.0, 0.9), tilt=0.0):
    xy = rng.uniform(-0.5, 0.5, (n, 2)) * size
    return np.column_stack([xy, z + tilt * xy[:, 0] + rng.normal(0, 0.002, n)])


def test_ransac_finds_a_tilted_horizontal_plane():
    rng = np.random.default_rng(0)
    pts = np.vstack([_slab(rng, 3000, 0.7, tilt=0.1), rng.uniform(-1, 1, (1000, 3))])
    plane = ransac_horizontal_plane(pts, rng)
    n = np.array([-0.1, 0.0, 1.0]) / np.linalg.norm([-0.1, 0.0, 1.0])
    assert abs(plane.normal @ n) > 0.999
    assert plane.inliers >= 2900


def _lying_front(rng, n, z0, length=1.7, width=0.45, depth=0.22):
    """The upper surface of a body lying along x on a surface at ``z0``, as seen from above (a half-ellipsoid)."""
    u = rng.uniform(-1, 1, (3 * n, 2))
    u = u[(u**2).sum(axis=1) < 1][:n]
    z = z0 + depth * np.sqrt(1 - (u**2).sum(axis=1))
    return np.column_stack([0.5 * length * u[:, 0], 0.5 * width * u[:, 1], z])


def test_the_bed_is_the_largest_raised_plane_not_the_floor_nor_the_patient():
    rng = np.random.default_rng(1)
    floor = _slab(rng, 8000, 0.0, size=(5, 5))
    floor = floor[(np.abs(floor[:, 0]) > 1.0) | (np.abs(floor[:, 1]) > 0.45)]  # the mattress hides what is under it
    mattress = _slab(rng, 4000, 0.65)
    chest = _slab(rng, 1500, 0.85, size=(1.3, 0.55))  # a flat patient front, higher but smaller
    support = analyse_support(np.vstack([floor, mattress, chest]), rng)
    assert support.kind == "bed"
    assert support.plane.offset == pytest.approx(0.65, abs=0.005)
    assert support.floor is not None and support.floor.offset == pytest.approx(0.0, abs=0.005)
    mask = support_mask(np.vstack([mattress, chest]), support.plane)
    assert mask[: len(mattress)].all() and not mask[len(mattress) :].any()


def test_a_patient_on_a_low_mattress_leaves_up_vertical():
    rng = np.random.default_rng(3)
    mattress = _slab(rng, 12000, 0.0, size=(2.2, 1.4))
    body = _lying_front(rng, 6000, 0.0)
    support = analyse_support(np.vstack([mattress, body]), rng)
    assert support.plane is not None and support.plane.offset == pytest.approx(0.0, abs=0.005)
    assert support.up @ np.array([0.0, 0.0, 1.0]) > np.cos(np.radians(2.0))


def test_a_plane_that_slices_a_lying_patient_is_not_a_support():
    """A tilted plane through a patient's front (a RANSAC candidate on real scans) covers a band, not an area."""
    rng = np.random.default_rng(4)
    mattress = _slab(rng, 12000, 0.0, size=(2.2, 1.4))
    body = _lying_front(rng, 20000, 0.0)
    points = np.vstack([mattress, body])
    normal = np.array([np.sin(np.radians(8.0)), 0.0, np.cos(np.radians(8.0))])
    slicing = Plane(normal, float(normal @ [0.0, 0.0, 0.15]), 0)
    assert not is_support(slicing, points[np.abs(slicing.height(points)) < 0.01])
    flat = Plane(np.array([0.0, 0.0, 1.0]), 0.0, 0)
    assert is_support(flat, points[np.abs(flat.height(points)) < 0.01])


def test_a_support_is_covered_by_its_points():
    rng = np.random.default_rng(5)
    top = _slab(rng, 6000, 0.7, size=(1.6, 0.8))
    plane = Plane(np.array([0.0, 0.0, 1.0]), 0.7, len(top))
    assert is_support(plane, top)
    rails = top[np.abs(np.abs(top[:, 1]) - 0.38) < 0.02]  # two lines 0.76 m apart: spans, but covers nothing
    assert not is_support(plane, rails)
    assert not is_support(plane, _slab(rng, 3000, 0.7, size=(0.9, 0.5)))  # a seat or a chest: too small
    assert is_support(plane, _slab(rng, 150, 0.7, size=(1.6, 0.8)))  # a sparse cloud's bed is still a bed


def test_a_raised_plane_not_level_with_the_floor_is_not_the_bed():
    rng = np.random.default_rng(7)
    floor = _slab(rng, 10000, 0.0, size=(5, 5))
    ramp = _slab(rng, 5000, 0.7, size=(2.0, 1.0), tilt=0.35)  # 19° off the floor, large, 0.7 m up
    support = analyse_support(np.vstack([floor, ramp]), rng)
    assert support.kind == "floor"
    assert support.plane.offset == pytest.approx(0.0, abs=0.005)


def test_the_outline_holds_what_lies_over_or_under_the_inliers():
    rng = np.random.default_rng(6)
    top = _slab(rng, 4000, 0.5, size=(1.0, 1.0))
    plane = Plane(np.array([0.0, 0.0, 1.0]), 0.5, len(top))
    probe = np.array([[0.0, 0.0, 0.0], [0.3, -0.3, 2.0], [1.0, 0.0, 0.5], [0.0, -1.2, 0.5]])
    assert within_outline(probe, plane, top).tolist() == [True, True, False, False]
    assert not within_outline(probe, plane, top[:0]).any()


def test_no_plane_means_no_support():
    rng = np.random.default_rng(2)
    support = analyse_support(rng.normal(size=(5000, 3)), rng)
    assert support.kind == "none" and support.plane is None
    assert support.up.tolist() == [0.0, 0.0, 1.0]
