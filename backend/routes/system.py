"""``GET /api/health`` and ``GET /api/spec``: the endpoints without a token."""

from __future__ import annotations

import time
from importlib.metadata import PackageNotFoundError, version

from fastapi import APIRouter, Request

from backend.routes import ApiRoute
from backend.schemas import Health, PlaneSpec, Spec
from backend.settings import Settings
from pipeline import spec
from pipeline.guidance import RULES, marker_description

router = APIRouter(tags=["system"], route_class=ApiRoute)


def _version() -> str:
    try:
        return version("pipg")
    except PackageNotFoundError:
        return "unknown"


@router.get("/api/health", response_model=Health, summary="Liveness check (no token)")
async def health() -> Health:
    return Health(version=_version(), time=time.time())


@router.get("/api/spec", response_model=Spec, summary="The modes, postures, planes, states and limits in use")
async def get_spec(request: Request) -> Spec:
    """What clients would otherwise copy by hand: the expert page takes its plane titles from here.

    Open, as the health check is: it names nothing of a patient or a session.
    """
    settings: Settings = request.app.state.settings
    return Spec(
        modes=list(spec.MODES),
        priors=list(spec.PRIORS),
        presets=list(spec.PRESETS),
        default_preset=spec.DEFAULT_PRESET,
        postures=list(spec.POSTURES),
        planes=[
            PlaneSpec(plane=p, title=t, marker=marker_description(p), expected_view=RULES[p].expected_view)
            for p, t in spec.PLANE_TITLES.items()
        ],
        job_states=list(spec.JOB_STATES),
        target_states=list(spec.TARGET_STATES),
        result_files=list(spec.RESULT_FILES),
        max_adjustment_m=settings.max_adjustment_m,
    )
