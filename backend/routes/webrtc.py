"""WebRTC signalling: the headset's and the experts' SDP offers in, complete answers out (non-trickle)."""

from __future__ import annotations

from collections.abc import Sequence

from aiortc import RTCSessionDescription
from fastapi import APIRouter, Depends, HTTPException

from backend.auth import Principal, require_role
from backend.context import AppContext, get_context
from backend.routes import AUTH_ERRORS, ApiRoute
from backend.schemas import ErrorResponse, SdpAnswer, SdpOffer
from backend.webrtc.expert import VideoUnavailable
from backend.webrtc.peer import OfferError

router = APIRouter(tags=["webrtc"], route_class=ApiRoute)


def _answer(desc: RTCSessionDescription, tracks: Sequence[str | None]) -> SdpAnswer:
    """The API's answer; validated, so that a description that is not an answer fails here and is never sent."""
    return SdpAnswer.model_validate({"sdp": desc.sdp, "type": desc.type, "tracks": list(tracks)})


@router.post(
    "/api/sessions/{session_id}/webrtc/headset",
    response_model=SdpAnswer,
    summary="Connect the headset (offer in, answer out)",
    description=(
        "The offer (ICE gathering complete) carries two send-only video tracks, first-person camera then "
        "ultrasound, and the `pipg` data channel. A new offer replaces the session's previous headset link. "
        "Once the data channel is open the headset is sent the session's approved targets (`target_approved`) "
        "and any withdrawal it has not acknowledged (`target_withdrawn`)."
    ),
    responses={**AUTH_ERRORS, 400: {"model": ErrorResponse, "description": "unusable offer (why in detail)"}},
)
async def headset_offer(
    session_id: str,
    offer: SdpOffer,
    who: Principal = Depends(require_role("headset")),
    ctx: AppContext = Depends(get_context),
) -> SdpAnswer:
    try:
        link = await ctx.connect_headset(session_id, offer.sdp, offer.type)
    except OfferError as e:
        raise HTTPException(400, str(e)) from None
    return _answer(link.pc.localDescription, link.roles())


@router.post(
    "/api/sessions/{session_id}/webrtc/expert",
    response_model=SdpAnswer,
    summary="Connect an expert viewer (offer in, answer out)",
    description=(
        "The offer has receive-only video transceivers; the answer sends the headset's first-person camera "
        "on the first and the ultrasound on the second (`tracks` says which). 409 while no headset streams: "
        "none is connected (one still connecting counts as not yet; wait for `headset.connected`), "
        "or it sends no video."
    ),
    responses={**AUTH_ERRORS, 400: {"model": ErrorResponse}, 409: {"model": ErrorResponse}},
)
async def expert_offer(
    session_id: str,
    offer: SdpOffer,
    who: Principal = Depends(require_role("expert")),
    ctx: AppContext = Depends(get_context),
) -> SdpAnswer:
    try:
        viewer = await ctx.hub.connect_expert(session_id, offer.sdp, offer.type)
    except OfferError as e:
        raise HTTPException(400, str(e)) from None
    except VideoUnavailable as e:
        raise HTTPException(409, str(e)) from None
    return _answer(viewer.pc.localDescription, viewer.tracks)
