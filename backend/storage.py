"""Durable state of the service: one SQLite database plus files under the data directory.

Layout::

    <data_dir>/pipg.sqlite3                          sessions, captures, jobs, registrations,
                                                     targets, approvals, audit
    <data_dir>/sessions/<session_id>/captures/<capture_id>.zip
    <data_dir>/sessions/<session_id>/registrations/<registration_id>/   result.json, targets.json, ...
    <data_dir>/tmp/                                  staging area (same file system, emptied at start)
    <data_dir>/reserve                               space set aside for deleting on a full disk

Why this design: a restart must lose nothing and a failure must leave nothing
half-written. Rows change only inside transactions (``BEGIN IMMEDIATE`` ... ``COMMIT``),
binary data is staged under ``tmp/`` and renamed into place (``os.replace`` is atomic
on one file system) *inside* the transaction that inserts its row, so either both
exist or neither. A crash between the rename and the commit can leave a file without
a row; :meth:`Storage.open` sweeps such orphans and the staging area at start.

Thread safety: jobs run in worker threads, so one connection is shared under a
re-entrant lock (``sqlite3`` connections must not be used concurrently). Every
operation is short; nothing holds the lock across slow work.

Times are Unix seconds (float). Rigid transforms are stored as JSON 4x4 nested lists.

The records and their mapping from rows (by column name) live in :mod:`backend.records`, the
approval state machine in :mod:`backend.approval_store`; :class:`Storage` holds the connection and
the transactions they run in, and is what the rest of the service calls.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shutil
import sqlite3
import string
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from backend import approval_store
from backend.approval_store import ApprovalRecord, ApproveOutcome, RejectOutcome
from backend.records import (
    Actor,
    AuditRecord,
    CaptureRecord,
    DeletedSessionRecord,
    JobRecord,
    NamedTokenRecord,
    RegistrationRecord,
    SessionRecord,
    TargetRecord,
    insert_audit,
    json_text,
    new_id,
    rigid_matrix,
)
from pipeline.atomic import replace_atomically
from pipeline.spec import (
    ACTIVE_JOB_STATES,
    DECIDERS,
    JOB_STATES,
    SESSION_ROLES,
    TARGET_STATES,
    SessionRole,
)

log = logging.getLogger(__name__)

#: 2: ``approvals.withdrawal_acked_at`` (the headset's ack of a ``target_withdrawn``).
#: 3: ``approvals.override_reason`` (an approval of a low-confidence registration's target).
#: 4: named tokens (``tokens``), the person in the audit (``audit.actor_name``, ``audit.client``),
#:    tombstones of deleted sessions (``deleted_sessions``).
SCHEMA_VERSION = 4

INTERRUPTED_MESSAGE = "interrupted by a server restart"


def sql_in(values: Sequence[str]) -> str:
    """``values`` as the SQL list of a ``CHECK (column IN ...)``: ``('a', 'b')``.

    Why the exact spacing: SQLite keeps a table's ``CREATE`` text, so a database created before the
    constraints were built from the spec holds this same text, and ``_SCHEMA``'s ``IF NOT EXISTS``
    finds nothing to change (no migration).
    """
    bad = [v for v in values if not v.replace("_", "").isalnum()]
    if bad or not values:
        raise ValueError(f"a CHECK list takes plain names only, got {list(values)}")
    return "(" + ", ".join(f"'{v}'" for v in values) + ")"


# The closed sets' CHECK constraints are built from the spec's tuples ($job_states, ...), so that the
# database refuses exactly what the code refuses. ``approvals.decided_by`` is who decided: a session's
# roles, or the operator.
_SCHEMA = string.Template("""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    created_at REAL NOT NULL,
    label TEXT,
    headset_token_sha256 TEXT NOT NULL UNIQUE,
    expert_token_sha256 TEXT NOT NULL UNIQUE
);
CREATE TABLE IF NOT EXISTS captures (
    id TEXT PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    created_at REAL NOT NULL,
    path TEXT NOT NULL,
    size_bytes INTEGER NOT NULL,
    sha256 TEXT NOT NULL,
    n_views INTEGER NOT NULL,
    n_points INTEGER NOT NULL,
    n_priors INTEGER NOT NULL,
    posture_hint TEXT,
    simulation INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS captures_session ON captures(session_id, created_at);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    kind TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN $job_states),
    stage TEXT,
    fraction REAL NOT NULL DEFAULT 0,
    error TEXT,
    params TEXT NOT NULL DEFAULT '{}',
    result TEXT,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    updated_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_session ON jobs(session_id, created_at);
CREATE TABLE IF NOT EXISTS registrations (
    id TEXT PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    capture_id TEXT NOT NULL REFERENCES captures(id) ON DELETE CASCADE,
    job_id TEXT REFERENCES jobs(id) ON DELETE SET NULL,
    created_at REAL NOT NULL,
    path TEXT NOT NULL,
    summary TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS registrations_session ON registrations(session_id, created_at);
CREATE TABLE IF NOT EXISTS targets (
    registration_id TEXT NOT NULL REFERENCES registrations(id) ON DELETE CASCADE,
    plane TEXT NOT NULL,
    T_world_probe TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN $target_states),
    details TEXT NOT NULL DEFAULT '{}',
    updated_at REAL NOT NULL,
    PRIMARY KEY (registration_id, plane)
);
CREATE TABLE IF NOT EXISTS approvals (
    id TEXT PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    registration_id TEXT NOT NULL REFERENCES registrations(id) ON DELETE CASCADE,
    plane TEXT NOT NULL,
    T_world_probe TEXT NOT NULL,
    adjusted INTEGER NOT NULL,
    decided_by TEXT NOT NULL CHECK (decided_by IN $deciders),
    decided_at REAL NOT NULL,
    acked_at REAL,
    withdrawn_at REAL,
    superseded_by TEXT,
    withdrawal_acked_at REAL,
    override_reason TEXT
);
CREATE INDEX IF NOT EXISTS approvals_target ON approvals(registration_id, plane, decided_at);
-- The audit log outlives its session on purpose (no foreign key): who decided what stays on record.
-- actor is the role; actor_name the person (a named token's name, else the role); client the
-- program the request declared (X-PIPG-Client).
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    session_id TEXT NOT NULL,
    actor TEXT NOT NULL,
    action TEXT NOT NULL,
    plane TEXT,
    registration_id TEXT,
    details TEXT NOT NULL DEFAULT '{}',
    actor_name TEXT,
    client TEXT
);
CREATE INDEX IF NOT EXISTS audit_session ON audit(session_id, id);
-- Tokens issued to a person (a name and a role) for one session, besides the session's own two.
CREATE TABLE IF NOT EXISTS tokens (
    id TEXT PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    token_sha256 TEXT NOT NULL UNIQUE,
    role TEXT NOT NULL CHECK (role IN $roles),
    name TEXT NOT NULL,
    created_at REAL NOT NULL,
    issued_by TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS tokens_session ON tokens(session_id);
-- What stays of a deleted session besides its audit entries (retention: docs/protocol.md).
CREATE TABLE IF NOT EXISTS deleted_sessions (
    id TEXT PRIMARY KEY,
    label TEXT,
    created_at REAL NOT NULL,
    deleted_at REAL NOT NULL,
    deleted_by_role TEXT NOT NULL,
    deleted_by_name TEXT NOT NULL,
    deleted_by_client TEXT
);
""").substitute(
    job_states=sql_in(JOB_STATES),
    target_states=sql_in(TARGET_STATES),
    deciders=sql_in(DECIDERS),
    roles=sql_in(SESSION_ROLES),
)


def _migrate_1_to_2(db: sqlite3.Connection) -> None:
    """Schema 1 → 2: approvals remember when the headset acknowledged their withdrawal."""
    db.execute("ALTER TABLE approvals ADD COLUMN withdrawal_acked_at REAL")
    db.execute("UPDATE meta SET value='2' WHERE key='schema_version'")


def _migrate_2_to_3(db: sqlite3.Connection) -> None:
    """Schema 2 → 3: approvals remember the expert's override of a failed quality check."""
    db.execute("ALTER TABLE approvals ADD COLUMN override_reason TEXT")
    db.execute("UPDATE meta SET value='3' WHERE key='schema_version'")


def _migrate_3_to_4(db: sqlite3.Connection) -> None:
    """Schema 3 → 4: audit entries name the person and the client in columns of their own.

    The ``tokens`` and ``deleted_sessions`` tables are new (``_SCHEMA`` creates them). Existing
    entries were made with the session's own tokens, so their person is their role; their client
    is copied from ``details.client`` (which stays, as every entry's details do).
    """
    db.execute("ALTER TABLE audit ADD COLUMN actor_name TEXT")
    db.execute("ALTER TABLE audit ADD COLUMN client TEXT")
    db.execute("UPDATE audit SET actor_name=actor")
    rows = db.execute("SELECT id, details FROM audit WHERE details LIKE '%\"client\"%'").fetchall()
    for r in rows:
        client = json.loads(r["details"]).get("client")
        if isinstance(client, str):
            db.execute("UPDATE audit SET client=? WHERE id=?", (client, r["id"]))
    db.execute("UPDATE meta SET value='4' WHERE key='schema_version'")


class StorageError(RuntimeError):
    """The stored state cannot be read or changed as asked (a bug or a broken data directory)."""


class StorageFull(StorageError):
    """The data directory's file system is full or over quota, so nothing was stored (HTTP 507)."""

    def __init__(self, what: str = "nothing was stored"):
        super().__init__(
            f"the disk holding the PIPG data is full ({what}); free space, e.g. by deleting "
            "finished sessions, and try again"
        )


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` says that the file system is full (ENOSPC), or the user's quota is spent (EDQUOT)."""
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    # SQLite maps ENOSPC to SQLITE_FULL ("database or disk is full").
    return isinstance(exc, sqlite3.Error) and getattr(exc, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL


def fsync_file(path: Path) -> None:
    """Flush a file's data to disk so that a rename after it publishes complete content."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --------------------------------------------------------------------------- storage


class Storage:
    """The service's database and file store (see the module docstring for the layout).

    Args:
        data_dir: Root directory; created if missing.
    """

    def __init__(self, data_dir: str | os.PathLike[str], *, disk_reserve_bytes: int = 0):
        self.data_dir = Path(data_dir).resolve()
        self.disk_reserve_bytes = disk_reserve_bytes
        self.data_dir.mkdir(parents=True, exist_ok=True)
        (self.data_dir / "sessions").mkdir(exist_ok=True)
        self.tmp_dir.mkdir(exist_ok=True)
        self._lock = threading.RLock()
        self._db = sqlite3.connect(
            self.data_dir / "pipg.sqlite3", isolation_level=None, check_same_thread=False, timeout=30.0
        )
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        # FULL: a committed transaction survives a power cut, not only a process crash.
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)
        self._closed = False
        with self._tx() as db:
            row = db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                db.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            elif int(row["value"]) in (1, 2, 3):
                if int(row["value"]) == 1:
                    _migrate_1_to_2(db)
                if int(row["value"]) <= 2:
                    _migrate_2_to_3(db)
                _migrate_3_to_4(db)
            elif int(row["value"]) != SCHEMA_VERSION:
                raise StorageError(
                    f"{self.data_dir}: database schema version {row['value']}, this PIPG uses {SCHEMA_VERSION}"
                )

    @classmethod
    def open(cls, data_dir: str | os.PathLike[str], *, disk_reserve_bytes: int = 0) -> Storage:
        """Open the store as a (re)starting server does: sweep orphans, fail interrupted jobs, and set
        ``disk_reserve_bytes`` aside (:meth:`delete_session` gives them up on a full disk)."""
        s = cls(data_dir, disk_reserve_bytes=disk_reserve_bytes)
        s.sweep()
        s.fail_interrupted_jobs()
        s.reserve_space()
        return s

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._db.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def tmp_dir(self) -> Path:
        return self.data_dir / "tmp"

    def session_dir(self, session_id: str) -> Path:
        return self.data_dir / "sessions" / session_id

    def abspath(self, rel: str) -> Path:
        """Absolute path of a stored ``path`` column."""
        return self.data_dir / rel

    def staging_path(self, suffix: str = "") -> Path:
        """A fresh, unused path under ``tmp/`` (same file system as the store) for staging a file or directory."""
        return self.tmp_dir / f"{new_id()}{suffix}"

    @property
    def reserve_path(self) -> Path:
        return self.data_dir / "reserve"

    def reserve_space(self) -> bool:
        """(Re)create the reserve file of ``disk_reserve_bytes``; best effort, True if it is in place.

        Random bytes, written and flushed: a sparse, fallocated or zero-filled file reserves
        nothing on a compressing or copy-on-write file system.
        """
        if self.disk_reserve_bytes <= 0:
            return False
        with contextlib.suppress(OSError):
            if self.reserve_path.stat().st_size >= self.disk_reserve_bytes:
                return True
        partial = self.data_dir / "reserve.partial"
        try:
            with open(partial, "wb") as f:
                n = self.disk_reserve_bytes
                f.writelines(os.urandom(min(1 << 20, n - start)) for start in range(0, n, 1 << 20))
                f.flush()
                os.fsync(f.fileno())
            os.replace(partial, self.reserve_path)
            return True
        except OSError as e:
            partial.unlink(missing_ok=True)
            log.warning(
                "cannot set %d bytes aside in %s (%s): on a full disk, deleting a session may fail",
                self.disk_reserve_bytes,
                self.reserve_path,
                e.strerror or e,
            )
            return False

    def _release_reserve(self) -> None:
        self.reserve_path.unlink(missing_ok=True)

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """A write transaction: committed if the block ends normally, rolled back otherwise.

        Raises:
            StorageFull: the disk is full (in the block or at COMMIT, where WAL mode writes).
        """
        with self._lock:
            if getattr(self, "_closed", False):
                raise StorageError("the store is closed")
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
                self._db.execute("COMMIT")
            except BaseException as e:
                # After a failed COMMIT (a full disk) SQLite may have rolled back already, or not.
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                if is_disk_full(e):
                    raise StorageFull() from e
                raise

    @contextlib.contextmanager
    def _publishing(self, staged: Path, dest: Path) -> Iterator[sqlite3.Connection]:
        """A transaction that also renames ``staged`` to ``dest``: both happen or neither.

        The rename is the transaction's last step before COMMIT; if anything fails after
        it (the commit itself), the file is moved back so no row-less file stays published.
        """
        if not Path(staged).resolve().is_relative_to(self.tmp_dir):
            raise StorageError(f"{staged} is not under the staging directory {self.tmp_dir}")
        try:
            with self._tx() as db:
                yield db
                dest.parent.mkdir(parents=True, exist_ok=True)
                replace_atomically(staged, dest)
        except BaseException:
            if dest.exists() and not staged.exists():
                os.replace(dest, staged)
            raise

    @contextlib.contextmanager
    def _reading(self) -> Iterator[sqlite3.Connection]:
        """The connection, held under the lock, for reads outside a write transaction."""
        with self._lock:
            if self._closed:
                raise StorageError("the store is closed")
            yield self._db

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._reading() as db:
            return db.execute(sql, args).fetchall()

    # ------------------------------------------------------------------ start-up

    def sweep(self) -> list[Path]:
        """Remove what an interrupted write may have left: the staging area, and files or
        directories under ``sessions/`` that no row refers to. Returns what was removed."""
        removed: list[Path] = []
        for p in self.tmp_dir.iterdir():
            _remove(p)
            removed.append(p)
        sessions = {r["id"] for r in self._query("SELECT id FROM sessions")}
        known = {r["path"] for r in self._query("SELECT path FROM captures UNION SELECT path FROM registrations")}
        for sdir in (self.data_dir / "sessions").iterdir():
            if sdir.name not in sessions:
                _remove(sdir)
                removed.append(sdir)
                continue
            for kind in ("captures", "registrations"):
                for p in (sdir / kind).glob("*") if (sdir / kind).is_dir() else ():
                    if p.relative_to(self.data_dir).as_posix() not in known:
                        _remove(p)
                        removed.append(p)
        return removed

    def fail_interrupted_jobs(self) -> int:
        """Mark jobs left ``queued``/``running`` by a previous server as failed; returns how many."""
        now = time.time()
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET state=?, error=?, finished_at=?, updated_at=? "
                f"WHERE state IN {sql_in(ACTIVE_JOB_STATES)}",
                ("failed", INTERRUPTED_MESSAGE, now, now),
            )
            return cur.rowcount

    # ------------------------------------------------------------------ sessions

    def create_session(
        self,
        headset_token_sha256: str,
        expert_token_sha256: str,
        label: str | None = None,
        *,
        created_by: str | Actor = "operator",
    ) -> SessionRecord:
        """Insert a session with the SHA-256 hex digests of its two tokens (never the tokens)."""
        rec = SessionRecord(new_id(), time.time(), label)
        with self._tx() as db:
            db.execute(
                "INSERT INTO sessions (id, created_at, label, headset_token_sha256, expert_token_sha256) "
                "VALUES (?,?,?,?,?)",
                (rec.id, rec.created_at, label, headset_token_sha256, expert_token_sha256),
            )
            insert_audit(db, rec.id, created_by, "session_created", now=rec.created_at)
        return rec

    def get_session(self, session_id: str) -> SessionRecord | None:
        rows = self._query("SELECT * FROM sessions WHERE id=?", (session_id,))
        return SessionRecord.from_row(rows[0]) if rows else None

    def list_sessions(self) -> list[SessionRecord]:
        return [SessionRecord.from_row(r) for r in self._query("SELECT * FROM sessions ORDER BY created_at")]

    def session_token_hashes(self, session_id: str) -> dict[str, str] | None:
        """``{"headset": sha256hex, "expert": sha256hex}`` of a session, or None if it does not exist."""
        rows = self._query("SELECT headset_token_sha256, expert_token_sha256 FROM sessions WHERE id=?", (session_id,))
        if not rows:
            return None
        return {role: rows[0][f"{role}_token_sha256"] for role in SESSION_ROLES}

    def find_token(self, token_sha256: str) -> tuple[str, str] | None:
        """``(session_id, role)`` owning a token digest (a session's own or a named one), or None."""
        rows = self._query(
            "SELECT id AS session_id, CASE WHEN headset_token_sha256=? THEN 'headset' ELSE 'expert' END AS role "
            "FROM sessions WHERE headset_token_sha256=? OR expert_token_sha256=? "
            "UNION ALL SELECT session_id, role FROM tokens WHERE token_sha256=?",
            (token_sha256, token_sha256, token_sha256, token_sha256),
        )
        return (rows[0]["session_id"], rows[0]["role"]) if rows else None

    def issue_token(
        self, session_id: str, token_sha256: str, role: SessionRole, name: str, issued_by: str | Actor
    ) -> NamedTokenRecord:
        """Store a token issued to the person ``name`` (by its SHA-256 digest) and audit the issue.

        The caller validates ``name``; ``role`` must be a session role.

        Raises:
            KeyError: no such session.
            ValueError: ``role`` is not ``headset`` or ``expert``.
        """
        if role not in SESSION_ROLES:
            raise ValueError(f"a token's role is one of {', '.join(SESSION_ROLES)}, not {role!r}")
        issuer = Actor.of(issued_by)
        rec = NamedTokenRecord(new_id(), session_id, role, name, time.time(), issuer.name)
        with self._tx() as db:
            if db.execute("SELECT 1 FROM sessions WHERE id=?", (session_id,)).fetchone() is None:
                raise KeyError(f"no session {session_id}")
            db.execute(
                "INSERT INTO tokens (id, session_id, token_sha256, role, name, created_at, issued_by) "
                "VALUES (?,?,?,?,?,?,?)",
                (rec.id, session_id, token_sha256, role, name, rec.created_at, issuer.name),
            )
            insert_audit(
                db,
                session_id,
                issuer,
                "token_issued",
                now=rec.created_at,
                details={"token_id": rec.id, "name": name, "role": role},
            )
        return rec

    def find_named_token(self, token_sha256: str) -> NamedTokenRecord | None:
        """The named token with this digest, or None (a session's own token is not a named one)."""
        rows = self._query("SELECT * FROM tokens WHERE token_sha256=?", (token_sha256,))
        return NamedTokenRecord.from_row(rows[0]) if rows else None

    def list_named_tokens(self, session_id: str) -> list[NamedTokenRecord]:
        return [
            NamedTokenRecord.from_row(r)
            for r in self._query("SELECT * FROM tokens WHERE session_id=? ORDER BY created_at", (session_id,))
        ]

    def delete_session(self, session_id: str, actor: str | Actor) -> bool:
        """Delete a session's rows and files, keeping its tombstone and audit entries.

        The tombstone (:meth:`get_deleted_session`) records the label, the creation time, when
        and by whom the session was deleted; the audit log keeps every entry and a
        ``session_deleted`` one. Its named tokens go with it (they stop working).
        """
        who = Actor.of(actor)
        now = time.time()
        # Deleting must work on a full disk, since it is how space is freed; but SQLite needs room
        # in its write-ahead log even to delete. Each failure frees more: the reserve, then the
        # session's own files (the caller wants them gone; its rows follow on the retry).
        steps = (lambda: None, self._release_reserve, lambda: self._remove_session_files(session_id))
        for attempt, free_space in enumerate(steps):
            free_space()
            try:
                with self._tx() as db:
                    row = db.execute("SELECT * FROM sessions WHERE id=?", (session_id,)).fetchone()
                    if row is None:
                        return False
                    db.execute("DELETE FROM sessions WHERE id=?", (session_id,))
                    db.execute(
                        "INSERT INTO deleted_sessions (id, label, created_at, deleted_at, deleted_by_role, "
                        "deleted_by_name, deleted_by_client) VALUES (?,?,?,?,?,?,?)",
                        (session_id, row["label"], row["created_at"], now, who.role, who.name, who.client),
                    )
                    insert_audit(
                        db,
                        session_id,
                        who,
                        "session_deleted",
                        now=now,
                        details={"label": row["label"], "created_at": row["created_at"]},
                    )
                break
            except StorageFull:
                log.warning(
                    "deleting session %s: the disk is full (attempt %d of %d)", session_id, attempt + 1, len(steps)
                )
                if attempt == len(steps) - 1:
                    raise StorageFull(
                        "the session's files are deleted but its record is not; delete it again"
                    ) from None
        self._remove_session_files(session_id)
        self.reserve_space()
        return True

    def _remove_session_files(self, session_id: str) -> None:
        sdir = self.session_dir(session_id)
        if sdir.exists():
            # Rename first so that a crash mid-delete leaves only a staging leftover, swept at start.
            trash = self.staging_path(".deleted")
            os.replace(sdir, trash)
            shutil.rmtree(trash, ignore_errors=True)

    # ------------------------------------------------------------------ captures

    def store_capture(
        self,
        session_id: str,
        staged: Path,
        *,
        sha256: str,
        n_views: int,
        n_points: int,
        n_priors: int,
        posture_hint: str | None,
        simulation: bool,
    ) -> CaptureRecord:
        """Move a validated, staged capture .zip into the session and insert its row, atomically.

        ``staged`` must lie under :attr:`tmp_dir`. On any failure the row is not inserted
        and the file is not left in the session directory.
        """
        cid = new_id()
        dest = self.session_dir(session_id) / "captures" / f"{cid}.zip"
        rel = dest.relative_to(self.data_dir).as_posix()
        rec = CaptureRecord(
            cid,
            session_id,
            time.time(),
            rel,
            staged.stat().st_size,
            sha256,
            n_views,
            n_points,
            n_priors,
            posture_hint,
            simulation,
        )
        with self._publishing(staged, dest) as db:
            db.execute(
                "INSERT INTO captures (id, session_id, created_at, path, size_bytes, sha256, n_views, n_points, "
                "n_priors, posture_hint, simulation) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                (
                    rec.id,
                    session_id,
                    rec.created_at,
                    rel,
                    rec.size_bytes,
                    sha256,
                    n_views,
                    n_points,
                    n_priors,
                    posture_hint,
                    int(simulation),
                ),
            )
            insert_audit(db, session_id, "headset", "capture_uploaded", details={"capture_id": cid}, now=rec.created_at)
        return rec

    def get_capture(self, capture_id: str) -> CaptureRecord | None:
        rows = self._query("SELECT * FROM captures WHERE id=?", (capture_id,))
        return CaptureRecord.from_row(rows[0]) if rows else None

    def list_captures(self, session_id: str) -> list[CaptureRecord]:
        return [
            CaptureRecord.from_row(r)
            for r in self._query("SELECT * FROM captures WHERE session_id=? ORDER BY created_at", (session_id,))
        ]

    # ------------------------------------------------------------------ jobs

    def create_job(self, session_id: str, kind: str, params: Mapping[str, Any] | None = None) -> JobRecord:
        now = time.time()
        jid = new_id()
        with self._tx() as db:
            db.execute(
                "INSERT INTO jobs (id, session_id, kind, state, params, created_at, updated_at) VALUES (?,?,?,?,?,?,?)",
                (jid, session_id, kind, "queued", json_text(dict(params or {})), now, now),
            )
            # Read back in the same transaction: a session deleted meanwhile cannot take the row away.
            return JobRecord.from_row(db.execute("SELECT * FROM jobs WHERE id=?", (jid,)).fetchone())

    def update_job(self, job_id: str, **fields: Any) -> bool:
        """Set job columns (state, stage, fraction, error, result, started_at, finished_at).

        Returns False when the job no longer exists (its session was deleted), so that
        a worker finishing late never fails or resurrects it.
        """
        allowed = {"state", "stage", "fraction", "error", "result", "started_at", "finished_at"}
        bad = set(fields) - allowed
        if bad:
            raise ValueError(f"unknown job fields {sorted(bad)}")
        if "state" in fields and fields["state"] not in JOB_STATES:
            raise ValueError(f"unknown job state {fields['state']!r}")
        if "result" in fields:
            fields["result"] = json_text(fields["result"])
        fields["updated_at"] = time.time()
        cols = ", ".join(f"{k}=?" for k in fields)
        with self._tx() as db:
            cur = db.execute(f"UPDATE jobs SET {cols} WHERE id=?", (*fields.values(), job_id))
            return cur.rowcount > 0

    def get_job(self, job_id: str) -> JobRecord | None:
        rows = self._query("SELECT * FROM jobs WHERE id=?", (job_id,))
        return JobRecord.from_row(rows[0]) if rows else None

    def list_jobs(self, session_id: str) -> list[JobRecord]:
        return [
            JobRecord.from_row(r)
            for r in self._query("SELECT * FROM jobs WHERE session_id=? ORDER BY created_at", (session_id,))
        ]

    # ------------------------------------------------------------------ registrations and targets

    def store_registration(
        self,
        session_id: str,
        capture_id: str,
        job_id: str | None,
        staged_dir: Path,
        summary: Mapping[str, Any],
        targets: Sequence[Mapping[str, Any]],
        *,
        requested_by: str | Actor | None = None,
        client: str | None = None,
    ) -> RegistrationRecord:
        """Move a staged result directory into the session and insert the registration and
        its proposed targets in one transaction.

        Args:
            staged_dir: A directory under :attr:`tmp_dir` written by ``RegistrationResult.save``.
            summary: A small JSON summary for listings (posture, timings...).
            targets: Entries of targets.json: each with ``plane`` and ``T_world_probe`` (4x4);
                the other keys are kept as the target's details.
            requested_by, client: Who asked for the registration (a role or the person, ``X-PIPG-Client``),
                for the audit log.
        """
        requester = None if requested_by is None else Actor.of(requested_by, client)
        rid = new_id()
        dest = self.session_dir(session_id) / "registrations" / rid
        rel = dest.relative_to(self.data_dir).as_posix()
        now = time.time()
        rows = []
        for t in targets:
            details = {k: v for k, v in t.items() if k not in ("plane", "T_world_probe")}
            rows.append(
                (rid, str(t["plane"]), json_text(rigid_matrix(t["T_world_probe"])), "proposed", json_text(details), now)
            )
        with self._publishing(staged_dir, dest) as db:
            db.execute(
                "INSERT INTO registrations (id, session_id, capture_id, job_id, created_at, path, summary) "
                "VALUES (?,?,?,?,?,?,?)",
                (rid, session_id, capture_id, job_id, now, rel, json_text(dict(summary))),
            )
            db.executemany(
                "INSERT INTO targets (registration_id, plane, T_world_probe, state, details, updated_at) "
                "VALUES (?,?,?,?,?,?)",
                rows,
            )
            insert_audit(
                db,
                session_id,
                "system",
                "registration_stored",
                registration_id=rid,
                details={
                    "capture_id": capture_id,
                    "job_id": job_id,
                    "targets": len(rows),
                    "requested_by": requester.role if requester else None,
                    "requested_by_name": requester.name if requester else None,
                    "client": requester.client if requester else client,
                },
                now=now,
            )
            return RegistrationRecord.from_row(db.execute("SELECT * FROM registrations WHERE id=?", (rid,)).fetchone())

    def get_registration(self, registration_id: str) -> RegistrationRecord | None:
        rows = self._query("SELECT * FROM registrations WHERE id=?", (registration_id,))
        return RegistrationRecord.from_row(rows[0]) if rows else None

    def list_registrations(self, session_id: str) -> list[RegistrationRecord]:
        return [
            RegistrationRecord.from_row(r)
            for r in self._query("SELECT * FROM registrations WHERE session_id=? ORDER BY created_at", (session_id,))
        ]

    def list_targets(self, registration_id: str) -> list[TargetRecord]:
        return [
            TargetRecord.from_row(r)
            for r in self._query("SELECT * FROM targets WHERE registration_id=? ORDER BY rowid", (registration_id,))
        ]

    def get_target(self, registration_id: str, plane: str) -> TargetRecord | None:
        rows = self._query("SELECT * FROM targets WHERE registration_id=? AND plane=?", (registration_id, plane))
        return TargetRecord.from_row(rows[0]) if rows else None

    # ------------------------------------------------------------------ approvals (backend.approval_store)

    def approve_target(
        self,
        registration_id: str,
        plane: str,
        actor: str | Actor,
        T_world_probe: Any | None = None,
        client: str | None = None,
        *,
        override_reason: str | None = None,
        quality_reasons: Sequence[str] = (),
    ) -> ApproveOutcome:
        """Approve a plane's target, idempotently, and audit it (:func:`backend.approval_store.approve`).

        Args:
            actor: Who decides: the person (:class:`Actor`) or a bare role.
            client: The deciding program (``X-PIPG-Client``) where ``actor`` does not say, recorded in
                the audit entry.
            T_world_probe, override_reason, quality_reasons: As for :func:`~backend.approval_store.approve`.

        Raises:
            KeyError: no such registration or plane.
        """
        with self._tx() as db:
            return approval_store.approve(
                db,
                registration_id,
                plane,
                Actor.of(actor, client),
                T_world_probe,
                override_reason=override_reason,
                quality_reasons=quality_reasons,
            )

    def reject_target(
        self, registration_id: str, plane: str, actor: str | Actor, reason: str | None = None, client: str | None = None
    ) -> RejectOutcome:
        """Reject a plane's target, withdrawing its active approval if there is one; idempotent and audited.

        ``actor`` and ``client`` are as for :meth:`approve_target`.

        Raises:
            KeyError: no such registration or plane.
        """
        with self._tx() as db:
            return approval_store.reject(db, registration_id, plane, Actor.of(actor, client), reason)

    def mark_approval_acked(self, approval_id: str, at: float | None = None) -> bool:
        """Record the headset's acknowledgement of an approval (first ack wins); audited."""
        with self._tx() as db:
            return approval_store.mark_acked(db, approval_id, "approval", at)

    def mark_withdrawal_acked(self, approval_id: str, at: float | None = None) -> bool:
        """Record the headset's acknowledgement of an approval's withdrawal (first ack wins); audited."""
        with self._tx() as db:
            return approval_store.mark_acked(db, approval_id, "withdrawal", at)

    def pending_withdrawals(self, session_id: str) -> list[ApprovalRecord]:
        """Ended approvals whose withdrawal the headset has not acknowledged, oldest first."""
        with self._reading() as db:
            return approval_store.pending_withdrawals(db, session_id)

    def get_approval(self, approval_id: str) -> ApprovalRecord | None:
        with self._reading() as db:
            return approval_store.get(db, approval_id)

    def list_approvals(self, session_id: str, *, active_only: bool = False) -> list[ApprovalRecord]:
        with self._reading() as db:
            return approval_store.of_session(db, session_id, active_only=active_only)

    # ------------------------------------------------------------------ audit

    def audit(
        self,
        session_id: str,
        actor: str | Actor,
        action: str,
        *,
        plane: str | None = None,
        registration_id: str | None = None,
        details: Mapping[str, Any] | None = None,
    ) -> None:
        """Append an audit entry on its own (decisions made here audit themselves)."""
        with self._tx() as db:
            insert_audit(db, session_id, actor, action, plane=plane, registration_id=registration_id, details=details)

    def list_audit(self, session_id: str) -> list[AuditRecord]:
        return [
            AuditRecord.from_row(r)
            for r in self._query("SELECT * FROM audit WHERE session_id=? ORDER BY id", (session_id,))
        ]

    # ------------------------------------------------------------------ retention

    def get_deleted_session(self, session_id: str) -> DeletedSessionRecord | None:
        """A deleted session's tombstone (its audit: :meth:`list_audit`), or None."""
        rows = self._query("SELECT * FROM deleted_sessions WHERE id=?", (session_id,))
        return DeletedSessionRecord.from_row(rows[0]) if rows else None

    def list_deleted_sessions(self) -> list[DeletedSessionRecord]:
        """Every tombstone, in the order the sessions were deleted."""
        return [
            DeletedSessionRecord.from_row(r) for r in self._query("SELECT * FROM deleted_sessions ORDER BY deleted_at")
        ]


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)
