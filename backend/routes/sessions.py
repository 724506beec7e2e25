"""Sessions: create (operator), inspect (either role), delete (expert); named tokens (the issuer);
the records of deleted sessions (operator)."""

from __future__ import annotations

from dataclasses import replace
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, Response
from fastapi.security.utils import get_authorization_scheme_param

from backend import retention
from backend.auth import (
    OPERATOR,
    Principal,
    check_operator,
    client_name,
    new_token,
    require_issuer,
    require_operator,
    require_role,
    token_digest,
)
from backend.context import AppContext, get_context
from backend.routes import AUTH_ERRORS, DISK_FULL, ApiRoute, authenticates
from backend.schemas import (
    CaptureInfo,
    DeletedSessionInfo,
    DeletedSessionList,
    ErrorResponse,
    HeadsetInfo,
    JobInfo,
    PoseInfo,
    RegistrationInfo,
    SessionCreate,
    SessionCreated,
    SessionInfo,
    SessionRecordExport,
    TokenIssue,
    TokenIssued,
    VideoTrackInfo,
)
from backend.storage import Actor

router = APIRouter(tags=["sessions"], route_class=ApiRoute)


@authenticates
def operator_if_configured(request: Request) -> None:
    """A FastAPI dependency: the operator token where the server has one (creation is open otherwise).

    Why not the bearer scheme as a dependency: that would mark the route as needing a token in
    the OpenAPI schema, which is true only with an operator token (the app marks it then).
    """
    scheme, token = get_authorization_scheme_param(request.headers.get("Authorization"))
    check_operator(request.app.state.settings.operator_token, token if scheme.lower() == "bearer" else None)


def _operator_errors(missing: str, wrong: str) -> dict[int | str, dict[str, Any]]:
    """The documented 401 (``missing``: no token) and 403 (``wrong``: not the operator's) of an operator route."""
    return {401: {"model": ErrorResponse, "description": missing}, 403: {"model": ErrorResponse, "description": wrong}}


_OPERATOR_TOKEN_ERRORS = _operator_errors("no operator token, on a server that has one", "a wrong operator token")


def _fresh_token() -> tuple[str, str]:
    """A new bearer token and its SHA-256 digest: the caller shows the token once and stores only the digest."""
    token = new_token()
    return token, token_digest(token)


@router.post(
    "/api/sessions",
    response_model=SessionCreated,
    status_code=201,
    summary="Create a session and its two tokens",
    description=(
        "Returns the session id, the headset token and the expert token; the tokens are shown only "
        "here. Needs no token unless the server runs with an operator token (`--operator-token`, "
        "`PIPG_OPERATOR_TOKEN`), in which case send it as the bearer token."
    ),
    responses={**_OPERATOR_TOKEN_ERRORS, **DISK_FULL},
)
async def create_session(
    client: Annotated[str | None, Depends(client_name)],
    body: SessionCreate | None = Body(None),
    _operator: None = Depends(operator_if_configured),
    ctx: AppContext = Depends(get_context),
) -> SessionCreated:
    (headset, headset_digest), (expert, expert_digest) = _fresh_token(), _fresh_token()
    rec = ctx.storage.create_session(
        headset_digest,
        expert_digest,
        body.label if body else None,
        created_by=Actor(OPERATOR.role, OPERATOR.name, client),
    )
    return SessionCreated(id=rec.id, headset_token=headset, expert_token=expert, created_at=rec.created_at)


@router.post(
    "/api/sessions/{session_id}/tokens",
    response_model=TokenIssued,
    status_code=201,
    summary="Issue a token to a named person (operator, or the session's own expert token)",
    description=(
        "Returns a new token with the role `role` (default `expert`) for the person `name`; the token is shown only "
        "here (the server stores its SHA-256 digest). Everything it does is audited under that name (`actor_name`). "
        "Issued with the operator token on a server that has one; otherwise with the session's own expert token "
        "(the credential its creator received). A named token cannot issue tokens (403). Audited as `token_issued`."
    ),
    responses={**AUTH_ERRORS, 404: {"model": ErrorResponse, "description": "no such session"}, **DISK_FULL},
)
async def issue_token(
    session_id: str,
    body: TokenIssue,
    issuer: Annotated[Actor, Depends(require_issuer)],
    client: Annotated[str | None, Depends(client_name)],
    ctx: Annotated[AppContext, Depends(get_context)],
) -> TokenIssued:
    token, digest = _fresh_token()
    try:
        rec = ctx.storage.issue_token(session_id, digest, body.role, body.name, replace(issuer, client=client))
    except KeyError:  # deleted between the check and here
        raise HTTPException(404, f"no such session {session_id}") from None
    return TokenIssued(
        id=rec.id, session_id=session_id, name=rec.name, role=body.role, token=token, created_at=rec.created_at
    )


def _headset_info(ctx: AppContext, session_id: str) -> tuple[HeadsetInfo, dict[str, VideoTrackInfo]]:
    link = ctx.hub.headset(session_id)
    experts = len(ctx.hub.experts(session_id))
    if link is None:
        lost_at = ctx.hub.lost_at(session_id)
        return HeadsetInfo(
            connected=False, connection_state=None if lost_at is None else "lost", lost_at=lost_at, experts=experts
        ), {}
    ch = link.channel
    cam = None if ch.camera_pose is None else PoseInfo(t=ch.camera_pose.t, T=ch.camera_pose.T_world_camera.tolist())
    probe = None if ch.probe_pose is None else PoseInfo(t=ch.probe_pose.t, T=ch.probe_pose.T_world_probe.tolist())
    info = HeadsetInfo(
        connected=link.state == "connected",
        connection_state=link.state,
        data_channel_open=ch.is_open,
        tracks=link.roles(),
        camera_pose=cam,
        probe_pose=probe,
        client=ch.hello.client if ch.hello else None,
        experts=experts,
    )
    video = {role: VideoTrackInfo(**vars(s)) for role, s in link.video_stats().items()}
    return info, video


@router.get(
    "/api/sessions/{session_id}",
    response_model=SessionInfo,
    summary="Session state: captures, jobs, registrations, headset link and video",
    responses={**AUTH_ERRORS, 404: {"model": ErrorResponse}},
)
async def get_session(
    session_id: str, who: Principal = Depends(require_role("any")), ctx: AppContext = Depends(get_context)
) -> SessionInfo:
    rec = ctx.storage.get_session(session_id)
    if rec is None:  # deleted between the token check and here
        raise HTTPException(404, f"no session {session_id}")
    headset, video = _headset_info(ctx, session_id)
    jobs = [ctx.jobs.get(j.id) or j for j in ctx.storage.list_jobs(session_id)]
    return SessionInfo(
        id=rec.id,
        created_at=rec.created_at,
        label=rec.label,
        role=who.role,
        captures=[CaptureInfo.of(c) for c in ctx.storage.list_captures(session_id)],
        jobs=[JobInfo.of(j) for j in jobs],
        registrations=[
            RegistrationInfo.of(r, ctx.approvals.quality(r)) for r in ctx.storage.list_registrations(session_id)
        ],
        headset=headset,
        video=video,
    )


@router.delete(
    "/api/sessions/{session_id}",
    status_code=204,
    summary="End a session: close its peers, cancel its jobs, delete its data",
    description=(
        "The session's record stays: a tombstone (label, times, who deleted it) and its whole audit log, "
        "which the operator reads at `GET /api/deleted-sessions/{id}`."
    ),
    responses={**AUTH_ERRORS, **DISK_FULL},
)
async def delete_session(
    session_id: str,
    who: Annotated[Principal, Depends(require_role("expert"))],
    client: Annotated[str | None, Depends(client_name)],
    ctx: Annotated[AppContext, Depends(get_context)],
) -> Response:
    ctx.jobs.cancel_session(session_id)
    await ctx.hub.close_session(session_id)
    ctx.announced_captures.pop(session_id, None)
    ctx.storage.delete_session(session_id, who.actor(client))
    return Response(status_code=204)


_OPERATOR_ERRORS = _operator_errors("no bearer token", "not the operator token, or a server without one")


@router.get(
    "/api/deleted-sessions",
    response_model=DeletedSessionList,
    summary="The tombstones of deleted sessions (operator)",
    description="Needs the operator token; a server without one answers 403 (read the records with `pipg audit`).",
    responses=_OPERATOR_ERRORS,
)
async def deleted_sessions(
    operator: Annotated[Actor, Depends(require_operator)], ctx: Annotated[AppContext, Depends(get_context)]
) -> DeletedSessionList:
    return DeletedSessionList(sessions=[DeletedSessionInfo.of(d) for d in ctx.storage.list_deleted_sessions()])


@router.get(
    "/api/deleted-sessions/{session_id}",
    response_model=SessionRecordExport,
    summary="A deleted session's record: its tombstone and full audit log, as JSON or CSV (operator)",
    description=(
        "`format=json` (default): `{format, version, session, entries}`; `format=csv`: one row per audit entry "
        "(columns " + ", ".join(retention.CSV_COLUMNS) + "; `details` as JSON)."
    ),
    responses={
        200: {
            "content": {"application/json": {}, "text/csv": {"schema": {"type": "string"}}},
            "description": "the record",
        },
        **_OPERATOR_ERRORS,
        404: {"model": ErrorResponse, "description": "no deleted session with this id"},
    },
)
async def deleted_session_record(
    session_id: str,
    operator: Annotated[Actor, Depends(require_operator)],
    ctx: Annotated[AppContext, Depends(get_context)],
    format: Annotated[Literal["json", "csv"], Query(description="json (default) or csv")] = "json",
) -> SessionRecordExport | Response:
    record = retention.session_record(ctx.storage, session_id)
    if record is None:
        live = ctx.storage.get_session(session_id) is not None
        raise HTTPException(
            404,
            f"session {session_id} is not deleted (its audit is at /api/sessions/{{id}}/audit)"
            if live
            else f"no deleted session {session_id}",
        )
    if format == "csv":
        return Response(
            retention.record_csv(record),
            media_type="text/csv; charset=utf-8",
            headers={"Content-Disposition": f'attachment; filename="pipg-session-{session_id}.csv"'},
        )
    return record
