"""What the headset and expert peers share: configuration, offer checks, answering, closing.

Signalling is non-trickle: the client sends a complete offer (ICE gathering
finished, candidates inside the SDP) and gets a complete answer back. aiortc
gathers all candidates inside ``setLocalDescription``, so the answer returned by
:meth:`Peer.answer` is complete by construction.

A peer closes itself when its connection fails or closes, or when it has not
connected ``connect_timeout_s`` after the answer; :meth:`Peer.close` is idempotent,
awaits aiortc's own teardown, and then runs the ``on_closed`` callbacks, so that
nothing (tasks, relays, registry entries) outlives the connection.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import dataclass

from aiortc import (
    RTCConfiguration,
    RTCIceServer,
    RTCPeerConnection,
    RTCSessionDescription,
)
from aiortc.sdp import SessionDescription

from backend.webrtc.loopback import loopback_candidates
from pipeline.errors import PipgError

log = logging.getLogger(__name__)


class OfferError(PipgError):
    """An SDP offer cannot be accepted; the message says why (HTTP 400)."""


@dataclass(frozen=True)
class WebRTCOptions:
    """WebRTC settings of the service (see :class:`backend.settings.Settings`)."""

    loopback: bool = False
    ice_servers: tuple[str, ...] = ()
    connect_timeout_s: float = 30.0
    ack_timeout_s: float = 5.0
    heartbeat_interval_s: float = 1.0
    heartbeat_timeout_s: float = 3.5


def rtc_configuration(ice_servers: tuple[str, ...] = ()) -> RTCConfiguration:
    """An explicit ICE server list: aiortc would otherwise default to a public Google STUN server."""
    return RTCConfiguration(iceServers=[RTCIceServer(urls=u) for u in ice_servers])


def parse_offer(sdp: str, type_: str) -> tuple[RTCSessionDescription, SessionDescription]:
    """Check that ``{"sdp", "type"}`` is a parseable offer.

    Returns:
        The aiortc description and its parsed form (media sections in m-line order).

    Raises:
        OfferError: not an offer, unparseable SDP, a section without DTLS setup or
            fingerprint, or no ICE candidates.
    """
    if type_ != "offer":
        raise OfferError(f"expected an SDP offer (type 'offer'), got type {type_!r}")
    try:
        parsed = SessionDescription.parse(sdp)
    except Exception as e:  # aiortc's parser raises assorted errors on garbage
        raise OfferError(f"the SDP offer cannot be parsed ({type(e).__name__}: {e})") from None
    if not parsed.media:
        raise OfferError("the SDP offer has no media sections")
    for i, m in enumerate(parsed.media):
        if m.kind in ("audio", "video") and m.port == 0 and not m.bundle_only:
            continue  # a rejected m-line needs no transport attributes
        # aiortc drops a section's DTLS parameters when it has no a=setup (and then fails obscurely).
        if m.dtls is None:
            raise OfferError(
                f"media section {i} ({m.kind}) has no 'a=setup' attribute; an offer must say "
                "'a=setup:actpass' (or active/passive) for DTLS"
            )
        if not m.dtls.fingerprints:
            raise OfferError(
                f"media section {i} ({m.kind}) has no DTLS fingerprint ('a=fingerprint:sha-256 ...'); "
                "the media must be encrypted with DTLS-SRTP"
            )
    if not any(m.ice_candidates for m in parsed.media):
        raise OfferError(
            "the SDP offer carries no ICE candidates: wait until ICE gathering is complete before sending it "
            "(signalling is non-trickle); on a machine whose only interface is loopback, enable the "
            "loopback option on both sides (pipg serve --webrtc-loopback)"
        )
    return RTCSessionDescription(sdp=sdp, type=type_), parsed


class Peer:
    """One server-side ``RTCPeerConnection`` with a lifecycle.

    Args:
        session_id: The session this peer belongs to.
        options: ICE configuration and timeouts.
        name: ``headset`` or ``expert``, for logs and task names.
    """

    def __init__(self, session_id: str, options: WebRTCOptions, name: str):
        self.session_id = session_id
        self.options = options
        self.name = name
        self.pc = RTCPeerConnection(rtc_configuration(options.ice_servers))
        self._on_closed: list[Callable[[Peer], None]] = []
        self._close_task: asyncio.Task | None = None
        self._watchdog: asyncio.Task | None = None
        self.close_reason: str | None = None
        self.pc.on("connectionstatechange", self._state_changed)

    @property
    def state(self) -> str:
        """aiortc's connection state: new, connecting, connected, failed or closed."""
        return self.pc.connectionState

    @property
    def closed(self) -> bool:
        return self._close_task is not None

    def on_closed(self, callback: Callable[[Peer], None]) -> None:
        self._on_closed.append(callback)

    def _state_changed(self) -> None:
        log.info("%s peer of session %s: %s", self.name, self.session_id, self.pc.connectionState)
        if self.pc.connectionState in ("failed", "closed"):
            self.close_soon(f"connection {self.pc.connectionState}")

    def prepare(self, remote: SessionDescription) -> None:
        """Hook between the remote and local descriptions (add tracks, pick consumers)."""

    async def answer(self, offer: RTCSessionDescription, parsed: SessionDescription) -> RTCSessionDescription:
        """Apply ``offer`` and return the complete answer (all candidates gathered)."""
        try:
            await self.pc.setRemoteDescription(offer)
        except Exception as e:
            raise OfferError(f"the SDP offer was refused ({type(e).__name__}: {e})") from None
        self.prepare(parsed)
        answer = await self.pc.createAnswer()
        with loopback_candidates(self.options.loopback):
            await self.pc.setLocalDescription(answer)
        self._watchdog = asyncio.get_running_loop().create_task(
            self._connect_watchdog(), name=f"pipg-{self.name}-watchdog"
        )
        return self.pc.localDescription

    async def _connect_watchdog(self) -> None:
        await asyncio.sleep(self.options.connect_timeout_s)
        if self.pc.connectionState != "connected":
            self.close_soon(f"not connected after {self.options.connect_timeout_s:g} s")

    def close_soon(self, reason: str) -> asyncio.Task:
        """Start closing (from a callback that cannot await); returns the closing task."""
        if self._close_task is None:
            self.close_reason = reason
            self._close_task = asyncio.get_running_loop().create_task(self._close(), name=f"pipg-{self.name}-close")
        return self._close_task

    async def close(self, reason: str = "closed by the server") -> None:
        """Close the connection and free everything attached to it. Idempotent; waits until done."""
        await asyncio.shield(self.close_soon(reason))

    async def _close(self) -> None:
        log.info("closing %s peer of session %s: %s", self.name, self.session_id, self.close_reason)
        current = asyncio.current_task()
        if self._watchdog is not None and self._watchdog is not current:
            self._watchdog.cancel()
            await asyncio.wait({self._watchdog})
        try:
            await self.release()
        except Exception:
            log.exception("releasing the %s peer of session %s failed", self.name, self.session_id)
        try:
            await self.pc.close()
        except Exception:
            log.exception("closing the %s peer connection of session %s failed", self.name, self.session_id)
        try:
            await self.after_close()
        except Exception:
            log.exception("cleaning up after the %s peer of session %s failed", self.name, self.session_id)
        for cb in self._on_closed:
            try:
                cb(self)
            except Exception:
                log.exception("on_closed callback failed")

    async def release(self) -> None:
        """Hook before ``pc.close()`` (stop what reads or feeds the connection)."""

    async def after_close(self) -> None:
        """Hook after ``pc.close()`` (wait for consumers that end with the connection)."""
