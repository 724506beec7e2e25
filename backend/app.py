"""The PIPG service: a FastAPI app (run by uvicorn, ``pipg serve``).

:func:`create_app` builds the app from :class:`~backend.settings.Settings`; its
parts (store, job runner, WebRTC hub, see :mod:`backend.context`) start in the
app's lifespan, i.e. when uvicorn starts serving, and stop with it. A new app on
the same data directory continues with everything the last one stored.
The protocol is documented for client authors in docs/protocol.md; the OpenAPI
schema is at ``/openapi.json`` (interactive at ``/docs``).
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import iter_route_contexts
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.body_limit import MAX_BODY_SIZE_SCOPE_KEY

from backend.captures import UploadSlots
from backend.context import AppContext
from backend.http_errors import ConsoleMount, JsonTooLarge, allowed_methods, too_large_message, validation_issues
from backend.registrations import RegisterFn
from backend.routes import captures, jobs, scene, sessions, system, targets, webrtc
from backend.scenes import SceneRegistry, SceneRequests, SceneTickets
from backend.settings import Settings
from backend.storage import StorageFull
from pipeline.errors import PipgError

log = logging.getLogger(__name__)

#: The expert console's static files (index.html...), served at ``/`` when present.
STATIC_DIR = Path(__file__).resolve().parents[1] / "static"

DESCRIPTION = """\
Patient registration and initial probe placement guidance for tele-ultrasound.

A **session** joins one headset and remote experts. Create it with `POST /api/sessions`;
the answer holds a **headset token** and an **expert token**, sent as
`Authorization: Bearer <token>`. Every endpoint but `/api/health` and `/api/spec` needs one of them:
401 for a missing or unknown token, 403 for another session's token or the wrong role.
Errors answer `{"detail": "<reason>"}`.

The headset uploads captures, connects over WebRTC (two video tracks and the `pipg`
data channel; non-trickle offer/answer) and receives job progress and approved
targets on the data channel. The expert registers a capture, approves or rejects
each plane's proposed target (optionally adjusting its pose) and reads the audit log.
See docs/protocol.md for the full protocol; `pipg headset-sim` is a reference headset.
"""

TAGS = [
    {"name": "system", "description": "Health."},
    {"name": "sessions", "description": "A session, its two tokens and its state."},
    {"name": "captures", "description": "Capture uploads from the headset."},
    {"name": "registrations", "description": "Registering a capture: a job whose result holds the targets."},
    {"name": "jobs", "description": "Long-running jobs: state, progress stream, cancellation."},
    {"name": "targets", "description": "Proposed probe targets, the expert's approvals and rejections, the audit log."},
    {"name": "webrtc", "description": "Signalling for the headset link and expert viewers."},
    {
        "name": "scene",
        "description": "The session's 3D scene (viser), proxied: its client page, tickets, its websocket.",
    },
]


def create_app(
    settings: Settings, *, register: RegisterFn | None = None, static_dir: Path | None = STATIC_DIR
) -> FastAPI:
    """The service for ``settings``.

    Args:
        settings: Data directory, limits, WebRTC options.
        register: The registration function (``register(capture, config=..., progress=...) -> result``
            with ``result.save(dir)``, see :mod:`backend.registrations`); default
            ``pipeline.registration.register``.
        static_dir: Directory served at ``/`` (the expert console) if it exists.
    """

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        ctx = await AppContext.start(settings, register)
        app.state.pipg = ctx
        try:
            yield
        finally:
            await ctx.stop()

    app = FastAPI(
        title="PIPG",
        version=_version(),
        description=DESCRIPTION,
        openapi_tags=TAGS,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.upload_slots = UploadSlots(settings.max_concurrent_uploads)
    app.add_middleware(JsonTooLarge)
    # Outside the lifespan: whoever runs a console in this process registers it, before or after start-up.
    app.state.scenes = SceneRegistry()
    app.state.scene_tickets = SceneTickets()
    app.state.scene_requests = SceneRequests()

    @app.exception_handler(PipgError)
    async def pipg_error(request: Request, exc: PipgError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        # Not FastAPI's own handler: it echoes the offending input (megabytes of it, or NaN, which
        # JSON cannot render: a 500 instead of a 422).
        return JSONResponse({"detail": validation_issues(exc.errors())}, status_code=422)

    @app.exception_handler(StorageFull)
    async def storage_full(request: Request, exc: StorageFull) -> JSONResponse:
        log.error("%s %s: %s", request.method, request.url.path, exc)
        return JSONResponse({"detail": str(exc)}, status_code=507)

    @app.exception_handler(413)
    async def too_large(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail
        if detail == "Content Too Large":  # the framework's body limit, which names no limit
            detail = too_large_message(request.scope.get(MAX_BODY_SIZE_SCOPE_KEY, settings.max_json_bytes))
        return JSONResponse({"detail": detail}, status_code=413, headers=exc.headers)

    @app.exception_handler(405)
    async def method_not_allowed(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # Outside the API only the console's files answer 405, and they allow GET and HEAD.
        allowed = allowed_methods(app.router.routes, request.url.path) or ["GET", "HEAD"]
        return JSONResponse(
            {"detail": f"{request.method} is not allowed here; allowed: {', '.join(allowed)}"},
            status_code=405,
            headers={"Allow": ", ".join(allowed)},
        )

    for module in (system, sessions, captures, jobs, targets, webrtc, scene):
        # Bodies are counted as they stream in, whatever Content-Length says (FastAPI's limit, per route so
        # that JsonTooLarge sees its answer). A capture upload is the one large body, with its own limit.
        limit = settings.max_upload_bytes if module is captures else settings.max_json_bytes
        app.include_router(module.router, max_body_size=limit)
    if static_dir is not None and static_dir.is_dir():
        app.router.routes.append(ConsoleMount("/", app=StaticFiles(directory=static_dir, html=True), name="console"))
    if settings.operator_token is not None:
        _document_operator_token(app)
    return app


def _document_operator_token(app: FastAPI) -> None:
    """Mark session creation as needing a bearer token (the operator's) in the OpenAPI schema.

    Why here: the route is open unless the server has an operator token, so only the app,
    which knows its settings, can say which.
    """
    build = app.openapi
    paths = [r.path for r in iter_route_contexts(app.routes) if r.endpoint is sessions.create_session]

    def openapi() -> dict[str, Any]:
        schema = app.openapi_schema
        if schema is None:
            schema = build()  # FastAPI's, which keeps it in app.openapi_schema
            for path in paths:
                schema["paths"][path]["post"]["security"] = [{"HTTPBearer": []}]
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _version() -> str:
    from backend.routes.system import _version as v

    return v()
