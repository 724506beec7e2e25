"""What the store holds, as frozen values, and how a database row becomes one.

Why a module apart from :mod:`backend.storage`: the approval state machine
(:mod:`backend.approval_store`) reads and writes the same rows as the rest of the store,
and both build their records here, by column name (``sqlite3.Row``), so that a column
added by a migration cannot shift what a position means. The audit INSERT that every
decision shares lives here too, for the same reason.
"""

from __future__ import annotations

import json
import sqlite3
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any, TypeVar

from pipeline.geometry import check_rigid
from pipeline.spec import TERMINAL_JOB_STATES, JobStateName, SessionRole, TargetStateName

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_Record = TypeVar("_Record", bound="DataclassInstance")


def new_id() -> str:
    """A random 32-hex-digit identifier (UUID4): unguessable and collision-free in practice."""
    return uuid.uuid4().hex


def json_text(value: Any) -> str:
    """``value`` as compact JSON, the form of every JSON column (NaN refused: JSON has none)."""
    return json.dumps(value, separators=(",", ":"), allow_nan=False)


def rigid_matrix(T: Any) -> list[list[float]]:
    """(4,4) rigid transform as nested lists of floats (the stored and wire form).

    Raises:
        NotRigidError: (a ValueError) when ``T`` is not a rigid 4x4, before anything is written.
    """
    return check_rigid(T, "T_world_probe").tolist()


def insert_audit(
    db: sqlite3.Connection,
    session_id: str,
    actor: str | Actor,
    action: str,
    *,
    plane: str | None = None,
    registration_id: str | None = None,
    details: Mapping[str, Any] | None = None,
    now: float | None = None,
) -> None:
    """Append an audit entry inside the caller's transaction (so the entry and its change commit together)."""
    who = Actor.of(actor)
    db.execute(
        "INSERT INTO audit (time, session_id, actor, actor_name, client, action, plane, registration_id, details) "
        "VALUES (?,?,?,?,?,?,?,?,?)",
        (
            now or time.time(),
            session_id,
            who.role,
            who.name,
            who.client,
            action,
            plane,
            registration_id,
            json_text(dict(details or {})),
        ),
    )


def from_columns(cls: type[_Record], r: sqlite3.Row, **converted: Any) -> _Record:
    """A record built from the row's columns named as its fields; ``converted`` gives the fields that
    need more than the column's value (JSON text, a 0/1 boolean, several columns)."""
    return cls(**{f.name: converted[f.name] if f.name in converted else r[f.name] for f in fields(cls)})


@dataclass(frozen=True)
class Actor:
    """Who did something, as the audit log records it.

    Attributes:
        role: ``operator``, ``headset``, ``expert`` or ``system``.
        name: The person: a named token's name; the role itself for a session's own tokens,
            the operator token and the system (they name no one).
        client: The program the request declared (``X-PIPG-Client``), or None. Kept apart from
            ``name`` because the client chooses it: it says which program, never who.
    """

    role: str
    name: str
    client: str | None = None

    @classmethod
    def of(cls, who: str | Actor, client: str | None = None) -> Actor:
        """``who`` as an Actor: a bare role goes by its role's name; ``client`` fills in a missing client."""
        if isinstance(who, Actor):
            return who if client is None or who.client is not None else replace(who, client=client)
        return cls(who, who, client)


@dataclass(frozen=True)
class SessionRecord:
    id: str
    created_at: float
    label: str | None

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> SessionRecord:
        return from_columns(cls, r)


@dataclass(frozen=True)
class NamedTokenRecord:
    """A token issued to a person for one session (the token itself is never stored, only its SHA-256)."""

    id: str
    session_id: str
    role: SessionRole
    name: str
    created_at: float
    issued_by: str

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> NamedTokenRecord:
        return from_columns(cls, r)


@dataclass(frozen=True)
class DeletedSessionRecord:
    """The tombstone of a deleted session: its audit entries stay under its id.

    (:meth:`backend.storage.Storage.list_audit` reads them.)
    """

    id: str
    label: str | None
    created_at: float
    deleted_at: float
    deleted_by: Actor

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> DeletedSessionRecord:
        return from_columns(
            cls, r, deleted_by=Actor(r["deleted_by_role"], r["deleted_by_name"], r["deleted_by_client"])
        )


@dataclass(frozen=True)
class CaptureRecord:
    """A stored capture upload; ``path`` is relative to the data directory."""

    id: str
    session_id: str
    created_at: float
    path: str
    size_bytes: int
    sha256: str
    n_views: int
    n_points: int
    n_priors: int
    posture_hint: str | None
    simulation: bool

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> CaptureRecord:
        return from_columns(cls, r, simulation=bool(r["simulation"]))


@dataclass(frozen=True)
class JobRecord:
    """A job's persisted state; ``params`` and ``result`` are JSON values."""

    id: str
    session_id: str
    kind: str
    state: JobStateName
    stage: str | None
    fraction: float
    error: str | None
    params: Mapping[str, Any]
    result: Any
    created_at: float
    started_at: float | None
    finished_at: float | None
    updated_at: float

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> JobRecord:
        return from_columns(
            cls,
            r,
            fraction=float(r["fraction"]),
            params=json.loads(r["params"]),
            result=None if r["result"] is None else json.loads(r["result"]),
        )

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL_JOB_STATES


@dataclass(frozen=True)
class RegistrationRecord:
    """A stored registration result directory (``path`` relative to the data directory)."""

    id: str
    session_id: str
    capture_id: str
    job_id: str | None
    created_at: float
    path: str
    summary: Mapping[str, Any]

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> RegistrationRecord:
        return from_columns(cls, r, summary=json.loads(r["summary"]))


@dataclass(frozen=True)
class TargetRecord:
    """A proposed probe pose of one registration. ``T_world_probe``: (4,4) nested lists, P to W."""

    registration_id: str
    plane: str
    T_world_probe: list[list[float]]
    state: TargetStateName
    details: Mapping[str, Any]
    updated_at: float

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> TargetRecord:
        return from_columns(cls, r, T_world_probe=json.loads(r["T_world_probe"]), details=json.loads(r["details"]))


@dataclass(frozen=True)
class AuditRecord:
    id: int
    time: float
    session_id: str
    actor: str
    action: str
    plane: str | None
    registration_id: str | None
    details: Mapping[str, Any]
    actor_name: str
    client: str | None

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> AuditRecord:
        # Entries from before schema 4 name no person: their role stands for it.
        return from_columns(cls, r, details=json.loads(r["details"]), actor_name=r["actor_name"] or r["actor"])
