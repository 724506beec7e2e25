"""``GET /api/health``: the one endpoint without a token."""

from __future__ import annotations

import time
from importlib.metadata import PackageNotFoundError, version

from fastapi import APIRouter

from backend.routes import ApiRoute
from backend.schemas import Health

router = APIRouter(tags=["system"], route_class=ApiRoute)


def _version() -> str:
    try:
        return version("pipg")
    except PackageNotFoundError:
        return "unknown"


@router.get("/api/health", response_model=Health, summary="Liveness check (no token)")
async def health() -> Health:
    return Health(version=_version(), time=time.time())
