"""The registry of live peers: at most one headset link and any number of expert viewers per session.

The hub owns every server-side peer connection, so that deleting a session or
stopping the app closes all of them (:meth:`PeerHub.close_session`,
:meth:`PeerHub.close_all`), and a peer that closes on its own (failure, remote
close, connect timeout) leaves the registry through its ``on_closed`` callback.
A new headset offer for a session replaces the previous link. A link closed because its
heartbeat stopped is remembered as *lost* (:meth:`PeerHub.lost_at`) until the next one.
"""

from __future__ import annotations

import asyncio
import logging
from collections import defaultdict

from backend.webrtc.channel import MessageHandler
from backend.webrtc.expert import ExpertViewer, VideoUnavailable
from backend.webrtc.headset import HeadsetLink, check_headset_offer
from backend.webrtc.peer import Peer, WebRTCOptions, parse_offer

log = logging.getLogger(__name__)


class PeerHub:
    """All live WebRTC peers of the service."""

    def __init__(self, options: WebRTCOptions):
        self.options = options
        self._headsets: dict[str, HeadsetLink] = {}
        self._experts: dict[str, set[ExpertViewer]] = defaultdict(set)
        self._lost: dict[str, float] = {}  # session -> when its last headset link was lost
        self._locks: dict[str, asyncio.Lock] = defaultdict(asyncio.Lock)
        self._closing = False

    def headset(self, session_id: str) -> HeadsetLink | None:
        """The session's live headset link, or None."""
        link = self._headsets.get(session_id)
        return None if link is None or link.closed else link

    def lost_at(self, session_id: str) -> float | None:
        """When (Unix s) the session's headset stopped answering its heartbeat; None if it has not (or reconnected)."""
        link = self._headsets.get(session_id)
        return link.lost_at if link is not None else self._lost.get(session_id)

    def experts(self, session_id: str) -> list[ExpertViewer]:
        return [v for v in self._experts.get(session_id, ()) if not v.closed]

    def peers(self) -> list[Peer]:
        return [*self._headsets.values(), *(v for vs in self._experts.values() for v in vs)]

    async def connect_headset(
        self, session_id: str, sdp: str, type_: str, on_message: MessageHandler | None = None
    ) -> HeadsetLink:
        """Answer a headset's offer, replacing the session's previous link.

        Raises:
            OfferError: the offer is unusable (the message says why).
        """
        if self._closing:
            raise RuntimeError("the service is shutting down")
        offer, parsed = parse_offer(sdp, type_)
        check_headset_offer(parsed)  # before replacing a working link with one that cannot work
        async with self._locks[session_id]:
            old = self._headsets.pop(session_id, None)
            if old is not None:
                await old.close("replaced by a new headset connection")
            link = HeadsetLink(session_id, self.options, on_message)
            link.on_closed(self._headset_closed)
            try:
                await link.answer(offer, parsed)
            except BaseException:
                await link.close("offer refused")
                raise
            self._headsets[session_id] = link
            self._lost.pop(session_id, None)
            return link

    async def connect_expert(self, session_id: str, sdp: str, type_: str) -> ExpertViewer:
        """Answer an expert's receive-only offer with the headset's relayed tracks.

        Raises:
            OfferError: the offer is unusable.
            VideoUnavailable: no headset is connected (still connecting counts as not yet) in this session.
        """
        if self._closing:
            raise RuntimeError("the service is shutting down")
        offer, parsed = parse_offer(sdp, type_)
        link = self.headset(session_id)
        if link is None:
            raise VideoUnavailable("no headset is connected to this session; connect the expert after the headset")
        if link.state != "connected":
            # A viewer answered now would relay nothing until then, and end if the headset never connects.
            raise VideoUnavailable(
                f"the headset of this session is not connected yet (connection state {link.state!r}); "
                "connect the expert once the session's headset.connected is true"
            )
        viewer = ExpertViewer(session_id, self.options, link)
        viewer.on_closed(self._expert_closed)
        try:
            await viewer.answer(offer, parsed)
        except BaseException:
            await viewer.close("offer refused")
            raise
        self._experts[session_id].add(viewer)
        return viewer

    def _headset_closed(self, peer: Peer) -> None:
        if self._headsets.get(peer.session_id) is peer:
            del self._headsets[peer.session_id]
            if isinstance(peer, HeadsetLink) and peer.lost_at is not None:
                self._lost[peer.session_id] = peer.lost_at
        # Viewers relay this link's tracks, which have ended: close them as well.
        for viewer in list(self._experts.get(peer.session_id, ())):
            if isinstance(viewer, ExpertViewer) and viewer.link is peer:
                viewer.close_soon("the headset link ended")

    def _expert_closed(self, peer: Peer) -> None:
        viewers = self._experts.get(peer.session_id)
        if viewers is not None:
            viewers.discard(peer)  # type: ignore[arg-type]
            if not viewers:
                self._experts.pop(peer.session_id, None)

    async def close_session(self, session_id: str) -> None:
        """Close the session's headset link and viewers; returns when they are closed."""
        peers: list[Peer] = list(self._experts.get(session_id, ()))
        link = self._headsets.get(session_id)
        if link is not None:
            peers.append(link)
        await asyncio.gather(*(p.close("session closed") for p in peers), return_exceptions=True)
        self._locks.pop(session_id, None)
        self._lost.pop(session_id, None)

    async def close_all(self) -> None:
        """Close every peer (app shutdown)."""
        self._closing = True
        peers = self.peers()
        await asyncio.gather(*(p.close("server shutting down") for p in peers), return_exceptions=True)
