"""Bedding under the head: a pillow's broad level top is found; a body's own level patches are not."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.registration.bedding import find_bedding, unexplained_share
from pipeline.registration.icp import estimate_normals
from pipeline.registration.scene_analysis import Plane

MATTRESS = Plane(normal=np.array([0.0, 0.0, 1.0]), offset=0.65, inliers=0)
HEAD = np.array([0.95, 0.0, 0.65 + 0.10 + 0.09])  # a head resting on a 10 cm pillow
HEAD_RADIUS = 0.09


def _lying_front(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    """The upper surface of a body lying along x on the mattress, seen from above (a half-ellipsoid, 22 cm
    deep), its head end at the pillow's edge."""
    u = rng.uniform(-1, 1, (3 * n, 2))
    u = u[(u**2).sum(axis=1) < 1][:n]
    z = MATTRESS.offset + 0.22 * np.sqrt(1 - (u**2).sum(axis=1))
    return np.column_stack([0.85 * u[:, 0] - 0.12, 0.225 * u[:, 1], z])


def _head(rng: np.random.Generator, n: int = 800) -> np.ndarray:
    """The upper half of a sphere: what a sensor above sees of a head."""
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])
    return HEAD + HEAD_RADIUS * d / np.linalg.norm(d, axis=1, keepdims=True)


def _pillow_top(rng: np.random.Generator, size=(0.45, 0.6), height: float = 0.10, n: int = 4000) -> np.ndarray:
    """A pillow's level top under the head, without the part the head hides."""
    xy = rng.uniform(-0.5, 0.5, (n, 2)) * size + [HEAD[0], 0.0]
    xy = xy[np.linalg.norm(xy - HEAD[:2], axis=1) > HEAD_RADIUS]
    return np.column_stack([xy, np.full(len(xy), MATTRESS.offset + height) + rng.normal(0, 0.002, len(xy))])


def _normals(points: np.ndarray) -> np.ndarray:
    return estimate_normals(points, cKDTree(points), 12)


def test_a_pillow_under_the_head_is_found_and_holds_only_its_own_points():
    rng = np.random.default_rng(0)
    body, head, pillow = _lying_front(rng), _head(rng), _pillow_top(rng)
    cluster = np.vstack([body, head, pillow])
    bedding = find_bedding(cluster, _normals(cluster), MATTRESS, rng)
    assert bedding is not None
    assert np.mean(bedding.contains(pillow)) > 0.95
    assert np.mean(bedding.contains(head)) < 0.02, "the head rests on it, above its top"
    assert np.mean(bedding.contains(body)) < 0.02
    assert bedding.plane.height(pillow).std() < 0.005
    assert 0.27 <= bedding.area <= 0.27 + 0.2, "its footprint: the pillow's top, dilated by a cell"


def test_a_lying_body_alone_has_no_bedding():
    # The level cap of a lying body's front is a band along it, narrower than any pillow.
    rng = np.random.default_rng(1)
    body = np.vstack([_lying_front(rng), _head(rng)])
    assert find_bedding(body, _normals(body), MATTRESS, rng) is None


@pytest.mark.parametrize(
    ("size", "height", "why"),
    [((0.2, 0.2), 0.10, "too small: a book on the bed"), ((0.45, 0.6), 0.35, "too high above the mattress")],
)
def test_a_level_patch_that_is_no_pillow_is_not_bedding(size, height, why):
    rng = np.random.default_rng(2)
    cluster = np.vstack([_lying_front(rng), _pillow_top(rng, size, height)])
    assert find_bedding(cluster, _normals(cluster), MATTRESS, rng) is None, why


def test_the_unexplained_share_counts_bedding_points_far_from_the_body():
    rng = np.random.default_rng(3)
    cluster = np.vstack([_lying_front(rng), _head(rng), _pillow_top(rng)])
    bedding = find_bedding(cluster, _normals(cluster), MATTRESS, rng)
    assert bedding is not None
    assert unexplained_share(bedding, cluster, cluster, 0.03) == pytest.approx(0.0), "a body lying on all of it"
    assert unexplained_share(bedding, cluster, cluster + [0.0, 0.0, 0.5], 0.03) == pytest.approx(1.0)
    assert unexplained_share(bedding, np.zeros((0, 3)), cluster, 0.03) == 0.0
