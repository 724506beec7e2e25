"""Patient registration: priors → depth-constrained ICP → fusion → prior fit → segmentation → body fit,
then the thoracic skeleton and the probe targets (paper, Methods).

``register(capture)`` runs it all and returns a :class:`RegistrationResult`;
``result.save(dir)`` writes the result format of docs/conventions.md and
``load_result(dir)`` reads it back.
"""

from __future__ import annotations

import time

from pipeline.anatomy import fit_thoracic_skeleton
from pipeline.body import BodyModel
from pipeline.capture import Capture
from pipeline.guidance import place_probes
from pipeline.progress import ProgressCallback
from pipeline.registration.config import (
    FitConfig,
    ICPConfig,
    PriorFitConfig,
    RegistrationConfig,
    SegmentationConfig,
)
from pipeline.registration.errors import RegistrationError
from pipeline.registration.icp import ViewICP
from pipeline.registration.pipeline import BodyRegistration, estimate_posture, register_body
from pipeline.registration.priors import PriorProvider, ViewPrior
from pipeline.registration.providers import get_provider, provider_names, register_provider
from pipeline.registration.result import RegistrationResult, ResultError, load_result
from pipeline.spec import MODES

# Share of the whole run taken by the registration stages (the rest: anatomy and guidance).
_BODY_SHARE = 0.95


def register(
    capture: Capture,
    config: RegistrationConfig | None = None,
    progress: ProgressCallback | None = None,
    body: BodyModel | None = None,
) -> RegistrationResult:
    """Register the patient in ``capture`` and derive the probe targets.

    Args:
        capture: A validated capture (see :func:`pipeline.capture.load_capture`).
        config: What to run; defaults to the full pipeline on the capture's priors.
        progress: ``progress(stage, fraction)``, called often; it may raise to abort.
        body: A body model instance to fit (default: ``config.body_model``).

    Raises:
        RegistrationError: when the capture cannot be registered; the message says why.
    """
    config = config or RegistrationConfig()
    report = progress or (lambda stage, fraction: None)
    reg = register_body(capture, config, lambda s, f: report(s, f * _BODY_SHARE), body)
    timings = dict(reg.timings)
    report("anatomy", _BODY_SHARE)
    t = time.perf_counter()
    skeleton = fit_thoracic_skeleton(reg.body)
    timings["anatomy"] = time.perf_counter() - t
    report("guidance", 0.98)
    t = time.perf_counter()
    targets = place_probes(reg.body, skeleton, reg.posture, preset=config.guidance_preset)
    timings["guidance"] = time.perf_counter() - t
    report("done", 1.0)
    return RegistrationResult(
        body_model=reg.body_model,
        params=reg.params,
        body=reg.body,
        posture=reg.posture,
        skeleton=skeleton,
        targets=targets,
        point_labels=reg.point_labels,
        orphans=reg.orphans,
        icp={view: ViewICP(r, used=view not in reg.rejected_views) for view, r in reg.icp.items()},
        residuals=reg.residuals,
        timings=timings,
        config=config.to_json(),
        warnings=reg.warnings
        + (
            []
            if reg.quality is None or reg.quality.ok
            else [f"low-confidence registration: {r}" for r in reg.quality.reasons]
        ),
        simulation=capture.is_simulation,
        quality=None if reg.quality is None else reg.quality.to_json(),
    )


__all__ = [
    "BodyRegistration",
    "FitConfig",
    "ICPConfig",
    "MODES",
    "PriorFitConfig",
    "PriorProvider",
    "RegistrationConfig",
    "RegistrationError",
    "RegistrationResult",
    "ResultError",
    "SegmentationConfig",
    "ViewPrior",
    "estimate_posture",
    "get_provider",
    "load_result",
    "provider_names",
    "register",
    "register_body",
    "register_provider",
]
