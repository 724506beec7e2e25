"""The headset's WebRTC link: two received video tracks and the ``pipg`` data channel.

Track roles (docs/protocol.md): by default the offer's first video m-line is the
first-person camera (``fpv``) and the second the ultrasound (``ultrasound``). A
client that cannot control the order may name the roles instead, either as the
msid track ids (``a=msid:<stream> fpv``) or, taking precedence, in its ``hello``
message (``"tracks": [...]`` in m-line order).

Each received track is fanned out with aiortc's :class:`MediaRelay`: the backend's
own :class:`~backend.webrtc.video.TrackConsumer` (latest frame, fps) is one
subscriber, each expert viewer another. Subscriptions are unbuffered (latest frame
wins), so a slow viewer drops frames instead of growing a queue.

Once the data channel is open a :class:`~backend.webrtc.channel.Heartbeat` pings the
headset; a headset silent for ``heartbeat_timeout_s`` is declared lost (:attr:`HeadsetLink.lost_at`)
and its link closed, so that the session shows it at once and approvals wait for the
next connection instead of going into a dead link.
"""

from __future__ import annotations

import logging
import time

from aiortc.codecs import CODECS
from aiortc.contrib.media import MediaRelay
from aiortc.mediastreams import MediaStreamTrack
from aiortc.rtcpeerconnection import find_common_codecs
from aiortc.sdp import SessionDescription

from backend.webrtc.channel import (
    CHANNEL_LABEL,
    HeadsetChannel,
    Heartbeat,
    MessageHandler,
)
from backend.webrtc.messages import TRACK_ROLES
from backend.webrtc.peer import OfferError, Peer, WebRTCOptions
from backend.webrtc.video import TrackConsumer, VideoStats

log = logging.getLogger(__name__)


def check_headset_offer(parsed: SessionDescription) -> None:
    """Refuse offers the backend cannot serve, with a reason for the client developer.

    Raises:
        OfferError: audio, more than two video tracks, a video track in no codec the
            backend decodes, or no ``pipg`` data channel section.
    """
    kinds = [m.kind for m in parsed.media]
    if "audio" in kinds:
        raise OfferError(
            "the headset offer must not contain audio; send only the two video tracks and the data channel"
        )
    if kinds.count("video") > len(TRACK_ROLES):
        raise OfferError(
            f"the headset offer has {kinds.count('video')} video tracks; "
            f"expected at most {len(TRACK_ROLES)} (fpv, ultrasound)"
        )
    for i, m in enumerate(m for m in parsed.media if m.kind == "video"):
        rejected = m.port == 0 and not m.bundle_only  # refused by the client itself
        # aiortc would answer an m-line without a common codec rejected: a silent "tracks": [].
        if not rejected and not find_common_codecs(CODECS["video"], m.rtp.codecs):
            names = {c.mimeType.split("/")[-1] for c in m.rtp.codecs} - {"rtx", "red", "ulpfec"}
            offered = ", ".join(sorted(names)) or "none"
            raise OfferError(
                f"no supported video codec in the offer; offer VP8 or H.264 (packetization-mode 1) "
                f"(video track {i} offers: {offered})"
            )
    if "application" not in kinds:
        raise OfferError(
            f"the headset offer has no data channel: create the {CHANNEL_LABEL!r} data channel before the offer"
        )


class HeadsetLink(Peer):
    """The backend's peer connection with one session's headset.

    Args:
        session_id: The session.
        options: WebRTC options.
        on_message: Handler of the headset's data-channel messages (after acks).

    Attributes:
        channel: The ``pipg`` data channel (open once the headset's channel arrives).
        relay: The fan-out of the received tracks to consumers and expert viewers.
        lost_at: When (Unix s) the heartbeat declared the headset lost; None while it answers.
    """

    def __init__(self, session_id: str, options: WebRTCOptions, on_message: MessageHandler | None = None):
        super().__init__(session_id, options, "headset")
        self.channel = HeadsetChannel(on_message=on_message, ack_timeout_s=options.ack_timeout_s)
        self.relay = MediaRelay()
        self._sources: list[MediaStreamTrack] = []  # received video tracks, in m-line order
        self._consumers: list[TrackConsumer] = []
        self.lost_at: float | None = None
        self._heartbeat = Heartbeat(self.channel, options.heartbeat_interval_s, options.heartbeat_timeout_s, self._lost)
        self.channel.on_open(self._heartbeat.start)
        self.pc.on("datachannel", self._datachannel)

    def _datachannel(self, dc) -> None:
        if dc.label == CHANNEL_LABEL and not self.channel.attached:
            self.channel.attach(dc)
        else:
            log.info("closing an unexpected data channel %r of session %s", dc.label, self.session_id)
            dc.close()

    def prepare(self, remote: SessionDescription) -> None:
        check_headset_offer(remote)
        for t in self.pc.getTransceivers():
            if t.kind == "video" and t.receiver.track is not None:
                self._sources.append(t.receiver.track)
        for i, src in enumerate(self._sources):
            consumer = TrackConsumer(self.relay.subscribe(src, buffered=False), f"video{i}")
            self._consumers.append(consumer)
            consumer.start()

    # ------------------------------------------------------------------ roles and video

    def roles(self) -> list[str]:
        """Role of each received video track, in m-line order."""
        n = len(self._sources)
        hello = self.channel.hello
        if hello is not None and hello.tracks:
            return (
                list(hello.tracks[:n])
                + [r for r in TRACK_ROLES if r not in hello.tracks][: max(0, n - len(hello.tracks))]
            )
        ids = [s.id for s in self._sources]
        if len(set(ids)) == n and all(i in TRACK_ROLES for i in ids):
            return ids
        return list(TRACK_ROLES[:n])

    def _index(self, role: str) -> int | None:
        roles = self.roles()
        return roles.index(role) if role in roles else None

    def consumer(self, role: str) -> TrackConsumer | None:
        """The backend's consumer of the ``role`` track (latest frame, fps), or None."""
        i = self._index(role)
        return None if i is None else self._consumers[i]

    def subscribe(self, role: str) -> MediaStreamTrack | None:
        """A new relayed copy of the ``role`` track for a viewer, or None if there is no such live track."""
        i = self._index(role)
        if i is None or self._sources[i].readyState != "live" or self.closed:
            return None
        return self.relay.subscribe(self._sources[i], buffered=False)

    def video_stats(self) -> dict[str, VideoStats]:
        return {role: self._consumers[i].stats() for i, role in enumerate(self.roles())}

    # ------------------------------------------------------------------ teardown

    def _lost(self, silence_s: float) -> None:
        self.lost_at = time.time()
        log.warning(
            "the headset of session %s is lost: nothing received on the data channel for %.1f s",
            self.session_id,
            silence_s,
        )
        self.close_soon(f"heartbeat lost: nothing received for {silence_s:.1f} s")

    async def release(self) -> None:
        await self._heartbeat.stop()
        self.channel.close()

    async def after_close(self) -> None:
        # pc.close() ended the received tracks, so the relay's readers and our consumers end;
        # stopping them explicitly covers a track that never delivered a frame.
        for src in self._sources:
            _end_remote_track(src)
        for c in self._consumers:
            await c.stop()


def _end_remote_track(track: MediaStreamTrack) -> None:
    """End a received track whose receiver never started.

    aiortc ends a ``RemoteStreamTrack`` only by queueing ``None`` from its receiver's
    decoder thread, which exists once the connection was established. A peer closed
    before that (it never connected) would leave the track, and the MediaRelay task
    reading it, waiting forever; queueing the end marker ourselves releases them.
    Harmless if the track already ended: the marker is then never read. No public API
    does this (``stop()`` leaves a ``recv()`` already waiting on the queue blocked), so
    this is the one place that reads aiortc's private ``_queue``, and skips it if absent.
    """
    queue = getattr(track, "_queue", None)
    if queue is not None and track.readyState == "live":
        queue.put_nowait(None)
