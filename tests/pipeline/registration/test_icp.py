import json

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from pipeline.registration.config import ICPConfig
from pipeline.registration.icp import (
    CloudIndex,
    ICPResult,
    ViewICP,
    depth_icp,
    depth_update,
    huber_weights,
    icp_objective,
)


@pytest.mark.parametrize("seed", range(8))
def test_closed_form_update_minimises_the_objective(seed):
    """δ* equals a brute-force 1-D minimisation of Σ w (e + δc)² + λ(δ − δ0)² over [δmin, δmax].

    Odd seeds put the unconstrained minimum outside the bounds, so that the clip is compared too.
    """
    rng = np.random.default_rng(seed)
    n = 200
    clipped = seed % 2 == 1
    c = rng.uniform(0.2, 1.0, n) * rng.choice([-1, 1], n) if not clipped else rng.uniform(0.5, 1.0, n)
    e = rng.normal(0, 0.05, n) + (0.2 if clipped else 0.0)  # clipped: the data want δ ≈ -0.25
    w = huber_weights(e + 0.02 * c, 0.01)
    lam, delta0 = rng.uniform(0, 5), rng.normal(0, 0.02)
    dmin, dmax = (-0.05, 0.05) if clipped else (-0.5, 0.5)
    got = depth_update(c, e, w, lam, delta0, dmin, dmax)
    brute = minimize_scalar(
        lambda d: icp_objective(d, c, e, w, lam, delta0),
        bounds=(dmin, dmax),
        method="bounded",
        options={"xatol": 1e-10},
    )
    assert got == pytest.approx(brute.x, abs=1e-6)
    assert dmin <= got <= dmax
    assert (got == dmin) == clipped, "odd seeds exercise the clip, even seeds an interior minimum"


def test_update_is_clipped():
    c = np.ones(10)
    e = np.full(10, 1.0)  # wants δ = -1
    assert depth_update(c, e, np.ones(10), 0.0, 0.0, -0.2, 0.2) == -0.2


def test_prior_pull_moves_toward_delta0():
    c, e, w = np.ones(10), np.full(10, -0.1), np.ones(10)  # data says δ = +0.1
    free = depth_update(c, e, w, 0.0, 0.0, -1, 1)
    pulled = depth_update(c, e, w, 10.0, 0.0, -1, 1)
    assert free == pytest.approx(0.1) and 0 < pulled < free


def _sphere(n, rng, radius=0.3):
    p = rng.normal(size=(n, 3))
    return radius * p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.mark.parametrize("offset", [-0.08, 0.03, 0.12])
def test_icp_recovers_a_known_offset_along_the_axis(offset):
    rng = np.random.default_rng(1)
    cloud = CloudIndex.build(_sphere(20000, rng) + rng.normal(0, 0.001, (20000, 3)))
    axis = np.array([0.3, -0.4, -0.866])
    axis /= np.linalg.norm(axis)
    mesh = _sphere(2000, rng)
    front = mesh[mesh @ axis < 0]  # the half facing the camera
    res = depth_icp(front + offset * axis, axis, cloud, ICPConfig(prior_weight=0.0))
    assert res.converged
    assert res.delta == pytest.approx(-offset, abs=0.003)
    assert res.rms_after < res.rms_before


def test_icp_only_slides_along_the_axis():
    """An offset across the axis cannot be corrected: δ stays near zero."""
    rng = np.random.default_rng(2)
    cloud = CloudIndex.build(_sphere(20000, rng))
    axis = np.array([0.0, 0.0, -1.0])
    front = _sphere(2000, rng)
    front = front[front @ axis < -0.2]
    res = depth_icp(front + np.array([0.02, 0.0, 0.0]), axis, cloud, ICPConfig(prior_weight=0.0))
    assert abs(res.delta) < 0.005


def test_a_view_without_matches_or_at_the_limit_is_flagged():
    from pipeline.registration.icp import ICPResult

    config = ICPConfig()
    lost = ICPResult(0.0, 1, False, 3, float("nan"), float("nan"))
    assert "only 3 depth points" in lost.failure(config)
    assert lost.to_json()["rms_before_m"] is None and lost.to_json()["rms_after_m"] is None, "JSON has no NaN"
    assert "ran into the limit" in ICPResult(config.delta_max, 5, True, 500, 0.05, 0.04).failure(config)
    assert ICPResult(-0.06, 7, True, 500, 0.03, 0.01).failure(config) is None


def test_a_view_entry_reads_back_as_result_json_holds_it():
    """The entry's keys and values are result.json's (docs/conventions.md); an unmeasured residual is null."""
    entry = ViewICP(
        ICPResult(
            delta=-0.031,
            iterations=7,
            converged=True,
            correspondences=420,
            rms_before=float("nan"),
            rms_after=0.004,
            vertices=800,
        ),
        used=False,
    )
    doc = json.loads(json.dumps(entry.to_json(), allow_nan=False))
    assert doc == {
        "delta_m": -0.031,
        "iterations": 7,
        "converged": True,
        "correspondences": 420,
        "vertices": 800,
        "rms_before_m": None,
        "rms_after_m": 0.004,
        "used": False,
    }
    back = ViewICP.from_json(doc)
    assert back.used is False and np.isnan(back.outcome.rms_before) and back.to_json() == doc


@pytest.mark.parametrize("change", [{"used": None}, {"used": "yes"}, {"delta_m": "far"}, {"iterations": None}])
def test_a_malformed_view_entry_is_refused(change):
    doc = {**ViewICP(ICPResult(0.0, 1, True, 50, 0.01, 0.01, 100), used=True).to_json(), **change}
    with pytest.raises((TypeError, ValueError)):
        ViewICP.from_json(doc)
