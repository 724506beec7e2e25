"""Finding the rig in drawn frames: the pose it gives is the pose it was drawn at (SIMULATION frames)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.geometry import make_transform, transform_points
from pipeline.tracking import DEFAULT_RIG, RigDetector, TrackingError, render_probe

K = np.array([[520.0, 0, 319.5], [0, 520.0, 239.5], [0, 0, 1]])


def background(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    import cv2

    return cv2.resize((rng.random((60, 80, 3)) * 120 + 60).astype(np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC)


def pose(rotvec, p) -> np.ndarray:
    return make_transform(Rotation.from_rotvec(rotvec).as_matrix(), np.asarray(p, float))


def errors(T_est, T_true) -> tuple[float, float]:
    dR = T_est[:3, :3].T @ T_true[:3, :3]
    return 1000 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), float(
        np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    )


@pytest.fixture(scope="module")
def detector():
    return RigDetector()


@pytest.mark.parametrize(
    "rotvec", [(0.15, -0.1, 0.4), (-0.3, 0.2, 2.0), (0.5, 0.4, -1.2), (0.0, 0.0, 0.0)], ids=["a", "b", "c", "d"]
)
def test_the_pose_found_is_the_pose_drawn_at_half_a_metre(detector, rotvec):
    T = pose(rotvec, (0.02, -0.01, 0.5))
    img = render_probe(background(), K, T)
    obs = detector.detect(img, K)
    assert obs is not None
    e_p, e_r = errors(obs.T_camera_probe, T)
    assert e_p < 5.0 and e_r < 1.5, (obs.marker_ids, e_p, e_r)
    assert obs.reprojection_px < 1.0 and 0 < obs.confidence <= 1


def test_the_markers_found_are_the_faces_turned_to_the_camera(detector):
    T = pose((0.15, -0.1, 0.4), (0.0, 0.0, 0.45))
    obs = detector.detect(render_probe(background(), K, T), K)
    assert obs is not None and len(obs.marker_ids) >= 2
    for i in obs.marker_ids:
        f = DEFAULT_RIG.face(i)
        centre = transform_points(T, np.asarray(f.centre)[None])[0]
        normal = T[:3, :3] @ np.asarray(f.normal)
        assert normal @ centre < 0, f"marker {i} faces away from the camera"


def test_the_prior_settles_the_ambiguity_of_a_single_square(detector):
    """Seen alone, a square allows two poses; the one nearer the filter's prediction is kept."""
    T = pose((0.0, 0.0, 0.3), (0.0, 0.0, 0.7))
    img = render_probe(background(2), K, T)
    near = detector.detect(img, K, prior=T)
    assert near is not None
    assert errors(near.T_camera_probe, T)[1] < 3.0


def test_nothing_is_found_without_the_rig_and_bad_input_is_refused(detector):
    assert detector.detect(background(), K) is None
    with pytest.raises(TrackingError, match="image"):
        detector.detect(np.zeros((4, 4, 4, 3), np.uint8), K)
    with pytest.raises(TrackingError, match="K must be 3x3"):
        detector.detect(background(), np.eye(4))
