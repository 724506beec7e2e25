"""The approval state machine, as the database keeps it: approve, reject, acknowledge.

A target is ``proposed`` until the expert approves or rejects it. A session has at most one
*active* approval per plane, so that the headset never shows two poses for one plane: a new
approval supersedes the plane's active one, whichever registration of the session it belongs
to (that registration's target goes back to ``proposed``); a rejection withdraws the active
approval of its own registration's target. The headset's acknowledgements of the resulting
``target_approved`` and ``target_withdrawn`` messages are stored on the approval.

Why a module of its own: these transitions are the rules that decide what the headset shows,
and they read better apart from the store's files and migrations. Each function runs inside
a write transaction its caller holds (:meth:`backend.storage.Storage.approve_target` and its
siblings), so a decision, its target's new state and its audit entry commit together;
:mod:`backend.approvals` validates decisions and delivers them.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.records import (
    Actor,
    TargetRecord,
    from_columns,
    insert_audit,
    json_text,
    new_id,
    rigid_matrix,
)
from pipeline.spec import Decider, TargetStateName

#: How close two poses must be to count as the same approval (a repeated click, a resent request).
SAME_POSE_ATOL = 1e-9

_ACTIVE = "withdrawn_at IS NULL AND superseded_by IS NULL"
_ENDED = "(withdrawn_at IS NOT NULL OR superseded_by IS NOT NULL)"


@dataclass(frozen=True)
class ApprovalRecord:
    """An expert's approval of one plane's target, possibly with an adjusted pose.

    An approval is *active* while neither ``withdrawn_at`` (the target was rejected
    afterwards) nor ``superseded_by`` (the plane was approved again, with another pose
    or from another registration of the session) is set. ``acked_at`` is when the
    headset acknowledged its ``target_approved``; ``withdrawal_acked_at`` when it
    acknowledged the ``target_withdrawn`` that ended it. ``override_reason`` is set when
    the expert approved a target of a low-confidence registration (its quality check
    failed) and said why.
    """

    id: str
    session_id: str
    registration_id: str
    plane: str
    T_world_probe: list[list[float]]
    adjusted: bool
    decided_by: Decider
    decided_at: float
    acked_at: float | None
    withdrawn_at: float | None
    superseded_by: str | None
    withdrawal_acked_at: float | None = None
    override_reason: str | None = None

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> ApprovalRecord:
        return from_columns(cls, r, T_world_probe=json.loads(r["T_world_probe"]), adjusted=bool(r["adjusted"]))

    @property
    def active(self) -> bool:
        return self.withdrawn_at is None and self.superseded_by is None

    @property
    def override(self) -> bool:
        """Approved against a failed quality check (the headset is told so in ``target_approved``)."""
        return self.override_reason is not None


@dataclass(frozen=True)
class ApproveOutcome:
    """What :func:`approve` did.

    Attributes:
        approval: The active approval of the plane after the call.
        created: False when the same pose was already approved (nothing changed).
        superseded: The approval this one replaced (same plane, same session), whose
            withdrawal the headset must be told before the new approval; None if none.
    """

    approval: ApprovalRecord
    created: bool
    superseded: ApprovalRecord | None = None


@dataclass(frozen=True)
class RejectOutcome:
    """What :func:`reject` did: ``changed`` is False for a repeated rejection;
    ``withdrawn`` is the approval it withdrew (the headset must be told), if any."""

    target: TargetRecord
    changed: bool
    withdrawn: ApprovalRecord | None


# --------------------------------------------------------------------------- reads


def get(db: sqlite3.Connection, approval_id: str) -> ApprovalRecord | None:
    r = db.execute("SELECT * FROM approvals WHERE id=?", (approval_id,)).fetchone()
    return None if r is None else ApprovalRecord.from_row(r)


def of_session(db: sqlite3.Connection, session_id: str, *, active_only: bool = False) -> list[ApprovalRecord]:
    """The session's approvals (only the active ones with ``active_only``), oldest first."""
    sql = "SELECT * FROM approvals WHERE session_id=?" + (f" AND {_ACTIVE}" if active_only else "")
    return [ApprovalRecord.from_row(r) for r in db.execute(sql + " ORDER BY decided_at", (session_id,))]


def pending_withdrawals(db: sqlite3.Connection, session_id: str) -> list[ApprovalRecord]:
    """Ended approvals whose withdrawal the headset has not acknowledged, oldest first."""
    rows = db.execute(
        f"SELECT * FROM approvals WHERE session_id=? AND {_ENDED} AND withdrawal_acked_at IS NULL ORDER BY decided_at",
        (session_id,),
    )
    return [ApprovalRecord.from_row(r) for r in rows]


def _active(db: sqlite3.Connection, session_id: str, plane: str) -> ApprovalRecord | None:
    """The session's active approval of ``plane`` (whichever registration it belongs to)."""
    r = db.execute(
        f"SELECT * FROM approvals WHERE session_id=? AND plane=? AND {_ACTIVE}", (session_id, plane)
    ).fetchone()
    return None if r is None else ApprovalRecord.from_row(r)


def _target(db: sqlite3.Connection, registration_id: str, plane: str) -> tuple[TargetRecord, str]:
    """A plane's target and its registration's session id; KeyError when there is none."""
    r = db.execute(
        "SELECT targets.*, registrations.session_id AS session_id FROM targets "
        "JOIN registrations ON registrations.id = targets.registration_id "
        "WHERE targets.registration_id=? AND targets.plane=?",
        (registration_id, plane),
    ).fetchone()
    if r is None:
        raise KeyError(f"registration {registration_id} has no target for plane {plane!r}")
    return TargetRecord.from_row(r), r["session_id"]


def _set_target_state(
    db: sqlite3.Connection, registration_id: str, plane: str, state: TargetStateName, now: float
) -> None:
    db.execute(
        "UPDATE targets SET state=?, updated_at=? WHERE registration_id=? AND plane=?",
        (state, now, registration_id, plane),
    )


# --------------------------------------------------------------------------- transitions


def approve(
    db: sqlite3.Connection,
    registration_id: str,
    plane: str,
    who: Actor,
    T_world_probe: Any | None = None,
    *,
    override_reason: str | None = None,
    quality_reasons: Sequence[str] = (),
) -> ApproveOutcome:
    """Approve a plane's target, idempotently, and audit it (see the module docstring for the rules).

    Args:
        who: The person who decides; ``who.client`` is recorded in the audit entry.
        T_world_probe: Optional adjusted (4,4) pose; None approves the proposed pose.
            The caller validates its distance from the proposed one.
        override_reason: The expert's reason for approving although the registration's
            quality check failed (the caller decides that an override is needed); stored
            with the approval and audited with ``quality_reasons``, the failed checks.

    Returns:
        The outcome: approving again with the same pose returns the active approval
        with ``created=False`` (no new row, no new audit entry).

    Raises:
        KeyError: no such registration or plane.
        NotRigidError: ``T_world_probe`` is not a rigid transform.
    """
    now = time.time()
    target, session_id = _target(db, registration_id, plane)
    pose = rigid_matrix(target.T_world_probe if T_world_probe is None else T_world_probe)
    adjusted = not np.allclose(pose, target.T_world_probe, rtol=0, atol=SAME_POSE_ATOL)
    active = _active(db, session_id, plane)
    if (
        active is not None
        and active.registration_id == registration_id
        and np.allclose(active.T_world_probe, pose, rtol=0, atol=SAME_POSE_ATOL)
    ):
        return ApproveOutcome(active, False, None)
    aid = new_id()
    db.execute(
        "INSERT INTO approvals (id, session_id, registration_id, plane, T_world_probe, adjusted, decided_by, "
        "decided_at, override_reason) VALUES (?,?,?,?,?,?,?,?,?)",
        (aid, session_id, registration_id, plane, json_text(pose), int(adjusted), who.role, now, override_reason),
    )
    if active is not None:
        db.execute("UPDATE approvals SET superseded_by=? WHERE id=?", (aid, active.id))
        if active.registration_id != registration_id:
            _set_target_state(db, active.registration_id, plane, "proposed", now)
    _set_target_state(db, registration_id, plane, "approved", now)
    insert_audit(
        db,
        session_id,
        who,
        "approve",
        plane=plane,
        registration_id=registration_id,
        details={
            "approval_id": aid,
            "adjusted": adjusted,
            "T_world_probe": pose,
            "proposed_T_world_probe": target.T_world_probe,
            "supersedes": active.id if active else None,
            "supersedes_registration_id": active.registration_id if active else None,
            "client": who.client,
            "override": override_reason is not None,
            **(
                {"override_reason": override_reason, "quality_reasons": list(quality_reasons)}
                if override_reason is not None
                else {}
            ),
        },
        now=now,
    )
    approval = get(db, aid)
    if approval is None:
        raise RuntimeError(f"approval {aid} vanished inside its own transaction")
    return ApproveOutcome(approval, True, None if active is None else get(db, active.id))


def reject(
    db: sqlite3.Connection, registration_id: str, plane: str, who: Actor, reason: str | None = None
) -> RejectOutcome:
    """Reject a plane's target, withdrawing its active approval if there is one; idempotent and audited.

    Raises:
        KeyError: no such registration or plane.
    """
    now = time.time()
    target, session_id = _target(db, registration_id, plane)
    if target.state == "rejected":
        return RejectOutcome(target, False, None)
    active = _active(db, session_id, plane)
    if active is not None and active.registration_id != registration_id:
        active = None  # the plane's pose on the headset comes from another registration: it stays
    if active is not None:
        db.execute("UPDATE approvals SET withdrawn_at=? WHERE id=?", (now, active.id))
    _set_target_state(db, registration_id, plane, "rejected", now)
    insert_audit(
        db,
        session_id,
        who,
        "reject",
        plane=plane,
        registration_id=registration_id,
        details={
            "reason": reason,
            "T_world_probe": target.T_world_probe,
            "withdrawn_approval_id": active.id if active else None,
            "client": who.client,
        },
        now=now,
    )
    rejected, _ = _target(db, registration_id, plane)
    return RejectOutcome(rejected, True, None if active is None else get(db, active.id))


#: The acknowledgements a headset sends: the column that records each, and its audit action.
_ACKS = {"approval": ("acked_at", "approval_acked"), "withdrawal": ("withdrawal_acked_at", "withdrawal_acked")}


def mark_acked(db: sqlite3.Connection, approval_id: str, what: str, at: float | None = None) -> bool:
    """Record the headset's acknowledgement of an approval (``what="approval"``) or of its withdrawal
    (``"withdrawal"``); the first ack wins. Audited; False when there was nothing to record."""
    column, action = _ACKS[what]
    now = at or time.time()
    r = db.execute("SELECT * FROM approvals WHERE id=?", (approval_id,)).fetchone()
    if r is None or r[column] is not None:
        return False
    db.execute(f"UPDATE approvals SET {column}=? WHERE id=?", (now, approval_id))
    insert_audit(
        db,
        r["session_id"],
        "headset",
        action,
        plane=r["plane"],
        registration_id=r["registration_id"],
        details={"approval_id": approval_id},
        now=now,
    )
    return True
