import numpy as np
import pytest

from pipeline.errors import CaptureError
from pipeline.io import UP_AXES, up_rotation, world_from_file
from pipeline.io.axes import apply

_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}


@pytest.mark.parametrize("up", UP_AXES)
def test_each_up_axis_becomes_plus_z_by_a_proper_rotation(up):
    R = up_rotation(up)
    assert np.allclose(R @ _AXES[up], [0, 0, 1])
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.array_equal(R, up_rotation(up)), "deterministic"


def test_units_scale_and_the_transform_maps_points():
    T = world_from_file("+y", "mm")
    p = np.array([[1000.0, 2000.0, 3000.0]])
    assert np.allclose(apply(T, p), [[1.0, -3.0, 2.0]])
    assert np.array_equal(world_from_file(), np.eye(4))


@pytest.mark.parametrize(
    "up, units, message", [("z", "m", "up axis must be one of"), ("+z", "cm", "units must be one of")]
)
def test_unknown_axis_or_units(up, units, message):
    with pytest.raises(CaptureError, match=message):
        world_from_file(up, units)
