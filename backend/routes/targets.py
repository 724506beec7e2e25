"""Targets and the expert's decisions: list, approve, reject; the audit log; registration result files."""

from __future__ import annotations

from fastapi import APIRouter, Body, Depends, HTTPException, Query
from fastapi.responses import FileResponse

from backend.approvals import ApprovalError, TargetState
from backend.auth import Principal, client_name, require_role
from backend.context import AppContext, get_context
from backend.routes import AUTH_ERRORS, DISK_FULL, ApiRoute, Responses
from backend.schemas import (
    ApprovalInfo,
    ApproveRequest,
    ApproveResult,
    AuditEntry,
    AuditLog,
    ErrorResponse,
    QualityInfo,
    RejectRequest,
    RejectResult,
    TargetInfo,
    TargetList,
)
from pipeline.spec import RESULT_FILES

router = APIRouter(tags=["targets"], route_class=ApiRoute)

_NOT_FOUND: Responses = {404: {"model": ErrorResponse, "description": "no such registration or plane in this session"}}

#: Files whose content the headset token may not read: targets.json holds the proposed,
#: unapproved poses, and the headset only ever receives approved ones.
_EXPERT_ONLY_FILES = frozenset({"targets.json"})

_MEDIA_TYPES = {".json": "application/json", ".ply": "application/octet-stream", ".npz": "application/octet-stream"}


def _info(state: TargetState, role: str) -> TargetInfo:
    t = state.target
    d = t.details
    proposed = role == "expert"  # the headset never sees a pose that was not approved
    return TargetInfo(
        plane=t.plane,
        state=t.state,
        T_world_probe=t.T_world_probe if proposed else None,
        position=d.get("position") if proposed else None,
        wxyz=d.get("wxyz") if proposed else None,
        landmark=d.get("landmark"),
        rule=d.get("rule"),
        on_surface=d.get("on_surface"),
        approval=None if state.approval is None else ApprovalInfo.of(state.approval),
        reason=state.reason,
        updated_at=t.updated_at,
    )


def _http(e: ApprovalError) -> HTTPException:
    return HTTPException(e.status, str(e))


@router.get(
    "/api/sessions/{session_id}/targets",
    response_model=TargetList,
    summary="The targets of the latest (or a given) registration, with their decisions",
    description=(
        "Each plane's proposed probe pose and state (`proposed`, `approved`, `rejected`); an approved target "
        "carries its `approval` (the pose sent to the headset, adjusted or not, and when the headset acknowledged "
        "it). With the headset token the proposed pose fields are null. `quality` is the registration's own "
        "quality check: `ok` false marks a low-confidence registration, whose `reasons` a client shows "
        "prominently. `registration_id` and `quality` are null (and `targets` empty) while the session has no "
        "registration."
    ),
    responses={**AUTH_ERRORS, **_NOT_FOUND},
)
async def list_targets(
    session_id: str,
    registration_id: str | None = Query(None, description="default: the session's latest registration"),
    who: Principal = Depends(require_role("any")),
    ctx: AppContext = Depends(get_context),
) -> TargetList:
    try:
        reg = ctx.approvals.registration(session_id, registration_id)
    except ApprovalError as e:
        raise _http(e) from None
    if reg is None:
        return TargetList(registration_id=None, targets=[])
    states = ctx.approvals.targets(reg)
    return TargetList(
        registration_id=reg.id,
        capture_id=reg.capture_id,
        created_at=reg.created_at,
        quality=QualityInfo(**ctx.approvals.quality(reg)),
        targets=[_info(s, who.role) for s in states],
    )


def _state(ctx: AppContext, session_id: str, registration_id: str, plane: str) -> TargetState:
    reg = ctx.approvals.registration(session_id, registration_id)
    return next(s for s in ctx.approvals.targets(reg) if s.target.plane == plane)


@router.post(
    "/api/sessions/{session_id}/targets/{plane}/approve",
    response_model=ApproveResult,
    summary="Approve a plane's target, optionally with an adjusted pose (expert)",
    description=(
        "Approves the proposed pose, or `T_world_probe` if given (a rigid 4x4 whose position is at most 5 cm from "
        "the proposed one; otherwise 422). The headset is sent `target_approved` (after a `target_withdrawn` of the "
        "plane's previous approval, if any) now or, if it is not connected, when it connects. Idempotent: the same "
        "pose again changes nothing and sends nothing (`created: false`). A target of a low-confidence "
        "registration (`quality.ok` false) needs `override: true` and an `override_reason` (1 to 500 "
        "characters), else 409; the override is stored, audited with the failed checks and sent to the headset "
        "as `override: true`. Audited."
    ),
    responses={
        **AUTH_ERRORS,
        **_NOT_FOUND,
        409: {"model": ErrorResponse, "description": "a low-confidence registration, and no override"},
        422: {"model": ErrorResponse, "description": "not a rigid pose, or too far; an override without a reason"},
        **DISK_FULL,
    },
)
async def approve_target(
    session_id: str,
    plane: str,
    body: ApproveRequest | None = Body(None),
    who: Principal = Depends(require_role("expert")),
    client: str | None = Depends(client_name),
    ctx: AppContext = Depends(get_context),
) -> ApproveResult:
    body = body or ApproveRequest()
    try:
        d = ctx.approvals.approve(
            session_id,
            plane,
            who.actor(client),
            body.T_world_probe,
            body.registration_id,
            override=body.override,
            override_reason=body.override_reason,
        )
    except ApprovalError as e:
        raise _http(e) from None
    out = d.outcome
    return ApproveResult(
        created=out.created,
        approval=ApprovalInfo.of(out.approval),
        superseded=None if out.superseded is None else ApprovalInfo.of(out.superseded),
        sent=d.sent,
    )


@router.post(
    "/api/sessions/{session_id}/targets/{plane}/reject",
    response_model=RejectResult,
    summary="Reject a plane's target (expert)",
    description=(
        "Marks the target rejected, with an optional `reason` for the audit log. If it was approved, the approval "
        "is withdrawn and the headset is sent `target_withdrawn`. Idempotent (`changed: false` the second time). "
        "A rejected target can be approved later."
    ),
    responses={**AUTH_ERRORS, **_NOT_FOUND, **DISK_FULL},
)
async def reject_target(
    session_id: str,
    plane: str,
    body: RejectRequest | None = Body(None),
    who: Principal = Depends(require_role("expert")),
    client: str | None = Depends(client_name),
    ctx: AppContext = Depends(get_context),
) -> RejectResult:
    body = body or RejectRequest()
    try:
        d = ctx.approvals.reject(session_id, plane, who.actor(client), body.reason, body.registration_id)
    except ApprovalError as e:
        raise _http(e) from None
    out = d.outcome
    state = _state(ctx, session_id, out.target.registration_id, plane)
    return RejectResult(
        changed=out.changed,
        target=_info(state, who.role),
        withdrawn=None if out.withdrawn is None else ApprovalInfo.of(out.withdrawn),
        sent=d.sent,
    )


@router.get(
    "/api/sessions/{session_id}/audit",
    response_model=AuditLog,
    summary="The session's audit log (expert)",
    description=(
        "Every decision and delivery in order: who (`actor`, the role; `actor_name`, the person; `client`, the "
        "declared program) approved or rejected which plane of which registration, when, with which pose and "
        "reason, and when the headset acknowledged it."
    ),
    responses=AUTH_ERRORS,
)
async def audit_log(
    session_id: str, who: Principal = Depends(require_role("expert")), ctx: AppContext = Depends(get_context)
) -> AuditLog:
    return AuditLog(session_id=session_id, entries=[AuditEntry.of(a) for a in ctx.storage.list_audit(session_id)])


@router.get(
    "/api/sessions/{session_id}/registrations/{registration_id}/files/{name}",
    response_class=FileResponse,
    tags=["registrations"],
    summary="A file of a registration result",
    description=(
        "`name` is one of " + ", ".join(f"`{n}`" for n in RESULT_FILES) + " (formats in docs/conventions.md); "
        "anything else is 404. `targets.json` holds the proposed poses and needs the expert token (403 for the "
        "headset)."
    ),
    responses={
        200: {"content": {"application/json": {}, "application/octet-stream": {}}, "description": "the file"},
        **AUTH_ERRORS,
        404: {"model": ErrorResponse},
    },
)
async def registration_file(
    session_id: str,
    registration_id: str,
    name: str,
    who: Principal = Depends(require_role("any")),
    ctx: AppContext = Depends(get_context),
) -> FileResponse:
    reg = ctx.storage.get_registration(registration_id)
    if reg is None or reg.session_id != session_id:
        raise HTTPException(404, f"no registration {registration_id} in this session")
    if name not in RESULT_FILES:
        raise HTTPException(404, f"no file {name!r}; a registration result has {', '.join(RESULT_FILES)}")
    if name in _EXPERT_ONLY_FILES and who.role != "expert":
        raise HTTPException(
            403,
            f"{name} holds unapproved targets and needs the expert token; "
            "the headset receives approved targets on the data channel",
        )
    path = ctx.storage.abspath(reg.path) / name
    if not path.is_file():
        raise HTTPException(404, f"registration {registration_id} has no {name}")
    return FileResponse(
        path,
        media_type=_MEDIA_TYPES.get(path.suffix, "application/octet-stream"),
        filename=name,
        content_disposition_type="inline",
    )
