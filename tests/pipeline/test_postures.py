"""The shared posture families: frames, mirroring, and telling postures apart from joints."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.body import JOINT_NAMES, load_body_model
from pipeline.body.ik import limb_pose
from pipeline.postures import FAMILIES, POSTURES, classify_posture, mirror_segments, support_frame


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny")


def test_every_posture_has_a_family_with_a_proper_rotation():
    assert set(FAMILIES) == set(POSTURES)
    for family in FAMILIES.values():
        R = family.R_support_body
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert family.support in ("bed", "chair", "floor")


def test_mirroring_twice_is_the_identity_and_swaps_sides():
    segments = FAMILIES["left_lateral"].segments
    assert mirror_segments(mirror_segments(segments)) == dict(segments)
    mirrored = mirror_segments(segments)
    for name, (x, y, z) in segments.items():
        other = name.replace("left", "@").replace("right", "left").replace("@", "right")
        assert mirrored[other] == (-x, y, z)


def test_support_frame_is_right_handed_with_a_horizontal_heading():
    rng = np.random.default_rng(0)
    for _ in range(20):
        up = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).apply([0.0, 0.0, 1.0])
        R = support_frame(rng.normal(size=3), up)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], up, atol=1e-12)
        assert abs(R[:, 0] @ up) < 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("posture", POSTURES)
def test_each_family_template_is_classified_as_its_posture_in_any_heading_and_tilt(body, posture):
    family = FAMILIES[posture]
    rest = body.posed(body.default_params())
    params = body.default_params()
    import torch

    params.pose = torch.as_tensor(
        limb_pose(rest.joints, {k: np.asarray(v) for k, v in family.segments.items()}), dtype=params.pose.dtype
    )[None]
    joints_b = body.posed(params).joints  # B = S here: identity global transform
    rng = np.random.default_rng(1)
    for _ in range(6):
        up = Rotation.from_rotvec(rng.normal(0, 0.15, 3)).apply([0.0, 0.0, 1.0])  # a tilted sensor frame
        R = support_frame(rng.normal(size=3), up) @ family.R_support_body
        joints = dict(zip(JOINT_NAMES, joints_b @ R.T + rng.normal(0, 1, 3)))
        assert classify_posture(joints, up) == posture
