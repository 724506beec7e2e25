"""The ``pipg`` data channel as an object: numbering, acknowledgements, validation.

:class:`MessageChannel` wraps one aiortc ``RTCDataChannel`` for either side:
it numbers outgoing messages (``seq`` 1, 2, ...), acknowledges incoming ones that
need it, resolves the futures of messages sent with :meth:`~MessageChannel.request`
when their ``ack`` arrives, and answers malformed input with an ``error`` message
instead of dropping it silently (a client developer sees why). No input, however
malformed, raises out of the message callback: an exception there would reach
aiortc's SCTP receive loop and end the association, i.e. drop the whole link.
:class:`HeadsetChannel` is the backend's side, which also keeps the headset's
latest poses; :class:`Heartbeat` pings the peer and notices when it has gone silent.

All methods run on the event loop (aiortc delivers data-channel events there);
code on other threads hops over with ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

from aiortc import RTCDataChannel
from aiortc.exceptions import InvalidStateError

from backend.webrtc.messages import (
    BACKEND_TO_HEADSET,
    HEADSET_TO_BACKEND,
    NEEDS_ACK,
    Ack,
    CameraPose,
    Error,
    Hello,
    Message,
    Ping,
    ProbePose,
    ProtocolError,
    decode,
    encode,
)

log = logging.getLogger(__name__)

CHANNEL_LABEL = "pipg"

MessageHandler = Callable[[int, Message], None]


class ChannelClosed(ConnectionError):
    """The data channel is not open (not yet, or no more)."""


class AckTimeout(TimeoutError):
    """The peer did not acknowledge a message in time."""


class MessageChannel:
    """One side of the ``pipg`` data channel.

    Args:
        sends: Message types this side may send.
        receives: Message types this side accepts; others get an ``error`` reply.
        on_message: Called as ``on_message(seq, message)`` for every valid message other
            than ``ack`` and ``ping`` (answered here); raising :class:`ProtocolError` refuses
            it (an ``error`` reply instead of the ``ack``).
        ack_timeout_s: Default timeout of :meth:`request`.
    """

    def __init__(
        self,
        sends: frozenset[str],
        receives: frozenset[str],
        *,
        on_message: MessageHandler | None = None,
        ack_timeout_s: float = 5.0,
    ):
        self.sends = sends
        self.receives = receives
        self.ack_timeout_s = ack_timeout_s
        self._handlers: list[MessageHandler] = [on_message] if on_message else []
        self._open_callbacks: list[Callable[[], object]] = []
        self._dc: RTCDataChannel | None = None
        self._next_seq = 1
        self._pending: dict[int, asyncio.Future[float]] = {}
        self._opened = asyncio.Event()
        self._closed = False
        self.received = 0
        self.errors = 0
        #: ``time.monotonic()`` of the latest incoming message, valid or not (None before the first).
        self.last_received_at: float | None = None

    def add_handler(self, handler: MessageHandler) -> None:
        """Also call ``handler(seq, message)`` for every valid incoming message (before its ack)."""
        self._handlers.append(handler)

    def on_open(self, callback: Callable[[], object]) -> None:
        """Call ``callback()`` once the channel is open (at once if it already is)."""
        if self._opened.is_set():
            self._run_open_callback(callback)
        else:
            self._open_callbacks.append(callback)

    def attach(self, dc: RTCDataChannel) -> None:
        """Bind to an ``RTCDataChannel`` (the one labelled ``pipg``)."""
        self._dc = dc
        dc.on("message", self._on_text)
        dc.on("close", self.close)
        if dc.readyState == "open":
            self._set_open()
        else:
            dc.on("open", self._set_open)

    def _set_open(self) -> None:
        self._opened.set()
        callbacks, self._open_callbacks = self._open_callbacks, []
        for cb in callbacks:
            self._run_open_callback(cb)

    @staticmethod
    def _run_open_callback(cb: Callable[[], object]) -> None:
        try:
            cb()
        except Exception:
            log.exception("data-channel open callback failed")

    @property
    def attached(self) -> bool:
        """A data channel is bound (it may not be open yet, or any more)."""
        return self._dc is not None

    @property
    def is_open(self) -> bool:
        return self._dc is not None and self._dc.readyState == "open" and not self._closed

    async def wait_open(self, timeout: float | None = None) -> None:
        await asyncio.wait_for(self._opened.wait(), timeout)

    def send(self, message: Message) -> int:
        """Send ``message`` without waiting; returns its ``seq``.

        Raises:
            ChannelClosed: the channel is not open.
        """
        if message.TYPE not in self.sends:
            raise ValueError(f"this side does not send {message.TYPE!r} messages")
        if self._dc is None or not self.is_open:
            raise ChannelClosed("the pipg data channel is not open")
        if isinstance(message, Ack):
            seq = message.seq
        else:
            seq = self._next_seq
            self._next_seq += 1
        self._dc.send(encode(seq, message))
        return seq

    def send_tracked(self, message: Message) -> tuple[int, asyncio.Future[float]]:
        """Send ``message`` now and return its ``seq`` and a future of its ack.

        The future resolves to the time (Unix s) the ack arrived, or fails with
        :class:`ChannelClosed` when the channel closes first. It is never timed out here:
        an ack that comes late still counts. Sending synchronously keeps the order of
        several messages sent in a row (e.g. a withdrawal before its replacement).

        Raises:
            ChannelClosed: the channel is not open.
        """
        if message.TYPE not in NEEDS_ACK:
            raise ValueError(f"{message.TYPE!r} messages are not acknowledged")
        fut: asyncio.Future[float] = asyncio.get_running_loop().create_future()
        seq = self.send(message)
        self._pending[seq] = fut
        fut.add_done_callback(lambda _f: self._pending.pop(seq, None))
        return seq, fut

    async def request(self, message: Message, timeout: float | None = None) -> float:
        """Send ``message`` and wait for its ``ack``; returns the time (Unix s) the ack arrived.

        Raises:
            ChannelClosed: not open, or closed before the ack.
            AckTimeout: no ack within ``timeout`` (default ``ack_timeout_s``).
        """
        seq, fut = self.send_tracked(message)
        try:
            return await asyncio.wait_for(fut, self.ack_timeout_s if timeout is None else timeout)
        except TimeoutError:
            raise AckTimeout(f"no ack for {message.TYPE} #{seq}") from None

    async def drain(self, timeout: float = 2.0) -> bool:
        """Wait until everything sent so far has reached the peer; returns False on timeout or when closed.

        Why: ``RTCPeerConnection.close()`` aborts the SCTP association, dropping messages
        still queued, e.g. the ack of the last approval before a client exits. aiortc has
        no public flush (``bufferedAmount`` falls as soon as a message is queued for SCTP, not
        when the peer has it), so the peer is asked: it acks a ``ping`` on receipt, and the
        channel is ordered and reliable, so that ack means every earlier message arrived too.
        Messages sent while waiting (a stream of camera poses) do not hold it up.
        """
        try:
            await self.request(Ping(), timeout)
        except (ChannelClosed, AckTimeout):
            return False
        return True

    def close(self) -> None:
        """Stop: pending requests fail with :class:`ChannelClosed`. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(ChannelClosed("the pipg data channel closed before the ack"))
        self._pending.clear()
        if self._dc is not None and self._dc.readyState not in ("closing", "closed"):
            self._dc.close()

    # ------------------------------------------------------------------ receiving

    def _on_text(self, text) -> None:
        """aiortc's ``message`` callback: handle one message; never raises (see the module docstring)."""
        self.last_received_at = time.monotonic()
        try:
            self._handle_text(text)
        except Exception as e:  # noqa: BLE001 -- a defect of ours, not the peer's: still answered, one line
            self.errors += 1
            log.error("a data-channel message could not be processed (%s: %.200s)", type(e).__name__, e)
            self._reply_error(f"the server could not process this message ({type(e).__name__})", None)

    def _handle_text(self, text) -> None:
        try:
            seq, msg = decode(text, self.receives)
        except ProtocolError as e:
            self.errors += 1
            log.info("refused a data-channel message: %.300s", e)
            self._reply_error(str(e), e.seq)
            return
        self.received += 1
        if isinstance(msg, Ack):
            fut = self._pending.get(msg.seq)
            if fut is not None and not fut.done():
                fut.set_result(time.time())
            return
        if isinstance(msg, Ping):  # the heartbeat belongs to the channel, not to the application: only acked
            if self.is_open:
                self.send(Ack(seq))
            return
        try:
            self._dispatch(seq, msg)
        except ProtocolError as e:  # a handler refused it: an error instead of the ack
            self.errors += 1
            self._reply_error(str(e), seq)
            return
        if msg.TYPE in NEEDS_ACK and self.is_open:
            self.send(Ack(seq))

    def _dispatch(self, seq: int, msg: Message) -> None:
        """Run the handlers; a :class:`ProtocolError` from one refuses the message."""
        for handler in self._handlers:
            try:
                handler(seq, msg)
            except ProtocolError:
                raise
            except Exception:
                log.exception("data-channel handler failed on %s #%d", msg.TYPE, seq)

    def _reply_error(self, text: str, ref: int | None) -> None:
        if "error" in self.sends and self.is_open:
            try:
                self.send(Error(text, ref))
            except (ChannelClosed, InvalidStateError, ValueError) as e:  # closing: the reply is lost, not the link
                log.info("could not send an error reply (%s: %.200s)", type(e).__name__, e)


class HeadsetChannel(MessageChannel):
    """The backend's end of a headset's ``pipg`` channel; remembers the latest poses and hello.

    Attributes:
        camera_pose: Latest ``camera_pose`` received (None before the first).
        probe_pose: Latest ``probe_pose`` received.
        hello: The headset's ``hello``, if it sent one.
    """

    def __init__(self, *, on_message: MessageHandler | None = None, ack_timeout_s: float = 5.0):
        super().__init__(BACKEND_TO_HEADSET, HEADSET_TO_BACKEND, on_message=on_message, ack_timeout_s=ack_timeout_s)
        self.camera_pose: CameraPose | None = None
        self.probe_pose: ProbePose | None = None
        self.hello: Hello | None = None

    def _dispatch(self, seq: int, msg: Message) -> None:
        if isinstance(msg, CameraPose):
            self.camera_pose = msg
        elif isinstance(msg, ProbePose):
            self.probe_pose = msg
        elif isinstance(msg, Hello):
            self.hello = msg
        super()._dispatch(seq, msg)


class Heartbeat:
    """Pings the peer every ``interval_s`` and calls ``on_lost(silence_s)`` once nothing has arrived for ``timeout_s``.

    Why: WebRTC notices a vanished peer only through ICE consent freshness, about 30 s, during
    which the link looks connected and messages sent into it are lost. Every ``ping`` is acked,
    so a live peer is heard at least once per interval; any incoming message counts.

    Time during which this side's own event loop was blocked (the task woke late) is not counted
    as the peer's silence: the peer's messages wait in the socket meanwhile.

    Args:
        channel: The channel to watch (and ping); the heartbeat ends when it closes.
        interval_s: Time between pings.
        timeout_s: Silence after which the peer is declared lost (longer than ``interval_s``).
        on_lost: Called once, on the event loop, with the silence in seconds.
    """

    def __init__(self, channel: MessageChannel, interval_s: float, timeout_s: float, on_lost: Callable[[float], None]):
        if not 0 < interval_s < timeout_s:
            raise ValueError(f"the heartbeat needs 0 < interval ({interval_s}) < timeout ({timeout_s})")
        self.channel = channel
        self.interval_s = interval_s
        self.timeout_s = timeout_s
        self.on_lost = on_lost
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        """Start watching now (once the channel is open). Idempotent."""
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="pipg-heartbeat")

    async def stop(self) -> None:
        if self._task is not None and self._task is not asyncio.current_task():
            self._task.cancel()
            await asyncio.wait({self._task})

    async def _run(self) -> None:
        clock = time.monotonic
        heard = self.channel.last_received_at or clock()  # the channel just opened: count that as heard
        deadline = heard + self.timeout_s
        next_ping = clock()
        while self.channel.is_open:
            now = clock()
            latest = self.channel.last_received_at
            if latest is not None and latest > heard:
                heard = latest
                deadline = max(deadline, heard + self.timeout_s)
            if now >= deadline:
                self.on_lost(now - heard)
                return
            if now >= next_ping:
                try:
                    self.channel.send(Ping())
                except (ChannelClosed, InvalidStateError):  # closing: the link's own teardown follows
                    return
                next_ping = now + self.interval_s
            wake = min(deadline, next_ping)
            await asyncio.sleep(max(0.0, wake - now))
            late = clock() - wake
            if late > 0.05:  # our own loop was busy: the peer is not to blame for that time
                deadline += late


def client_channel(*, on_message: MessageHandler | None = None, ack_timeout_s: float = 5.0) -> MessageChannel:
    """The headset's end (used by our aiortc clients): sends headset messages, receives backend ones."""
    return MessageChannel(HEADSET_TO_BACKEND, BACKEND_TO_HEADSET, on_message=on_message, ack_timeout_s=ack_timeout_s)
