"""WebRTC signalling: the headset's and the experts' SDP offers in, complete answers out (non-trickle)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException

from backend.auth import Principal, require_role
from backend.context import AppContext, get_context
from backend.routes import AUTH_ERRORS, ApiRoute
from backend.schemas import ErrorResponse, SdpAnswer, SdpOffer
from backend.webrtc.expert import VideoUnavailable
from backend.webrtc.peer import OfferError

router = APIRouter(tags=["webrtc"], route_class=ApiRoute)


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
    session_id: str, offer: SdpOffer, who: Principal = Depends(require_role("headset")),
    ctx: AppContext = Depends(get_context),
) -> SdpAnswer:  # fmt: skip
    try:
        link = await ctx.connect_headset(session_id, offer.sdp, offer.type)
    except OfferError as e:
        raise HTTPException(400, str(e)) from None
    desc = link.pc.localDescription
    return SdpAnswer(sdp=desc.sdp, type=desc.type, tracks=link.roles())


@router.post(
    "/api/sessions/{session_id}/webrtc/expert",
    response_model=SdpAnswer,
    summary="Connect an expert viewer (offer in, answer out)",
    description=(
        "The offer has receive-only video transceivers; the answer sends the headset's first-person camera "
        "on the first and the ultrasound on the second (`tracks` says which). 409 while no headset streams: "
        "none is connected (one still connecting counts as not yet; wait for `headset.connected`), or it sends no video."
    ),
    responses={**AUTH_ERRORS, 400: {"model": ErrorResponse}, 409: {"model": ErrorResponse}},
)
async def expert_offer(
    session_id: str, offer: SdpOffer, who: Principal = Depends(require_role("expert")),
    ctx: AppContext = Depends(get_context),
) -> SdpAnswer:  # fmt: skip
    try:
        viewer = await ctx.hub.connect_expert(session_id, offer.sdp, offer.type)
    except OfferError as e:
        raise HTTPException(400, str(e)) from None
    except VideoUnavailable as e:
        raise HTTPException(409, str(e)) from None
    desc = viewer.pc.localDescription
    return SdpAnswer(sdp=desc.sdp, type=desc.type, tracks=viewer.tracks)
