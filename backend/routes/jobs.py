"""Jobs: state, server-sent events, cancellation; and starting a registration."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator

from fastapi import APIRouter, Body, Depends, HTTPException
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from backend.auth import Principal, client_name, require_role
from backend.context import AppContext, get_context
from backend.jobs import JobNotFound
from backend.registrations import RegistrationOptions, RegistrationRequestError, RegistrationUnavailable
from backend.routes import AUTH_ERRORS, DISK_FULL, ApiRoute
from backend.schemas import ErrorResponse, JobInfo, RegistrationRequest

router = APIRouter(tags=["jobs"], route_class=ApiRoute)

#: Seconds between SSE keep-alive comments (proxies drop idle streams).
HEARTBEAT_S = 15.0


def _job(ctx: AppContext, job_id: str) -> JobInfo:
    rec = ctx.jobs.get(job_id)
    if rec is None:
        raise HTTPException(404, f"no job {job_id}")
    return JobInfo.of(rec)


@router.post(
    "/api/sessions/{session_id}/registrations",
    response_model=JobInfo,
    status_code=202,
    tags=["registrations"],
    summary="Start registering a capture (a job)",
    description=(
        "Queues a registration job for `capture_id` (default: the session's latest capture) with the optional "
        "`mode`, `priors` and `preset` and returns it (`job_id`, state `queued`). Follow it with "
        "`GET /api/jobs/{job_id}`, its event stream, or the headset's `job_progress` messages; when it is done "
        "its `result` holds the `registration_id`, and the headset gets `registration_ready`. "
        "Errors: 404 unknown capture, 409 no capture yet, 422 a bad option or combination (`rgb_only` needs RGB "
        "priors: not `priors: pointcloud`, nor a capture without priors; `priors: capture` needs a capture with "
        "some), 503 no pipeline in this build."
    ),
    responses={
        **AUTH_ERRORS,
        404: {"model": ErrorResponse},
        409: {"model": ErrorResponse},
        422: {"model": ErrorResponse, "description": "a bad option, or options this capture cannot satisfy"},
        503: {"model": ErrorResponse},
        **DISK_FULL,
    },
)
async def start_registration(
    session_id: str,
    body: RegistrationRequest | None = Body(None),
    who: Principal = Depends(require_role("any")),
    client: str | None = Depends(client_name),
    ctx: AppContext = Depends(get_context),
) -> JobInfo:
    body = body or RegistrationRequest()
    options = RegistrationOptions(mode=body.mode, priors=body.priors, preset=body.preset)
    try:
        await run_in_threadpool(ctx.registrations.resolve)  # the pipeline's import must not block the loop
        rec = ctx.registrations.start(
            session_id, body.capture_id, options, requested_by=who.actor(client), client=client
        )
    except RegistrationRequestError as e:
        raise HTTPException(e.status, str(e)) from None
    except RegistrationUnavailable as e:
        raise HTTPException(503, str(e)) from None
    return JobInfo.of(rec)


@router.get(
    "/api/jobs/{job_id}",
    response_model=JobInfo,
    summary="A job's state and progress",
    responses={**AUTH_ERRORS, 404: {"model": ErrorResponse}},
)
async def get_job(
    job_id: str, who: Principal = Depends(require_role("any")), ctx: AppContext = Depends(get_context)
) -> JobInfo:
    return _job(ctx, job_id)


@router.get(
    "/api/jobs/{job_id}/events",
    summary="A job's progress as server-sent events",
    description=(
        "`text/event-stream`: an `event: job` with the job (as `GET /api/jobs/{job_id}`) in `data` now and "
        "after every change, ending after the terminal state (done, failed, cancelled). Comment lines "
        "(`: keep-alive`) are sent while nothing changes."
    ),
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}, **AUTH_ERRORS, 404: {"model": ErrorResponse}},
)
async def job_events(
    job_id: str, who: Principal = Depends(require_role("any")), ctx: AppContext = Depends(get_context)
):
    _job(ctx, job_id)

    async def events() -> AsyncIterator[str]:
        n = 0
        try:
            async for rec in ctx.jobs.watch(job_id, heartbeat_s=HEARTBEAT_S):
                if rec is None:
                    yield ": keep-alive\n\n"
                    continue
                n += 1
                data = json.dumps(JobInfo.of(rec).model_dump(mode="json"))
                yield f"id: {n}\nevent: job\ndata: {data}\n\n"
        except JobNotFound:  # deleted meanwhile
            return

    return StreamingResponse(events(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})


@router.post(
    "/api/jobs/{job_id}/cancel",
    response_model=JobInfo,
    summary="Cancel a job",
    description=(
        "A queued job is cancelled at once, a running one at its next progress report (the state is "
        "`cancelled` once it has stopped); a finished job is unchanged. Idempotent."
    ),
    responses={**AUTH_ERRORS, 404: {"model": ErrorResponse}},
)
async def cancel_job(
    job_id: str, who: Principal = Depends(require_role("any")), ctx: AppContext = Depends(get_context)
) -> JobInfo:
    try:
        return JobInfo.of(ctx.jobs.cancel(job_id))
    except JobNotFound:
        raise HTTPException(404, f"no job {job_id}") from None
