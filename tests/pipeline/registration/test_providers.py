"""The prior-provider registry: the built-in providers are registered, ``auto`` picks one, deployments add theirs."""

from __future__ import annotations

import dataclasses

import pytest

from pipeline.registration import providers
from pipeline.registration.errors import RegistrationError
from pipeline.registration.pointcloud_prior import PointCloudPriors
from pipeline.registration.priors import CapturePriors
from pipeline.registration.providers import (
    get_provider,
    provider_names,
    register_provider,
)


@pytest.fixture
def isolated_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    """A registration made by a test stays in that test (other tests compare the names with the service's)."""
    monkeypatch.setattr(providers, "_PROVIDERS", dict(providers._PROVIDERS))


def test_the_built_in_providers_are_registered(supine_case, anny):
    assert provider_names() == ("capture", "pointcloud")
    assert isinstance(get_provider("capture", supine_case.capture, anny), CapturePriors)
    pointcloud = get_provider("pointcloud", supine_case.capture, anny)
    assert isinstance(pointcloud, PointCloudPriors) and pointcloud.body is anny


def test_auto_takes_the_capture_priors_when_there_are_some(supine_case, anny):
    assert get_provider("auto", supine_case.capture, anny).name == "capture"
    bare = dataclasses.replace(supine_case.capture, priors=())
    assert get_provider("auto", bare, anny).name == "pointcloud"


@pytest.mark.usefixtures("isolated_registry")
def test_a_deployment_registers_its_own_provider(supine_case, anny):
    with pytest.raises(RegistrationError, match="sam3d_body prior provider is not installed"):
        get_provider("sam3d_body", supine_case.capture, anny)
    register_provider("sam3d_body", lambda _body: CapturePriors())
    assert provider_names() == ("capture", "pointcloud", "sam3d_body")
    assert isinstance(get_provider("sam3d_body", supine_case.capture, anny), CapturePriors)
    with pytest.raises(
        RegistrationError, match=r"unknown prior provider 'magic'; available: auto, capture, pointcloud, sam3d_body"
    ):
        get_provider("magic", supine_case.capture, anny)
