"""The expert's decisions on proposed targets, and their delivery to the headset.

A registration proposes one probe pose per scan plane (state ``proposed``). The
expert approves a plane's target, optionally with an adjusted pose (which must stay
within :attr:`~backend.settings.Settings.max_adjustment_m` of the proposed position,
i.e. on the patient), or rejects it. Decisions are stored and audited by
:class:`~backend.storage.Storage` (its state machine is :mod:`backend.approval_store`); this
module validates them and tells the headset over the ``pipg`` data channel:

- a new approval → ``target_approved {plane, T_world_probe, approval_id, registration_id}``;
  if it replaces the plane's previous approval (another pose, or another registration of
  the session) a ``target_withdrawn`` of that one is sent first;
- approving the same pose again → nothing (one approval, one message);
- rejecting an approved target → ``target_withdrawn``;
- a proposed or rejected target → never anything: the only message carrying a pose is
  built from an approval record.

A registration whose quality check failed (``result.json``'s ``quality.ok`` false, see
:mod:`backend.quality`) is *low-confidence*: its targets are approved only through an
explicit override with the expert's reason (HTTP 409 otherwise), because a failed fit can
put a well-formed probe pose in the wrong place on the patient. The override is stored
with the approval, audited with the failed checks, and sent as ``"override": true`` in
``target_approved``.

Delivery: a message counts as delivered once the headset acks it; the ack time is
stored (``acked_at``, ``withdrawal_acked_at``). When a headset (re)connects, i.e. its
data channel opens, it is sent every withdrawal it has not acknowledged, then every
active approval of the session, so that a headset that restarted and lost what it
showed gets it back; a headset recognises repeats by ``approval_id``. A headset that
stopped answering the data channel's heartbeat has no link any more (see
:mod:`backend.webrtc.headset`): decisions made meanwhile are queued (``sent`` 0) and
reach it on its next connection, like any message it did not acknowledge.

Everything here runs on the event loop (routes, data-channel callbacks).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar, overload

import numpy as np

from backend.approval_store import ApprovalRecord, ApproveOutcome, RejectOutcome
from backend.quality import MAX_OVERRIDE_REASON, override_needed_message, quality_of
from backend.records import Actor, RegistrationRecord, TargetRecord
from backend.storage import Storage, StorageError
from backend.webrtc.channel import ChannelClosed
from backend.webrtc.hub import PeerHub
from backend.webrtc.messages import Message, TargetApproved, TargetWithdrawn, rigid_transform
from pipeline.errors import PipgError
from pipeline.spec import MAX_ADJUSTMENT_M

log = logging.getLogger(__name__)


class ApprovalError(PipgError):
    """A decision or query that cannot be carried out; ``status`` is its HTTP status (404, 409, 422)."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


def check_pose(value) -> np.ndarray:
    """(4,4) float64 finite rigid transform, or :class:`~backend.webrtc.messages.ProtocolError` saying why."""
    return rigid_transform("T_world_probe", value)


@dataclass(frozen=True)
class TargetState:
    """One plane's target with its decision.

    Attributes:
        target: The proposed target (its stored ``state``: proposed, approved, rejected).
        approval: The active approval of this plane from this registration, if approved.
        reason: The expert's reason, if rejected (and given).
    """

    target: TargetRecord
    approval: ApprovalRecord | None
    reason: str | None


#: What the store did: :class:`ApproveOutcome` or :class:`RejectOutcome`.
OutcomeT = TypeVar("OutcomeT", ApproveOutcome, RejectOutcome)


@dataclass(frozen=True)
class Decision(Generic[OutcomeT]):
    """The outcome of an approve or reject request.

    Attributes:
        outcome: What the store did (:class:`ApproveOutcome` or :class:`RejectOutcome`).
        sent: Messages sent to the headset now (0 when it is not connected: it gets them on connecting).
    """

    outcome: OutcomeT
    sent: int


class Approvals:
    """Validates the expert's decisions, stores them and delivers them to the headset.

    Args:
        storage: The store.
        hub: The live peers (for the session's headset link).
        max_adjustment_m: Largest distance between an adjusted and the proposed probe position.
        ack_warn_s: After this long without an ack a warning is logged (the ack still counts later).
    """

    def __init__(
        self, storage: Storage, hub: PeerHub, *, max_adjustment_m: float = MAX_ADJUSTMENT_M, ack_warn_s: float = 5.0
    ):
        self.storage = storage
        self.hub = hub
        self.max_adjustment_m = max_adjustment_m
        self.ack_warn_s = ack_warn_s
        self._tasks: set[asyncio.Task] = set()

    # ------------------------------------------------------------------ queries

    @overload
    def registration(self, session_id: str, registration_id: str) -> RegistrationRecord: ...
    @overload
    def registration(self, session_id: str, registration_id: None = None) -> RegistrationRecord | None: ...
    def registration(self, session_id: str, registration_id: str | None = None) -> RegistrationRecord | None:
        """The session's registration ``registration_id``, or its latest one (None if it has none).

        Raises:
            ApprovalError: 404 for an id that is not a registration of this session.
        """
        if registration_id is None:
            regs = self.storage.list_registrations(session_id)
            return regs[-1] if regs else None
        reg = self.storage.get_registration(registration_id)
        if reg is None or reg.session_id != session_id:
            raise ApprovalError(f"no registration {registration_id} in this session", 404)
        return reg

    def _require_registration(self, session_id: str, registration_id: str | None) -> RegistrationRecord:
        reg = self.registration(session_id, registration_id)
        if reg is None:
            raise ApprovalError("this session has no registration yet: there is nothing to approve or reject", 404)
        return reg

    def quality(self, registration: RegistrationRecord) -> dict[str, Any]:
        """The registration's normalised quality verdict (:func:`backend.quality.quality_of`)."""
        return quality_of(self.storage.abspath(registration.path))

    def targets(self, registration: RegistrationRecord) -> list[TargetState]:
        """Every target of ``registration`` with its active approval and rejection reason."""
        active = {
            a.plane: a
            for a in self.storage.list_approvals(registration.session_id, active_only=True)
            if a.registration_id == registration.id
        }
        reasons: dict[str, str | None] = {}
        for entry in self.storage.list_audit(registration.session_id):
            if entry.action == "reject" and entry.registration_id == registration.id and entry.plane:
                reasons[entry.plane] = entry.details.get("reason")
        out = []
        for t in self.storage.list_targets(registration.id):
            out.append(TargetState(t, active.get(t.plane), reasons.get(t.plane) if t.state == "rejected" else None))
        return out

    def _target(self, reg: RegistrationRecord, plane: str) -> TargetRecord:
        target = self.storage.get_target(reg.id, plane)
        if target is None:
            planes = ", ".join(t.plane for t in self.storage.list_targets(reg.id)) or "none"
            raise ApprovalError(f"registration {reg.id} proposes no target for plane {plane!r} (it has: {planes})", 404)
        return target

    # ------------------------------------------------------------------ decisions

    def approve(
        self,
        session_id: str,
        plane: str,
        actor: str | Actor,
        pose=None,
        registration_id: str | None = None,
        client: str | None = None,
        *,
        override: bool = False,
        override_reason: str | None = None,
    ) -> Decision[ApproveOutcome]:
        """Approve ``plane``'s target of the registration (default: the latest), optionally with ``pose``.

        ``actor`` is who decides (the person, or a bare role); it and ``client`` (the ``X-PIPG-Client``
        name, where ``actor`` carries none) go into the audit entry. A target of a
        low-confidence registration needs ``override`` and a non-empty ``override_reason``; for a
        registration whose check passed they are ignored (nothing is overridden, nothing recorded).

        Raises:
            ApprovalError: 404 (no registration or plane), 409 (a low-confidence registration and no
                override), 422 (``pose`` not rigid, or too far from the proposed position; an
                override without a reason, or with one longer than :data:`MAX_OVERRIDE_REASON`).
        """
        reg = self._require_registration(session_id, registration_id)
        target = self._target(reg, plane)
        quality = self.quality(reg)
        reason = None
        if not quality["ok"]:
            if not override:
                raise ApprovalError(override_needed_message(reg.id, quality), 409)
            reason = (override_reason or "").strip()
            if not reason or len(reason) > MAX_OVERRIDE_REASON:
                raise ApprovalError(
                    f"an override needs a reason of 1 to {MAX_OVERRIDE_REASON} characters "
                    "(override_reason), recorded in the audit log",
                    422,
                )
        if pose is not None:
            try:
                pose = check_pose(pose)
            except PipgError as e:
                raise ApprovalError(str(e), 422) from None
            moved = float(np.linalg.norm(pose[:3, 3] - np.asarray(target.T_world_probe)[:3, 3]))
            if moved > self.max_adjustment_m:
                raise ApprovalError(
                    f"the adjusted probe position is {moved * 100:.1f} cm from the proposed one; an adjustment may "
                    f"move it at most {self.max_adjustment_m * 100:g} cm so that the probe stays on the patient "
                    "(register again if the proposal is that far off)",
                    422,
                )
        outcome = self.storage.approve_target(
            reg.id,
            plane,
            actor,
            pose,
            client=client,
            override_reason=reason,
            quality_reasons=quality["reasons"] if reason else (),
        )
        sent = 0
        if outcome.created:
            if outcome.superseded is not None:
                sent += self._send_withdrawal(outcome.superseded)
            sent += self._send_approval(outcome.approval)
        return Decision(outcome, sent)

    def reject(
        self,
        session_id: str,
        plane: str,
        actor: str | Actor,
        reason: str | None = None,
        registration_id: str | None = None,
        client: str | None = None,
    ) -> Decision[RejectOutcome]:
        """Reject ``plane``'s target; an approval of it is withdrawn from the headset.

        Raises:
            ApprovalError: 404 (no registration or plane).
        """
        reg = self._require_registration(session_id, registration_id)
        self._target(reg, plane)
        outcome = self.storage.reject_target(reg.id, plane, actor, reason, client=client)
        sent = self._send_withdrawal(outcome.withdrawn) if outcome.withdrawn is not None else 0
        return Decision(outcome, sent)

    # ------------------------------------------------------------------ delivery

    def headset_connected(self, session_id: str) -> int:
        """A headset data channel opened: send what it must know. Returns the number of messages sent."""
        sent = 0
        for a in self.storage.pending_withdrawals(session_id):
            sent += self._send_withdrawal(a)
        for a in self.storage.list_approvals(session_id, active_only=True):
            sent += self._send_approval(a)
        if sent:
            log.info("sent %d pending target message(s) to the headset of session %s", sent, session_id)
        return sent

    def _send_approval(self, a: ApprovalRecord) -> int:
        msg = TargetApproved(a.plane, np.asarray(a.T_world_probe), a.id, a.registration_id, override=a.override)
        return self._send(a.session_id, msg, lambda at: self.storage.mark_approval_acked(a.id, at))

    def _send_withdrawal(self, a: ApprovalRecord) -> int:
        msg = TargetWithdrawn(a.plane, a.id)
        return self._send(a.session_id, msg, lambda at: self.storage.mark_withdrawal_acked(a.id, at))

    def _send(self, session_id: str, message: Message, on_ack: Callable[[float], object]) -> int:
        """Send now if the session's headset channel is open (1), else leave it for the next connection (0)."""
        link = self.hub.headset(session_id)
        if link is None or not link.channel.is_open:
            return 0
        try:
            seq, fut = link.channel.send_tracked(message)
        except ChannelClosed:
            return 0
        task = asyncio.get_running_loop().create_task(
            self._await_ack(session_id, message, seq, fut, on_ack), name=f"pipg-ack-{message.TYPE}-{seq}"
        )
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return 1

    async def _await_ack(
        self, session_id: str, message: Message, seq: int, fut: asyncio.Future[float], on_ack: Callable[[float], object]
    ) -> None:
        done, _ = await asyncio.wait({fut}, timeout=self.ack_warn_s)
        if not done:
            log.warning(
                "the headset of session %s has not acknowledged %s #%d after %g s",
                session_id,
                message.TYPE,
                seq,
                self.ack_warn_s,
            )
        try:
            at = await fut
        except ChannelClosed:
            log.info(
                "%s #%d of session %s was not acknowledged before the link closed; it is sent again on reconnect",
                message.TYPE,
                seq,
                session_id,
            )
            return
        with contextlib.suppress(StorageError):  # the store closed (shutdown): undelivered, so sent again
            on_ack(at)

    async def stop(self) -> None:
        """Stop waiting for acks (app shutdown); unacknowledged messages are sent again on reconnect."""
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks)
