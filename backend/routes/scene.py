"""The session's 3D scene, proxied: viser's client page, scene tickets, and the scene's websocket.

The session's viser server listens on loopback only (:mod:`backend.scenes`); whoever reaches
the service reaches the scene only through these routes. The websocket, which carries the
scene and the panel's Approve / Reject, opens only with a scene ticket, which only the
session's expert token obtains; it is checked before anything connects to viser.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import AsyncIterator
from typing import Annotated
from urllib.parse import quote

import httpx
from fastapi import (
    APIRouter,
    Depends,
    HTTPException,
    Path,
    Query,
    Request,
    Response,
    WebSocket,
    status,
)
from fastapi.responses import StreamingResponse
from starlette.requests import HTTPConnection
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.typing import Subprotocol

from backend.auth import Principal, require_role
from backend.routes import AUTH_ERRORS, ApiRoute, Responses
from backend.scenes import SceneEndpoint, SceneRegistry, SceneRequests, SceneTickets, TicketRefused
from backend.schemas import VIEWER_ID_PATTERN, ErrorResponse, SceneSelect, SceneSelectResult, SceneTicket

log = logging.getLogger(__name__)

router = APIRouter(tags=["scene"], route_class=ApiRoute)

_NO_SCENE: Responses = {
    404: {"model": ErrorResponse, "description": "this session has no 3D scene (its console is not running)"}
}
#: Headers of viser's answer passed on to the browser.
_PASSED_HEADERS = ("content-type", "content-encoding")
#: Close codes (RFC 6455): the credential was refused; the scene's server is unavailable.
POLICY_VIOLATION, UPSTREAM_UNAVAILABLE = 1008, 1011


def scene_registry(conn: HTTPConnection) -> SceneRegistry:
    return conn.app.state.scenes


def scene_tickets(conn: HTTPConnection) -> SceneTickets:
    return conn.app.state.scene_tickets


def scene_requests(conn: HTTPConnection) -> SceneRequests:
    return conn.app.state.scene_requests


Registry = Annotated[SceneRegistry, Depends(scene_registry)]
Tickets = Annotated[SceneTickets, Depends(scene_tickets)]
Requests = Annotated[SceneRequests, Depends(scene_requests)]
#: Seconds between keep-alive comments on the scene-request stream (how soon a console that stops notices).
REQUESTS_HEARTBEAT_S = 2.0


def _endpoint(registry: SceneRegistry, session_id: str) -> SceneEndpoint:
    endpoint = registry.get(session_id)
    if endpoint is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"session {session_id} has no 3D scene (its console is not running)"
        )
    return endpoint


def client_path(session_id: str) -> str:
    return f"/api/sessions/{session_id}/scene/client/"


def websocket_path(session_id: str) -> str:
    return f"/api/sessions/{session_id}/scene/ws"


@router.post(
    "/api/sessions/{session_id}/scene/tickets",
    response_model=SceneTicket,
    status_code=201,
    summary="A single-use ticket for the 3D scene's websocket (expert token)",
    description=(
        "The scene's websocket cannot carry the bearer token (a browser sets no header on it), so the expert "
        "trades the token for a ticket: valid for one connection, within `expires_in_s` seconds, to this "
        "session's scene only. Embed `client` with `?websocket=` set to the absolute ws(s) URL of `websocket`."
    ),
    responses={**AUTH_ERRORS, **_NO_SCENE},
)
async def issue_ticket(
    session_id: str, who: Annotated[Principal, Depends(require_role("expert"))], registry: Registry, tickets: Tickets
) -> SceneTicket:
    _endpoint(registry, session_id)
    ticket = tickets.issue(session_id)
    return SceneTicket(
        ticket=ticket,
        expires_in_s=tickets.ttl_s,
        client=client_path(session_id),
        websocket=f"{websocket_path(session_id)}?ticket={quote(ticket)}",
    )


@router.post(
    "/api/sessions/{session_id}/scene/viewers/{viewer}/select",
    response_model=SceneSelectResult,
    summary="Select (and frame) a target in one viewer of the 3D scene (expert token)",
    description=(
        "The expert page's selection, for the viewer embedded in the same page: `viewer` is the id that "
        "viewer's panel publishes (docs/console.md). The request is passed to the session's 3D console, which "
        "follows `GET .../scene/requests`; `delivered` says whether one does. Nothing is stored."
    ),
    responses={**AUTH_ERRORS, **_NO_SCENE},
)
async def select_in_viewer(
    session_id: str,
    viewer: Annotated[str, Path(pattern=VIEWER_ID_PATTERN, description="the viewer's id, from its panel")],
    body: SceneSelect,
    who: Annotated[Principal, Depends(require_role("expert"))],
    registry: Registry,
    requests: Requests,
) -> SceneSelectResult:
    _endpoint(registry, session_id)
    return SceneSelectResult(delivered=requests.publish(session_id, viewer, body.plane) > 0)


@router.get(
    "/api/sessions/{session_id}/scene/requests",
    summary="The page's requests to its viewers, as server-sent events (expert token: the 3D console)",
    description=(
        "`text/event-stream`: an `event: select` per request posted to `.../scene/viewers/{viewer}/select` while "
        'the stream is open, `data` `{"seq", "viewer", "plane"}`; comment lines (`: keep-alive`) every '
        f"{REQUESTS_HEARTBEAT_S:g} s. Requests posted while nothing follows are lost (the poster is told)."
    ),
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}, **AUTH_ERRORS},
)
async def follow_scene_requests(
    session_id: str, who: Annotated[Principal, Depends(require_role("expert"))], requests: Requests
):
    async def events() -> AsyncIterator[str]:
        with requests.follow(session_id) as queue:
            yield ": following\n\n"
            while True:
                try:
                    r = await asyncio.wait_for(queue.get(), REQUESTS_HEARTBEAT_S)
                except TimeoutError:
                    yield ": keep-alive\n\n"
                    continue
                data = json.dumps({"seq": r.seq, "viewer": r.viewer, "plane": r.plane})
                yield f"id: {r.seq}\nevent: select\ndata: {data}\n\n"

    return StreamingResponse(events(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})


@router.get(
    "/api/sessions/{session_id}/scene/client/{asset:path}",
    summary="viser's client page for the 3D scene (no token: it holds no session data)",
    description=(
        "The files of viser's web client, as the session's viser server serves them. They are the same for "
        "every session; the scene itself comes only over the websocket, which needs a ticket."
    ),
    response_class=Response,
    responses={
        200: {"content": {"text/html": {}}, "description": "the file"},
        **_NO_SCENE,
        502: {"model": ErrorResponse, "description": "the session's 3D console does not answer"},
    },
)
async def client_asset(session_id: str, asset: str, request: Request, registry: Registry) -> Response:
    endpoint = _endpoint(registry, session_id)
    headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
    try:
        # trust_env=False: a proxy configured in the environment must not see loopback requests.
        async with (
            httpx.AsyncClient(timeout=10, trust_env=False) as client,
            client.stream("GET", f"{endpoint.http_url}/{quote(asset)}", headers=headers) as upstream,
        ):
            body = b"".join([chunk async for chunk in upstream.aiter_raw()])
    except httpx.HTTPError as e:
        log.warning("3D scene of session %s: viser does not answer (%s)", session_id, e)
        raise HTTPException(status.HTTP_502_BAD_GATEWAY, "the session's 3D console does not answer") from None
    if upstream.status_code == status.HTTP_404_NOT_FOUND:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"the 3D scene's client has no file {asset!r}")
    if upstream.status_code != status.HTTP_200_OK:
        raise HTTPException(status.HTTP_502_BAD_GATEWAY, f"the session's 3D console answered {upstream.status_code}")
    passed = {k: v for k in _PASSED_HEADERS if (v := upstream.headers.get(k)) is not None}
    return Response(body, headers={**passed, "cache-control": "no-cache", "x-content-type-options": "nosniff"})


@router.websocket("/api/sessions/{session_id}/scene/ws")
async def scene_websocket(
    websocket: WebSocket,
    session_id: str,
    registry: Registry,
    tickets: Tickets,
    ticket: Annotated[str | None, Query(description="a ticket from POST .../scene/tickets")] = None,
) -> None:
    """The scene's websocket, relayed to the session's viser server once its ticket is spent.

    A refused ticket is answered by accepting and closing at once with 1008 (policy violation)
    and the reason, so that a client can tell a refusal from a network failure; nothing has
    connected to viser by then.
    """
    offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
    try:
        tickets.redeem(session_id, ticket)
    except TicketRefused as e:
        await _refuse(websocket, offered, POLICY_VIOLATION, str(e))
        return
    endpoint = registry.get(session_id)
    if endpoint is None:
        await _refuse(
            websocket, offered, UPSTREAM_UNAVAILABLE, "this session has no 3D scene (its console is not running)"
        )
        return
    try:
        upstream = await connect(
            endpoint.ws_url, subprotocols=offered or None, proxy=None, compression=None, max_size=None, open_timeout=10
        )
    except (OSError, TimeoutError, InvalidHandshake) as e:
        log.warning("3D scene of session %s: cannot reach viser (%s)", session_id, e)
        await _refuse(websocket, offered, UPSTREAM_UNAVAILABLE, "the session's 3D console does not answer")
        return
    async with upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)
        await _relay(websocket, upstream)


async def _refuse(websocket: WebSocket, offered: list[Subprotocol], code: int, reason: str) -> None:
    # Accept with the client's own subprotocol: a browser drops a handshake that answers none of those it
    # offered, and would then see only "connection failed", not the reason.
    await websocket.accept(subprotocol=offered[0] if offered else None)
    await websocket.close(code, reason[:120])  # a close reason holds at most 123 bytes


async def _relay(client: WebSocket, upstream: ClientConnection) -> None:
    """Copy messages both ways until either side closes, then close the other."""

    async def to_client() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await client.send_bytes(message)
            else:
                await client.send_text(message)

    async def to_upstream() -> None:
        while True:
            message = await client.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))

    tasks = [asyncio.create_task(to_client()), asyncio.create_task(to_upstream())]
    done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()
    await asyncio.gather(*pending, return_exceptions=True)
    for task in done:
        if (e := task.exception()) is not None and not isinstance(e, (WebSocketDisconnect, ConnectionClosed)):
            log.warning("3D scene relay ended: %s: %s", type(e).__name__, e)
    if tasks[0] in done:  # viser closed first: tell the browser (it retries by itself)
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await client.close(1001, "the 3D console stopped")
