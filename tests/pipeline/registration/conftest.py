import dataclasses

import pytest

from pipeline.registration import RegistrationConfig, register, register_body
from pipeline.synthetic.generate import preset, synthesize


@pytest.fixture(scope="session")
def supine_case():
    return synthesize(preset("small", posture="supine", seed=7))


@pytest.fixture(scope="session")
def lateral_case():
    return synthesize(preset("small", posture="left_lateral", seed=8))


@pytest.fixture(scope="session")
def supine_result(supine_case):
    """The full registration of the small supine capture (shared: it takes seconds)."""
    return register(supine_case.capture)


@pytest.fixture(scope="session")
def body_registrations(supine_case, lateral_case):
    """The registration stages alone (no guidance) on both captures, with their intermediate outputs."""
    return {case.config.posture: (case, register_body(case.capture)) for case in (supine_case, lateral_case)}


@pytest.fixture(scope="session")
def pointcloud_results(supine_case, lateral_case):
    """The registration stages on both captures with their priors removed: the point cloud alone."""
    out = {}
    for case in (supine_case, lateral_case):
        bare = dataclasses.replace(case.capture, priors=(), posture_hint=None)
        out[case.config.posture] = (case, register_body(bare, RegistrationConfig(priors="pointcloud")))
    return out
