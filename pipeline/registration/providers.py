"""The registry of prior providers by name, with the built-in ones registered.

Why a module of its own: :mod:`pipeline.registration.priors` is the interface every stage reads
(:class:`~pipeline.registration.priors.ViewPrior`), and the ``pointcloud`` provider is built on
stages that read it (the posture search, the ICP). The interface therefore cannot pick the default
providers without an import cycle; this module, which imports both sides, does.
"""

from __future__ import annotations

from collections.abc import Callable

from pipeline.body import BodyModel
from pipeline.capture import Capture
from pipeline.registration.errors import RegistrationError
from pipeline.registration.pointcloud_prior import PointCloudPriors
from pipeline.registration.priors import CapturePriors, PriorProvider

#: A provider factory takes the body model being fitted.
ProviderFactory = Callable[[BodyModel], PriorProvider]

_PROVIDERS: dict[str, ProviderFactory] = {
    "capture": lambda _: CapturePriors(),
    "pointcloud": PointCloudPriors,
}


def register_provider(name: str, factory: ProviderFactory) -> None:
    """Make a prior provider available under ``name`` (e.g. ``"sam3d_body"`` where its service runs).

    ``factory(body)`` returns the provider; ``body`` is the model the registration fits.
    """
    _PROVIDERS[name] = factory


def provider_names() -> tuple[str, ...]:
    """The names :func:`get_provider` accepts besides ``auto``, sorted."""
    return tuple(sorted(_PROVIDERS))


def get_provider(name: str, capture: Capture, body: BodyModel) -> PriorProvider:
    """The provider called ``name``; ``auto`` picks ``capture`` when the capture has priors, else ``pointcloud``."""
    if name == "auto":
        name = "capture" if capture.priors else "pointcloud"
    if name == "sam3d_body" and name not in _PROVIDERS:
        raise RegistrationError(
            "the sam3d_body prior provider is not installed here: it needs SAM 3D Body's weights and a GPU service; "
            "send its predictions in the capture's priors/ (provider 'capture') or use 'pointcloud'"
        )
    if name not in _PROVIDERS:
        raise RegistrationError(f"unknown prior provider {name!r}; available: auto, {', '.join(provider_names())}")
    return _PROVIDERS[name](body)


__all__ = ["ProviderFactory", "get_provider", "provider_names", "register_provider"]
