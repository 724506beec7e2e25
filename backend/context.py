"""The running service's parts, shared by the routes: ``request.app.state.pipg``.

Created at app start-up (inside the event loop, because the job runner and the
peers belong to it) and torn down at shutdown in reverse order: peers first (they
may be sending job progress), then jobs, then the store.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field

from fastapi import Request

from backend.approvals import Approvals
from backend.jobs import JobRunner
from backend.registrations import REGISTRATION_JOB, RegisterFn, Registrations
from backend.settings import Settings
from backend.storage import JobRecord, Storage
from backend.webrtc.channel import ChannelClosed
from backend.webrtc.headset import HeadsetLink
from backend.webrtc.hub import PeerHub
from backend.webrtc.messages import (
    CaptureReady,
    JobProgress,
    Message,
    ProtocolError,
    RegistrationReady,
)
from backend.webrtc.peer import WebRTCOptions

log = logging.getLogger(__name__)


@dataclass
class AppContext:
    """Everything a request handler needs besides its parameters."""

    settings: Settings
    storage: Storage
    jobs: JobRunner
    hub: PeerHub
    registrations: Registrations
    approvals: Approvals
    loop: asyncio.AbstractEventLoop
    announced_captures: dict[str, str] = field(default_factory=dict)  # session -> capture_id from capture_ready
    pipeline_import: asyncio.Future | None = None  # the background import of the registration pipeline

    @classmethod
    async def start(cls, settings: Settings, register: RegisterFn | None = None) -> AppContext:
        storage = Storage.open(settings.data_dir, disk_reserve_bytes=settings.disk_reserve_bytes)
        jobs = JobRunner(storage, settings.max_concurrent_jobs)
        jobs.start(asyncio.get_running_loop())
        hub = PeerHub(
            WebRTCOptions(
                loopback=settings.webrtc_loopback,
                ice_servers=settings.ice_servers,
                connect_timeout_s=settings.webrtc_connect_timeout_s,
                ack_timeout_s=settings.ack_timeout_s,
                heartbeat_interval_s=settings.heartbeat_interval_s,
                heartbeat_timeout_s=settings.heartbeat_timeout_s,
            )
        )
        approvals = Approvals(
            storage, hub, max_adjustment_m=settings.max_adjustment_m, ack_warn_s=settings.ack_timeout_s
        )
        registrations = Registrations(storage, jobs, register, settings.capture_limits)
        ctx = cls(settings, storage, jobs, hub, registrations, approvals, asyncio.get_running_loop())
        jobs.add_listener(ctx._forward_job)
        # Import the registration pipeline off the event loop now, not inside the first request.
        ctx.pipeline_import = asyncio.get_running_loop().run_in_executor(None, ctx._warm_up)
        return ctx

    def _warm_up(self) -> None:
        if self.settings.torch_threads:
            import torch

            torch.set_num_threads(self.settings.torch_threads)
        self.registrations.warm_up()

    async def stop(self) -> None:
        if self.pipeline_import is not None:
            await asyncio.wait(
                {self.pipeline_import}
            )  # an import cannot be interrupted; it is quick once torch is loaded
        await self.hub.close_all()
        await self.approvals.stop()
        await self.jobs.shutdown()
        self.storage.close()

    async def connect_headset(self, session_id: str, sdp: str, type_: str) -> HeadsetLink:
        """Answer the headset's offer; once its data channel opens, it gets the session's pending
        target messages (:meth:`backend.approvals.Approvals.headset_connected`).

        Raises:
            OfferError: the offer is unusable.
        """
        link = await self.hub.connect_headset(session_id, sdp, type_, self.headset_message_handler(session_id))
        # The channel cannot open before the client has the answer, which it gets after this returns.
        link.channel.on_open(lambda: self.approvals.headset_connected(session_id))
        return link

    # ------------------------------------------------------------------ headset messages

    def send_to_headset(self, session_id: str, message: Message) -> int | None:
        """Send without waiting if the session's headset channel is open; returns the seq or None."""
        link = self.hub.headset(session_id)
        if link is None or not link.channel.is_open:
            return None
        try:
            return link.channel.send(message)
        except ChannelClosed:
            return None

    def _forward_job(self, job: JobRecord) -> None:
        """Job progress to the session's headset (data channel), as ``job_progress``."""
        # A queued job has no stage yet: its state stands in, so that ``stage`` is never empty.
        self.send_to_headset(job.session_id, JobProgress(job.id, job.stage or job.state, job.fraction, job.state))
        if job.kind == REGISTRATION_JOB and job.state == "done" and isinstance(job.result, dict):
            rid = job.result.get("registration_id")
            if rid:
                self.send_to_headset(job.session_id, RegistrationReady(rid))

    def headset_message_handler(self, session_id: str):
        """The handler of one session's incoming data-channel messages (beyond poses and hello)."""

        def handle(seq: int, msg: Message) -> None:
            if isinstance(msg, CaptureReady):
                cap = self.storage.get_capture(msg.capture_id)
                if cap is None or cap.session_id != session_id:
                    raise ProtocolError(f"capture_ready: no capture {msg.capture_id} in this session", seq)
                self.announced_captures[session_id] = msg.capture_id

        return handle


def get_context(request: Request) -> AppContext:
    return request.app.state.pipg
