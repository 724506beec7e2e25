import numpy as np
import pytest

from pipeline.registration.errors import RegistrationError
from pipeline.registration.scene_analysis import find_bed_plane, ransac_horizontal_plane, support_mask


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


def test_the_bed_is_the_largest_raised_plane_not_the_floor_nor_the_patient():
    rng = np.random.default_rng(1)
    floor = _slab(rng, 8000, 0.0, size=(5, 5))
    mattress = _slab(rng, 4000, 0.65)
    chest = _slab(rng, 1500, 0.85, size=(1.3, 0.55))  # a flat patient front, higher but smaller
    bed = find_bed_plane(np.vstack([floor, mattress, chest]), rng)
    assert bed.offset == pytest.approx(0.65, abs=0.005)
    mask = support_mask(np.vstack([mattress, chest]), bed)
    assert mask[: len(mattress)].all() and not mask[len(mattress) :].any()


def test_no_plane_is_a_clear_error():
    rng = np.random.default_rng(2)
    with pytest.raises(RegistrationError, match="no bed or floor plane"):
        find_bed_plane(rng.normal(size=(5000, 3)), rng)
