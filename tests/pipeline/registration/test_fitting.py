"""The fit loop: its terms, its parameter groups and its refusals, on the real body model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.body import POSE_JOINTS, load_body_model
from pipeline.registration import config, posture_search
from pipeline.registration.fitting import (
    AXIAL_JOINTS,
    EVERYTHING,
    GLOBAL,
    TORSO,
    FitSettings,
    JointTargets,
    PosePrior,
    PosePull,
    ScanTerm,
    ShapePenalty,
    Stage,
    SurfaceTerm,
    fit,
)

SETTINGS = FitSettings(huber_k=0.015)
UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny")


@pytest.fixture(scope="module")
def rest(body):
    """The default body and its surface: the target every test moves the start away from."""
    params = body.default_params()
    return params, body.posed(params)


def _shifted(params, offset):
    start = params.detach()
    start.translation = start.translation + torch.tensor([offset], dtype=start.translation.dtype)
    return start


def test_the_global_stage_recovers_a_translation(body, rest):
    params, posed = rest
    target = SurfaceTerm("bparts", posed.vertices[::10], posed.part_labels[::10], 1.0)
    start = _shifted(params, [0.04, -0.03, 0.02])
    fitted, log = fit(body, start, [target], [Stage("global", 25, 0.01, GLOBAL)], SETTINGS)
    assert float((fitted.translation - params.translation).abs().max()) < 0.01
    assert log.stages["global"][1] < 0.2 * log.stages["global"][0]
    assert torch.equal(fitted.pose, params.pose) and torch.equal(fitted.shape, params.shape), "only global moves"


def test_the_torso_stage_moves_the_spine_but_not_the_limbs(body, rest):
    params, posed = rest
    start = params.detach()
    start.pose = start.pose + 0.05  # every joint a little off: the gradient reaches both groups
    target = SurfaceTerm("bparts", posed.vertices, posed.part_labels, 1.0)
    fitted, _ = fit(body, start, [target], [Stage("torso", 5, 0.01, TORSO)], SETTINGS)
    axial = np.array([n in AXIAL_JOINTS for n in POSE_JOINTS])
    moved = (fitted.pose - start.pose).abs().amax(-1)[0].numpy() > 0
    assert moved[axial].any() and not moved[~axial].any()


def test_the_breakdown_names_every_active_term_in_order(body, rest):
    params, posed = rest
    terms = [
        SurfaceTerm("bparts", posed.vertices, posed.part_labels, 1.0),
        ScanTerm("scan", posed.vertices, np.tile(UP, (len(posed.vertices), 1)), UP, 0.12, 1.0),
        PosePull(params.pose, 0.0),  # zero weight: left out
        PosePrior(0.01),
        ShapePenalty(0.01),
        JointTargets(posed.joints, 1.0),
    ]
    _, log = fit(body, _shifted(params, [0.01, 0.0, 0.0]), terms, [Stage("all", 2, 0.01, EVERYTHING)], SETTINGS)
    assert list(log.terms) == ["bparts", "scan", "pose_prior", "shape", "joints"]


def test_a_scan_term_without_correspondences_adds_nothing(body, rest):
    params, posed = rest
    far = ScanTerm("scan", posed.vertices + [5.0, 0.0, 0.0], np.tile(UP, (len(posed.vertices), 1)), UP, 0.05, 1.0)
    near = SurfaceTerm("bparts", posed.vertices, posed.part_labels, 1.0)
    _, log = fit(body, params, [near, far], [Stage("global", 2, 0.01, GLOBAL)], SETTINGS)
    assert "scan" not in log.terms and log.terms["bparts"] >= 0


def test_two_terms_of_one_name_are_refused(body, rest):
    """The breakdown is keyed by name: a second term of the same name used to replace the first
    in the loss as well, silently dropping it from the fit."""
    params, posed = rest
    half = len(posed.vertices) // 2
    terms = [SurfaceTerm("bparts", v, None, 1.0) for v in (posed.vertices[:half], posed.vertices[half:])]
    with pytest.raises(ValueError, match="distinct names.*bparts"):
        fit(body, params, terms, [Stage("global", 1, 0.01, GLOBAL)], SETTINGS)


def test_the_prior_free_refine_reads_its_numbers_from_the_configuration():
    assert posture_search.SearchConfig is config.SearchConfig
    refine = config.SearchConfig()
    assert refine.refine_iterations == (10, 20) and refine.refine_learning_rates == (0.02, 0.01)
    assert (refine.refine_huber, refine.refine_w_support, refine.refine_max_points) == (0.02, 10.0, 3000)
