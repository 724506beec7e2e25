"""aiortc clients of the service: a headset and an expert viewer.

They implement the client side of docs/protocol.md with aiortc and httpx and are
the reference for other clients: the headset simulator (``pipg headset-sim``)
drives :class:`HeadsetClient`, and the tests use both against a real server.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

import httpx
from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.mediastreams import MediaStreamTrack

from backend.webrtc.channel import CHANNEL_LABEL, MessageChannel, client_channel
from backend.webrtc.loopback import loopback_candidates
from backend.webrtc.messages import TRACK_ROLES, Hello, Message
from backend.webrtc.peer import rtc_configuration
from backend.webrtc.video import TrackConsumer


class SignallingError(RuntimeError):
    """The server refused an offer; ``status`` and ``detail`` are its HTTP answer."""

    def __init__(self, status: int, detail: str):
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


async def _exchange(pc: RTCPeerConnection, url: str, token: str, loopback: bool, timeout: float) -> dict:
    """Non-trickle offer/answer: gather completely, POST the offer, apply the answer."""
    with loopback_candidates(loopback):
        await pc.setLocalDescription(await pc.createOffer())
    async with httpx.AsyncClient(timeout=timeout) as http:
        r = await http.post(
            url,
            json={"sdp": pc.localDescription.sdp, "type": pc.localDescription.type},
            headers={"Authorization": f"Bearer {token}"},
        )
    if r.status_code != 200:
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text
        raise SignallingError(r.status_code, str(detail))
    body = r.json()
    await pc.setRemoteDescription(RTCSessionDescription(sdp=body["sdp"], type=body["type"]))
    return body


class HeadsetClient:
    """A headset: sends video tracks (fpv, then ultrasound) and talks on the ``pipg`` channel.

    Args:
        base_url: ``http://host:port`` of the service.
        session_id: The session to join.
        token: The session's headset token.
        tracks: Video tracks in m-line order (normally fpv, ultrasound).
        roles: Roles announced in ``hello`` for ``tracks`` (default fpv, ultrasound).
        loopback: Offer 127.0.0.1 candidates (see :mod:`backend.webrtc.loopback`).
        client_name: Sent in ``hello`` (shown as the session's ``headset.client``).

    Attributes:
        channel: The data channel; received messages are also put on :attr:`inbox`.
        inbox: ``(seq, message)`` of every backend message received, in order.
    """

    def __init__(
        self,
        base_url: str,
        session_id: str,
        token: str,
        tracks: Sequence[MediaStreamTrack] = (),
        *,
        roles: Sequence[str] | None = None,
        loopback: bool = False,
        ice_servers: tuple[str, ...] = (),
        client_name: str = "pipg-aiortc",
    ):
        self.url = f"{base_url.rstrip('/')}/api/sessions/{session_id}/webrtc/headset"
        self.client_name = client_name
        self.token = token
        self.tracks = list(tracks)
        self.roles = tuple(roles) if roles is not None else TRACK_ROLES[: len(self.tracks)]
        self.loopback = loopback
        self.pc = RTCPeerConnection(rtc_configuration(ice_servers))
        self.inbox: asyncio.Queue[tuple[int, Message]] = asyncio.Queue()
        self.channel: MessageChannel = client_channel(on_message=lambda seq, m: self.inbox.put_nowait((seq, m)))
        self.answer: dict | None = None

    async def connect(self, timeout: float = 20.0, hello: bool = True) -> None:
        """Offer, connect, wait for the data channel and (optionally) say hello (acknowledged)."""
        for track in self.tracks:
            self.pc.addTransceiver(track, direction="sendonly")
        self.channel.attach(self.pc.createDataChannel(CHANNEL_LABEL))
        self.answer = await _exchange(self.pc, self.url, self.token, self.loopback, timeout)
        await self.channel.wait_open(timeout)
        if hello:
            await self.channel.request(Hello(tracks=self.roles, client=self.client_name), timeout)

    async def next_message(self, type_: str | None = None, timeout: float = 10.0) -> tuple[int, Message]:
        """The next received message (of ``type_``, skipping others)."""

        async def get():
            while True:
                seq, msg = await self.inbox.get()
                if type_ is None or msg.TYPE == type_:
                    return seq, msg

        return await asyncio.wait_for(get(), timeout)

    async def close(self) -> None:
        self.channel.close()
        await self.pc.close()


class ExpertClient:
    """An expert viewer: receives the relayed fpv and ultrasound tracks.

    Attributes:
        consumers: One :class:`TrackConsumer` per received track, keyed by role.
    """

    def __init__(
        self,
        base_url: str,
        session_id: str,
        token: str,
        *,
        n_tracks: int = 2,
        loopback: bool = False,
        ice_servers: tuple[str, ...] = (),
    ):
        self.url = f"{base_url.rstrip('/')}/api/sessions/{session_id}/webrtc/expert"
        self.token = token
        self.n_tracks = n_tracks
        self.loopback = loopback
        self.pc = RTCPeerConnection(rtc_configuration(ice_servers))
        self.consumers: dict[str, TrackConsumer] = {}
        self.answer: dict | None = None

    async def connect(self, timeout: float = 20.0) -> None:
        transceivers = [self.pc.addTransceiver("video", direction="recvonly") for _ in range(self.n_tracks)]
        self.answer = await _exchange(self.pc, self.url, self.token, self.loopback, timeout)
        roles = self.answer.get("tracks") or list(TRACK_ROLES)
        for role, t in zip(roles, transceivers):
            if role is not None:
                c = TrackConsumer(t.receiver.track, role)
                c.start()
                self.consumers[role] = c

    async def close(self) -> None:
        await self.pc.close()
        for c in self.consumers.values():
            await c.stop()
