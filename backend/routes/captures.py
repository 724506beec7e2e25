"""``POST /api/sessions/{id}/captures``: the headset uploads a capture .zip; ``GET .../captures/{capture_id}``
gives it back (the expert console shows its point cloud and camera views)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse

from backend.auth import Principal, require_role
from backend.captures import FORM_FIELD, receive_capture
from backend.context import AppContext, get_context
from backend.routes import AUTH_ERRORS, DISK_FULL, ApiRoute
from backend.schemas import CaptureCreated, CaptureInfo, ErrorResponse

router = APIRouter(tags=["captures"], route_class=ApiRoute)

_BODY = {
    "requestBody": {
        "required": True,
        "description": "The capture .zip (format in docs/conventions.md), raw or as a multipart file field.",
        "content": {
            "application/zip": {"schema": {"type": "string", "format": "binary"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": [FORM_FIELD],
                    "properties": {FORM_FIELD: {"type": "string", "format": "binary"}},
                }
            },
        },
    }
}


@router.post(
    "/api/sessions/{session_id}/captures",
    response_model=CaptureCreated,
    status_code=201,
    summary="Upload a capture (.zip)",
    description=(
        "Validated like `pipg check`; only a valid capture is stored. Errors: 400 empty or malformed body, "
        "408 no data for 30 s (the connection is closed), 413 larger than the server's limit, 415 wrong content "
        "type, 422 not a valid capture (the reason is in `detail`), 503 too many uploads at once (retry after "
        "`Retry-After` seconds), 507 the server's disk is full. A refused upload leaves nothing behind."
    ),
    openapi_extra=_BODY,
    responses={
        **AUTH_ERRORS,
        400: {"model": ErrorResponse},
        408: {"model": ErrorResponse, "description": "the upload stalled (no data for the read timeout)"},
        413: {"model": ErrorResponse},
        415: {"model": ErrorResponse},
        422: {"model": ErrorResponse},
        503: {
            "model": ErrorResponse,
            "description": "too many uploads at once; retry after `Retry-After` seconds",
            "headers": {"Retry-After": {"description": "seconds", "schema": {"type": "integer"}}},
        },
        **DISK_FULL,
    },
)
async def upload_capture(
    session_id: str,
    request: Request,
    who: Principal = Depends(require_role("headset")),
    ctx: AppContext = Depends(get_context),
) -> CaptureCreated:
    rec = await receive_capture(
        request,
        ctx.storage,
        session_id,
        ctx.settings.max_upload_bytes,
        ctx.settings.capture_limits,
        read_timeout_s=ctx.settings.upload_read_timeout_s,
        slots=request.app.state.upload_slots,
    )
    return CaptureCreated(capture_id=rec.id, capture=CaptureInfo.of(rec))


@router.get(
    "/api/sessions/{session_id}/captures/{capture_id}",
    response_class=FileResponse,
    summary="Download a capture (.zip)",
    description="The capture .zip exactly as uploaded (its `sha256` is in the session's `captures`).",
    responses={
        200: {"content": {"application/zip": {}}, "description": "the capture .zip"},
        **AUTH_ERRORS,
        404: {"model": ErrorResponse},
    },
)
async def download_capture(
    session_id: str,
    capture_id: str,
    who: Principal = Depends(require_role("any")),
    ctx: AppContext = Depends(get_context),
) -> FileResponse:
    rec = ctx.storage.get_capture(capture_id)
    if rec is None or rec.session_id != session_id:
        raise HTTPException(404, f"no capture {capture_id} in this session")
    return FileResponse(ctx.storage.abspath(rec.path), media_type="application/zip", filename=f"{capture_id}.zip")
