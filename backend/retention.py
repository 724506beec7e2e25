"""The records of deleted sessions, exported as JSON or CSV (the operator's API and ``pipg audit``).

Deleting a session removes its data (captures, registrations, jobs, approvals, tokens, files)
but not its record: a clinical decision must stay traceable after the session ends. What
stays is a tombstone (label, creation and deletion times, who deleted it) and every audit
entry, kept indefinitely; nothing in the API deletes them (retention: docs/protocol.md).
"""

from __future__ import annotations

import csv
import io
import json
from datetime import UTC, datetime

from backend.schemas import (
    AuditEntry,
    DeletedSessionInfo,
    DeletedSessionList,
    SessionRecordExport,
)
from backend.storage import Storage

#: Columns of the CSV export, one row per audit entry; ``details`` is the entry's JSON object.
CSV_COLUMNS = (
    "session_id",
    "id",
    "time",
    "time_utc",
    "actor",
    "actor_name",
    "client",
    "action",
    "plane",
    "registration_id",
    "details",
)

#: Columns of the CSV list of tombstones, one row per deleted session.
LIST_COLUMNS = (
    "id",
    "label",
    "created_at",
    "deleted_at",
    "deleted_at_utc",
    "deleted_by_role",
    "deleted_by_name",
    "deleted_by_client",
)

EXPORT_FORMATS = ("json", "csv")


def _utc(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds")


def session_record(storage: Storage, session_id: str) -> SessionRecordExport | None:
    """A deleted session's tombstone with its whole audit log, or None if no such session was deleted."""
    tombstone = storage.get_deleted_session(session_id)
    if tombstone is None:
        return None
    entries = [AuditEntry.of(a) for a in storage.list_audit(session_id)]
    return SessionRecordExport(session=DeletedSessionInfo.of(tombstone), entries=entries)


def record_csv(record: SessionRecordExport) -> str:
    """The record's audit entries as CSV (header row, then one row per entry, oldest first).

    The tombstone needs no row of its own: the ``session_deleted`` entry carries who deleted the
    session and when, with its label and creation time in ``details``.
    """
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for e in record.entries:
        writer.writerow(
            [
                record.session.id,
                e.id,
                repr(e.time),
                _utc(e.time),
                e.actor,
                e.actor_name,
                e.client or "",
                e.action,
                e.plane or "",
                e.registration_id or "",
                json.dumps(e.details, separators=(",", ":")),
            ]
        )
    return out.getvalue()


def _check(fmt: str) -> None:
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"export format is one of {', '.join(EXPORT_FORMATS)}, not {fmt!r}")


def render(record: SessionRecordExport, fmt: str) -> str:
    """The record in ``fmt`` (``json`` or ``csv``), ending with a newline."""
    _check(fmt)
    return record.model_dump_json(indent=1) + "\n" if fmt == "json" else record_csv(record)


def render_list(listing: DeletedSessionList, fmt: str) -> str:
    """The tombstones in ``fmt``: JSON as the API's list, or CSV (:data:`LIST_COLUMNS`)."""
    _check(fmt)
    if fmt == "json":
        return listing.model_dump_json(indent=1) + "\n"
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(LIST_COLUMNS)
    for d in listing.sessions:
        writer.writerow(
            [
                d.id,
                d.label or "",
                repr(d.created_at),
                repr(d.deleted_at),
                _utc(d.deleted_at),
                d.deleted_by.role,
                d.deleted_by.name,
                d.deleted_by.client or "",
            ]
        )
    return out.getvalue()
