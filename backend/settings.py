"""Service settings: one frozen value built once per process and passed to :func:`backend.app.create_app`.

Everything the service reads from its environment goes through :meth:`Settings.from_env`,
so tests and ``pipg serve`` build the same object explicitly and nothing reads
``os.environ`` behind the app's back.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from pipeline.capture import CaptureLimits
from pipeline.spec import MAX_ADJUSTMENT_M

MIB = 1024**2


def _env_flag(value: str | None) -> bool:
    return (value or "").strip().lower() in {"1", "true", "yes", "on"}


@dataclass(frozen=True)
class Settings:
    """Configuration of one PIPG service instance.

    Attributes:
        data_dir: Root of all stored state: ``pipg.sqlite3`` and ``sessions/<id>/...``.
            A new app on the same directory continues where the last one stopped.
        max_upload_bytes: Largest accepted capture upload (the request body); larger
            uploads get 413 and nothing is kept.
        capture_limits: What an uploaded capture may hold and unpack to (views, points,
            pixels, unpacked bytes, compression ratio: pipeline.capture.CaptureLimits);
            checked on upload (422) and again when a job loads the capture.
        max_json_bytes: Largest request body of every other endpoint (JSON bodies: a few
            KiB in practice); larger ones get 413 before they are parsed, counted as they
            stream in (a Content-Length can be absent, as with chunked bodies).
        upload_read_timeout_s: An upload that sends no data for this long gets 408 and
            its connection is closed: a stalled client must not hold a socket and a
            staging file until the limit of the whole upload.
        max_concurrent_uploads: Capture uploads received at once; more get 503 with
            ``Retry-After`` (each holds a socket, a staging file and a validation thread).
        disk_reserve_bytes: Space the store sets aside in ``<data_dir>/reserve`` and gives
            up only so that a session can still be deleted when the disk is full (SQLite
            needs room in its write-ahead log even to delete); 0 for none.
        max_concurrent_jobs: Registration (and other) jobs running at once in the
            worker pool; further jobs wait in state ``queued``.
        webrtc_loopback: Offer 127.0.0.1 host candidates. aioice never gathers
            loopback addresses, so without this a machine (or network namespace)
            whose only interface is ``lo`` cannot make any WebRTC connection. For
            local use and tests; see :mod:`backend.webrtc.loopback`.
        ice_servers: STUN/TURN URLs (``stun:host:port``) for ICE. Empty by default:
            aiortc's own default is a public Google STUN server, which an offline
            bedside network cannot reach and which only slows down gathering.
        webrtc_connect_timeout_s: A headset or expert peer that has not connected
            this long after its offer was answered is closed (its resources freed).
        ack_timeout_s: How long the backend waits for the headset's ``ack`` of a
            data-channel message that needs one (an approved target).
        heartbeat_interval_s: Time between the backend's ``ping`` messages to the headset.
        heartbeat_timeout_s: A headset from which nothing arrived on the data channel this
            long is declared lost and its link closed (WebRTC alone notices after ~30 s);
            interval plus timeout bound how late a dead headset is seen (1 + 3.5 s < 5 s).
        max_adjustment_m: An expert may approve a target with an adjusted pose whose
            position is at most this far (metres) from the proposed one: the probe must
            stay on the patient's skin, and a larger correction means the registration
            itself is off. Default ``pipeline.spec.MAX_ADJUSTMENT_M`` (5 cm); the console and the
            page read the value in force from ``GET /api/spec``.
        torch_threads: torch's intra-op threads for the registration jobs (process-wide), or
            None for torch's default (one per core). 1 by default: the service shares a
            small machine with video streaming and up to two concurrent jobs, and torch's
            threads then contend — measured 5 s with 1 thread against 47 s with 2 for the
            same registration on a busy 2-core machine (equal within 10 % when idle).
        operator_token: When set, ``POST /api/sessions`` requires
            ``Authorization: Bearer <operator_token>``, and only it issues named tokens
            and reads the records of deleted sessions; when None (local use), anyone who
            can reach the service may create a session, which is why ``pipg serve``
            refuses a non-loopback address without one (``--insecure-open-sessions``).
    """

    data_dir: Path
    max_upload_bytes: int = 512 * MIB
    capture_limits: CaptureLimits = field(default_factory=CaptureLimits)
    max_json_bytes: int = MIB
    upload_read_timeout_s: float = 30.0
    max_concurrent_uploads: int = 8
    disk_reserve_bytes: int = 4 * MIB
    max_concurrent_jobs: int = 2
    webrtc_loopback: bool = False
    ice_servers: tuple[str, ...] = ()
    webrtc_connect_timeout_s: float = 30.0
    ack_timeout_s: float = 5.0
    heartbeat_interval_s: float = 1.0
    heartbeat_timeout_s: float = 3.5
    max_adjustment_m: float = MAX_ADJUSTMENT_M
    torch_threads: int | None = 1
    operator_token: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "data_dir", Path(self.data_dir))
        if self.max_upload_bytes <= 0:
            raise ValueError("max_upload_bytes must be positive")
        if self.max_concurrent_jobs < 1:
            raise ValueError("max_concurrent_jobs must be at least 1")
        if self.max_json_bytes <= 0 or self.max_concurrent_uploads < 1 or self.disk_reserve_bytes < 0:
            raise ValueError("max_json_bytes and max_concurrent_uploads must be positive, disk_reserve_bytes >= 0")
        if not self.upload_read_timeout_s > 0:
            raise ValueError("upload_read_timeout_s must be a positive number of seconds")
        if not 0 < self.heartbeat_interval_s < self.heartbeat_timeout_s:
            raise ValueError("the heartbeat needs 0 < heartbeat_interval_s < heartbeat_timeout_s")
        if not self.max_adjustment_m >= 0:
            raise ValueError("max_adjustment_m must be a non-negative number of metres")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ValueError("torch_threads must be at least 1 (or None for torch's default)")
        if self.operator_token == "":
            object.__setattr__(self, "operator_token", None)

    @property
    def database_path(self) -> Path:
        return self.data_dir / "pipg.sqlite3"

    def with_(self, **changes) -> Settings:
        """A copy with ``changes`` applied (dataclasses.replace, re-validated)."""
        return replace(self, **changes)

    @classmethod
    def from_env(cls, data_dir: str | os.PathLike[str] | None = None, **overrides) -> Settings:
        """Settings from ``PIPG_*`` environment variables; explicit ``overrides`` win.

        Reads ``PIPG_DATA_DIR``, ``PIPG_MAX_UPLOAD_MB``, ``PIPG_MAX_JOBS``,
        ``PIPG_WEBRTC_LOOPBACK`` (1/true/yes/on), ``PIPG_ICE_SERVERS`` (comma
        separated) and ``PIPG_OPERATOR_TOKEN``.
        """
        env = os.environ
        kw: dict = {"data_dir": Path(data_dir or env.get("PIPG_DATA_DIR") or "pipg-data")}
        if env.get("PIPG_MAX_UPLOAD_MB"):
            kw["max_upload_bytes"] = int(float(env["PIPG_MAX_UPLOAD_MB"]) * MIB)
        if env.get("PIPG_MAX_JOBS"):
            kw["max_concurrent_jobs"] = int(env["PIPG_MAX_JOBS"])
        if "PIPG_WEBRTC_LOOPBACK" in env:
            kw["webrtc_loopback"] = _env_flag(env["PIPG_WEBRTC_LOOPBACK"])
        if env.get("PIPG_ICE_SERVERS"):
            kw["ice_servers"] = tuple(s.strip() for s in env["PIPG_ICE_SERVERS"].split(",") if s.strip())
        if env.get("PIPG_OPERATOR_TOKEN"):
            kw["operator_token"] = env["PIPG_OPERATOR_TOKEN"]
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**kw)
