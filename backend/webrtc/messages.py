"""The ``pipg`` data-channel messages: typed, validated, JSON on the wire.

Every message is one JSON object (one data-channel text message) with ``type``
and ``seq`` plus the fields below (docs/protocol.md is the reference for client
authors). ``seq`` numbers each side's messages 1, 2, 3... independently. An
``ack`` is the exception: its ``seq`` is the number of the message it
acknowledges, and acks are not numbered or acknowledged themselves.

The receiver acknowledges every message whose type is in :data:`NEEDS_ACK`;
poses are a stream (the latest wins), so they are never acknowledged.

Poses are (4,4) rigid transforms in the world frame W (right-handed, metres, +z up)
as row-major nested lists; a client converts from its engine frame first.

:func:`decode` turns *any* input into a message or a :class:`ProtocolError` (oversized,
nested too deeply, numbers too large...), never another exception: one bad message must
cost its sender an ``error`` reply, not the link.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

from pipeline.errors import PipgError
from pipeline.geometry import NotRigidError, RigidDefect, check_rigid

#: Video track roles, in the default m-line order of the headset's offer.
TRACK_ROLES: tuple[str, ...] = ("fpv", "ultrasound")

#: Largest message accepted, in UTF-8 bytes. The largest real message (a pose) is under 1 KiB;
#: aiortc itself would reassemble 256 KiB, so a bound of our own keeps parsing cheap.
MAX_MESSAGE_BYTES = 64 * 1024


class ProtocolError(PipgError):
    """A data-channel message is malformed; ``seq`` is its number when it could be read."""

    def __init__(self, message: str, seq: int | None = None):
        super().__init__(message)
        self.seq = seq


#: What a headset developer should do about each defect of a pose (appended to the message).
_RIGID_ADVICE: dict[RigidDefect, str] = {
    "numbers": " (row-major nested lists)",
    "shape": " (row-major nested lists)",
    "rotation": "; a left-handed (Unity) matrix must be converted to W first (docs/protocol.md, 'Frames')",
}


def rigid_transform(name: str, value: Any) -> np.ndarray:
    """(4,4) float64 rigid transform (proper rotation, last row 0 0 0 1) from JSON.

    Shared by the data channel and the HTTP API (an adjusted approval pose).

    Raises:
        ProtocolError: naming ``name`` and what is wrong with it.
    """
    try:
        return check_rigid(value, name)
    except NotRigidError as e:
        raise ProtocolError(f"{e}{_RIGID_ADVICE.get(e.defect, '')}") from None


_rigid = rigid_transform


def _str(name: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ProtocolError(f"{name} must be a non-empty string")
    return value


def _num(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"{name} must be a finite number")
    try:
        number = float(value)  # a JSON integer may exceed float64 (OverflowError)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise ProtocolError(f"{name} must be a finite number")
    return number


def _int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ProtocolError(f"{name} must be a positive integer")
    return value


class Message:
    """Base of the message types; ``TYPE`` is the wire ``type``."""

    TYPE: ClassVar[str]

    def to_wire(self) -> dict[str, Any]:
        """The JSON fields except ``type`` and ``seq``."""
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Message:
        raise NotImplementedError


@dataclass(frozen=True)
class Hello(Message):
    """headset → backend, optional first message: who is calling and the role of each video m-line.

    Attributes:
        tracks: Role of the 1st, 2nd... video m-line of the offer (``fpv``, ``ultrasound``).
        client: Free-form client name and version, for logs.
    """

    TYPE: ClassVar[str] = "hello"
    tracks: tuple[str, ...] = TRACK_ROLES
    client: str | None = None

    @classmethod
    def from_wire(cls, d):
        tracks = d.get("tracks", list(TRACK_ROLES))
        if not isinstance(tracks, list) or any(t not in TRACK_ROLES for t in tracks) or len(set(tracks)) != len(tracks):
            raise ProtocolError(f"hello.tracks must list distinct roles out of {list(TRACK_ROLES)}, in m-line order")
        client = d.get("client")
        return cls(tuple(tracks), None if client is None else str(client))


@dataclass(frozen=True, eq=False)
class CameraPose(Message):
    """headset → backend: the first-person camera's pose. ``T_world_camera``: (4,4) C→W; ``t``: seconds."""

    TYPE: ClassVar[str] = "camera_pose"
    t: float
    T_world_camera: np.ndarray

    @classmethod
    def from_wire(cls, d):
        return cls(_num("camera_pose.t", d.get("t")), _rigid("camera_pose.T_world_camera", d.get("T_world_camera")))


@dataclass(frozen=True, eq=False)
class ProbePose(Message):
    """headset → backend: the tracked probe's pose. ``T_world_probe``: (4,4) P→W; ``t``: seconds."""

    TYPE: ClassVar[str] = "probe_pose"
    t: float
    T_world_probe: np.ndarray

    @classmethod
    def from_wire(cls, d):
        return cls(_num("probe_pose.t", d.get("t")), _rigid("probe_pose.T_world_probe", d.get("T_world_probe")))


@dataclass(frozen=True)
class CaptureReady(Message):
    """headset → backend: a capture was uploaded (``POST .../captures``) and is ready to register."""

    TYPE: ClassVar[str] = "capture_ready"
    capture_id: str

    @classmethod
    def from_wire(cls, d):
        return cls(_str("capture_ready.capture_id", d.get("capture_id")))


@dataclass(frozen=True)
class Ack(Message):
    """Either way: acknowledges the peer's message number ``seq`` (carried as the envelope's ``seq``)."""

    TYPE: ClassVar[str] = "ack"
    seq: int

    def to_wire(self):
        return {}

    @classmethod
    def from_wire(cls, d):
        return cls(_int("ack.seq", d.get("seq")))


@dataclass(frozen=True)
class Ping(Message):
    """Either way, *PIPG*: the heartbeat. The receiver acks it like any other message.

    The backend pings its headset every second and declares the headset lost when nothing at
    all (an ack, a pose, anything) has arrived for a few seconds: a link whose peer died looks
    open to WebRTC itself for about 30 s (ICE consent). A headset may ping the backend as well.
    """

    TYPE: ClassVar[str] = "ping"

    @classmethod
    def from_wire(cls, d):
        return cls()


@dataclass(frozen=True)
class JobProgress(Message):
    """backend → headset: a job of this session progressed; ``fraction`` in [0, 1]."""

    TYPE: ClassVar[str] = "job_progress"
    job_id: str
    stage: str
    fraction: float
    state: str = "running"

    @classmethod
    def from_wire(cls, d):
        return cls(
            _str("job_id", d.get("job_id")),
            str(d.get("stage")),
            _num("fraction", d.get("fraction")),
            str(d.get("state", "running")),
        )


@dataclass(frozen=True)
class RegistrationReady(Message):
    """backend → headset: a registration finished; its targets await the expert's decision."""

    TYPE: ClassVar[str] = "registration_ready"
    registration_id: str

    @classmethod
    def from_wire(cls, d):
        return cls(_str("registration_id", d.get("registration_id")))


@dataclass(frozen=True, eq=False)
class TargetApproved(Message):
    """backend → headset: the expert approved this probe pose (P→W, (4,4)); show it.

    ``override`` is true when the expert approved it although the registration's quality
    check failed (a headset may mark such a target); it is left off the wire when false,
    so the message stays what it was for every ordinary approval.
    """

    TYPE: ClassVar[str] = "target_approved"
    plane: str
    T_world_probe: np.ndarray
    approval_id: str
    registration_id: str | None = None
    override: bool = False

    def to_wire(self) -> dict[str, Any]:
        out = super().to_wire()
        if not self.override:
            del out["override"]
        return out

    @classmethod
    def from_wire(cls, d):
        rid = d.get("registration_id")
        override = d.get("override", False)
        if not isinstance(override, bool):
            raise ProtocolError("target_approved.override must be true or false")
        return cls(
            _str("plane", d.get("plane")),
            _rigid("T_world_probe", d.get("T_world_probe")),
            _str("approval_id", d.get("approval_id")),
            None if rid is None else str(rid),
            override,
        )


@dataclass(frozen=True)
class TargetWithdrawn(Message):
    """backend → headset: an earlier approval no longer holds (rejected or replaced); hide it."""

    TYPE: ClassVar[str] = "target_withdrawn"
    plane: str
    approval_id: str

    @classmethod
    def from_wire(cls, d):
        return cls(_str("plane", d.get("plane")), _str("approval_id", d.get("approval_id")))


@dataclass(frozen=True)
class Error(Message):
    """backend → headset: the message number ``ref`` (None: unreadable) was refused, and why."""

    TYPE: ClassVar[str] = "error"
    message: str
    ref: int | None = None

    @classmethod
    def from_wire(cls, d):
        ref = d.get("ref")
        return cls(str(d.get("message")), ref if isinstance(ref, int) else None)


_ALL_TYPES: tuple[type[Message], ...] = (
    Hello,
    CameraPose,
    ProbePose,
    CaptureReady,
    Ack,
    Ping,
    JobProgress,
    RegistrationReady,
    TargetApproved,
    TargetWithdrawn,
    Error,
)
MESSAGE_TYPES: dict[str, type[Message]] = {m.TYPE: m for m in _ALL_TYPES}
HEADSET_TO_BACKEND = frozenset({"hello", "camera_pose", "probe_pose", "capture_ready", "ack", "ping"})
BACKEND_TO_HEADSET = frozenset(
    {"job_progress", "registration_ready", "target_approved", "target_withdrawn", "ack", "ping", "error"}
)
#: Types the receiver must acknowledge with ``ack {seq}``.
NEEDS_ACK = frozenset(
    {"hello", "capture_ready", "ping", "job_progress", "registration_ready", "target_approved", "target_withdrawn"}
)


def encode(seq: int, message: Message) -> str:
    """The wire text of ``message`` numbered ``seq`` (for an Ack, ``seq`` is ignored)."""
    body = message.to_wire()
    wire_seq = message.seq if isinstance(message, Ack) else seq
    return json.dumps({"type": message.TYPE, "seq": wire_seq, **body}, allow_nan=False)


def _brief(text: str, limit: int = 60) -> str:
    """``repr(text)`` cut to ``limit`` characters: an error reply or log line never echoes a large input."""
    out = repr(text)
    return out if len(out) <= limit else out[: limit - 3] + "..."


def _utf8_size(text: str | bytes) -> int:
    if isinstance(text, bytes):
        return len(text)
    if len(text) > MAX_MESSAGE_BYTES or 4 * len(text) <= MAX_MESSAGE_BYTES:
        return len(text)  # decided by the length alone (a character is 1 to 4 bytes)
    return len(text.encode("utf-8", "surrogatepass"))


def decode(text: str | bytes, allowed: frozenset[str] | None = None) -> tuple[int, Message]:
    """Parse one wire message into ``(seq, message)``.

    Args:
        allowed: Types this receiver accepts (e.g. :data:`HEADSET_TO_BACKEND`).

    Raises:
        ProtocolError: for any input that is not an acceptable message (and nothing else),
            with a message for the client's developer.
    """
    size = _utf8_size(text)
    if size > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"a message may be at most {MAX_MESSAGE_BYTES} bytes; this one has {size}")
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError:
            raise ProtocolError("messages must be UTF-8 JSON text") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ProtocolError(f"not valid JSON ({e})") from None
    except RecursionError:
        raise ProtocolError("not acceptable JSON: nested too deeply") from None
    except ValueError:  # Python refuses integers of more than 4300 digits
        raise ProtocolError("not acceptable JSON: a number has too many digits") from None
    if not isinstance(d, dict):
        raise ProtocolError("a message must be a JSON object with 'type' and 'seq'")
    seq = d.get("seq")
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) and seq >= 1 else None
    kind = d.get("type")
    if seq is None:
        raise ProtocolError("'seq' must be a positive integer")
    if not isinstance(kind, str):  # not even repr() it: a nested value could recurse deeply
        raise ProtocolError(f"'type' must be a string naming the message type, got a JSON {type(kind).__name__}", seq)
    if kind not in MESSAGE_TYPES:
        raise ProtocolError(f"unknown message type {_brief(kind)}", seq)
    if allowed is not None and kind not in allowed:
        raise ProtocolError(f"{kind!r} is not accepted in this direction", seq)
    try:
        return seq, MESSAGE_TYPES[kind].from_wire(d)
    except ProtocolError as e:
        raise ProtocolError(str(e), seq) from None
    except (ValueError, TypeError, ArithmeticError, RecursionError) as e:  # a field no check above foresaw
        raise ProtocolError(f"{kind}: a field has an unusable value ({type(e).__name__})", seq) from None
