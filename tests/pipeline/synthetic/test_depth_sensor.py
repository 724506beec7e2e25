"""The depth-camera model's noise, dropout and range, measured on the simulated room."""

from dataclasses import replace

import numpy as np
import pytest

from pipeline.synthetic.depth_sensor import DepthSensorConfig, depth_camera_pose, simulate_frame

CLEAN = DepthSensorConfig(
    noise_base=0.0,
    noise_quadratic=0.0,
    grazing_start_deg=89.0,
    grazing_end_deg=90.0,
    edge_dropout=0.0,
    flying_pixels=0.0,
)


def _frame(case, config, seed=0):
    T = depth_camera_pose(case.true_poses[0], config)
    colors = np.zeros((len(case.scene.mesh.faces), 3), np.uint8)
    return T, simulate_frame(case.scene, T, T, colors, config, np.random.default_rng(seed))


def _true_ranges(scene, origin, points):
    """Range along each point's ray to the first surface it meets, and the incidence angle there (degrees)."""
    d = points - origin
    rng = np.linalg.norm(d, axis=1)
    d /= rng[:, None]
    loc, ray, tri = scene.mesh.ray.intersects_location(np.repeat(origin[None], len(d), 0), d, multiple_hits=False)
    true = np.full(len(d), np.nan)
    true[ray] = np.linalg.norm(loc - origin, axis=1)
    inc = np.full(len(d), np.nan)
    inc[ray] = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", scene.mesh.face_normals[tri], d[ray])), 0, 1)))
    return rng, true, inc


@pytest.fixture(scope="module")
def case(request):
    from pipeline.synthetic.generate import preset, synthesize

    return synthesize(preset("small", seed=7, with_priors=False))


def test_noise_grows_with_range(case):
    config = replace(CLEAN, noise_base=0.001, noise_quadratic=0.0025)
    T, frame = _frame(case, config)
    measured, true, _ = _true_ranges(case.scene, T[:3, 3], frame.points.astype(np.float64)[::3])
    ok = np.isfinite(true)
    err, z = (measured - true)[ok], true[ok]
    near, far = np.abs(err[z < 1.3]), np.abs(err[z > 1.9])
    assert len(near) > 200 and len(far) > 200
    assert np.median(far) > 2.0 * np.median(near), "σ(z) grows quadratically with range"
    assert abs(np.median(err)) < 0.002, "the noise is unbiased"


def test_clean_sensor_is_exact_and_stays_in_range(case):
    T, frame = _frame(case, CLEAN)
    measured, true, _ = _true_ranges(case.scene, T[:3, 3], frame.points.astype(np.float64)[::3])
    ok = np.isfinite(true)
    assert ok.mean() > 0.99 and np.percentile(np.abs(measured - true)[ok], 99) < 1e-3
    depth = (frame.points - T[:3, 3]) @ T[:3, 2]
    assert depth.min() > CLEAN.min_range and depth.max() < CLEAN.max_range


def test_grazing_surfaces_drop_out(case):
    T, frame = _frame(case, replace(CLEAN, grazing_start_deg=30.0, grazing_end_deg=31.0))
    _, _, inc = _true_ranges(case.scene, T[:3, 3], frame.points.astype(np.float64)[::3])
    _, wide = _frame(case, CLEAN)
    _, _, inc_all = _true_ranges(case.scene, T[:3, 3], wide.points.astype(np.float64)[::3])
    assert np.nanmean(inc_all > 40) > 0.05, "the room has surfaces seen obliquely"
    assert np.nanmean(inc > 40) < 0.02, (
        "beyond the grazing limit nothing comes back"
    )  # smooth body normals differ a little


def test_silhouette_edges_drop_out_and_fly(case):
    T, clean = _frame(case, CLEAN)
    _, edgy = _frame(case, replace(CLEAN, edge_dropout=0.5, flying_pixels=0.5))
    measured, true, _ = _true_ranges(case.scene, T[:3, 3], edgy.points.astype(np.float64))
    flying = np.abs(measured - true) > 0.01  # between the two surfaces of a depth step
    assert flying.sum() > 50, "pixels on depth steps mix both depths"
    assert len(edgy.points) < len(clean.points) - flying.sum(), "edge pixels are lost"
