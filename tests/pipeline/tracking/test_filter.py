"""The constant-velocity filter on SE(3): it follows steady motion without lag, smooths noise, coasts,
loses the probe after a while, and sets a glitch aside."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.geometry import make_transform
from pipeline.tracking import PoseFilter, TrackingError


def moving(t: float) -> np.ndarray:
    """A probe sliding at 5 cm/s along x and turning at 20°/s about z."""
    return make_transform(Rotation.from_rotvec([0, 0, np.deg2rad(20) * t]).as_matrix(), [0.05 * t, 0.1, 0.5])


def angle(R1, R2) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R1.T @ R2).as_rotvec())))


def test_steady_motion_is_followed_without_lag():
    f = PoseFilter()
    for i in range(60):
        est = f.update(i / 30, moving(i / 30))
    assert est.state == "tracking"
    assert np.linalg.norm(est.T_world_probe[:3, 3] - moving(59 / 30)[:3, 3]) < 1e-4
    assert angle(est.T_world_probe[:3, :3], moving(59 / 30)[:3, :3]) < 0.01
    np.testing.assert_allclose(est.linear_velocity, [0.05, 0, 0], atol=1e-3)
    np.testing.assert_allclose(est.angular_velocity, [0, 0, np.deg2rad(20)], atol=1e-3)


@pytest.mark.parametrize(("alpha", "beta", "factor"), [(0.8, 0.3, 1.0), (0.4, 0.05, 0.8)])
def test_noise_is_smoothed_the_more_the_smaller_alpha(alpha, beta, factor):
    rng = np.random.default_rng(0)
    f = PoseFilter(alpha=alpha, beta=beta)
    raw, filtered = [], []
    for i in range(300):
        t = i / 30
        truth = moving(t)
        noisy = truth.copy()
        noisy[:3, 3] += rng.normal(0, 0.002, 3)
        est = f.update(t, noisy)
        if i > 30:
            raw.append(np.linalg.norm(noisy[:3, 3] - truth[:3, 3]))
            filtered.append(np.linalg.norm(est.T_world_probe[:3, 3] - truth[:3, 3]))
    assert np.median(filtered) < factor * np.median(raw)


def test_without_measurements_it_coasts_then_loses_the_probe():
    f = PoseFilter(lost_after_s=0.5)
    for i in range(30):
        f.update(i / 30, moving(i / 30), confidence=0.9)
    coast = f.update(29 / 30 + 0.2)
    assert coast.state == "coasting" and 0 < coast.confidence < 0.9
    np.testing.assert_allclose(coast.T_world_probe[:3, 3], moving(29 / 30 + 0.2)[:3, 3], atol=1e-4)
    lost = f.update(29 / 30 + 0.6)
    assert lost.state == "lost" and lost.confidence == 0.0
    again = f.update(2.0, moving(2.0))
    assert again.state == "tracking", "a measurement after a loss starts a new track"
    np.testing.assert_allclose(again.T_world_probe, moving(2.0), atol=1e-12)


def test_a_glitch_is_set_aside_and_a_real_jump_is_followed():
    f = PoseFilter()
    for i in range(30):
        f.update(i / 30, moving(i / 30))
    far = moving(1.0).copy()
    far[:3, 3] += [0.2, 0, 0]
    est = f.update(1.0, far)
    assert np.linalg.norm(est.T_world_probe[:3, 3] - moving(1.0)[:3, 3]) < 1e-3, "one far frame is a glitch"
    for k in range(1, 3):
        jumped = moving(1.0 + k / 30).copy()
        jumped[:3, 3] += [0.2, 0, 0]
        est = f.update(1.0 + k / 30, jumped)
    np.testing.assert_allclose(est.T_world_probe, jumped, atol=1e-12), "three in a row: the probe moved"


def test_bad_settings_and_time_going_backwards_are_refused():
    with pytest.raises(TrackingError, match="alpha"):
        PoseFilter(alpha=0.2, beta=0.3)
    f = PoseFilter()
    f.update(1.0, moving(1.0))
    with pytest.raises(TrackingError, match="backwards"):
        f.update(0.5, moving(0.5))
    assert PoseFilter().update(0.0).state == "lost" and PoseFilter().predict(0.0) is None
