import json
import re
import sqlite3
import threading

import numpy as np
import pytest

from backend.auth import new_token, token_digest
from backend.storage import (
    INTERRUPTED_MESSAGE,
    SCHEMA_VERSION,
    Actor,
    Storage,
    StorageError,
)
from pipeline.geometry import NotRigidError, make_transform
from pipeline.spec import DECIDERS, JOB_STATES, SESSION_ROLES, TARGET_STATES

POSE = make_transform(np.eye(3), [0.1, 0.2, 0.9])


def _session(s: Storage):
    return s.create_session(token_digest("h"), token_digest("e"), label="bed 3")


def _staged_zip(s: Storage, content: bytes = b"zip") -> "Path":  # noqa: F821
    p = s.staging_path(".zip")
    p.write_bytes(content)
    return p


def _capture(s: Storage, sid: str):
    return s.store_capture(
        sid, _staged_zip(s), sha256="0" * 64, n_views=2, n_points=10, n_priors=0, posture_hint=None, simulation=True
    )


def _registration(s: Storage, sid: str, planes=("plax", "a4c")):
    cap = _capture(s, sid)
    staged = s.staging_path()
    staged.mkdir()
    (staged / "result.json").write_text("{}")
    targets = [{"plane": p, "T_world_probe": POSE.tolist(), "landmark": "x", "on_surface": True} for p in planes]
    return s.store_registration(sid, cap.id, None, staged, {"posture": "supine"}, targets)


def _on_disk(data_dir, sql: str):
    """The first value ``sql`` reads from the database file over a connection of its own, not the store's."""
    db = sqlite3.connect(data_dir / "pipg.sqlite3")
    try:
        return db.execute(sql).fetchone()[0]
    finally:
        db.close()


def test_database_is_wal_with_foreign_keys(tmp_path):
    """WAL belongs to the file, so any connection sees it; foreign keys belong to the store's connection, so
    they are checked by what they do: a deleted session takes every row that references it along."""
    s = Storage(tmp_path)
    assert _on_disk(tmp_path, "PRAGMA journal_mode") == "wal"
    sid = _session(s).id
    reg = _registration(s, sid)
    approval = s.approve_target(reg.id, "plax", "expert").approval
    assert s.delete_session(sid, "expert") is True
    assert (
        s.get_capture(reg.capture_id) is None and s.list_targets(reg.id) == [] and s.get_approval(approval.id) is None
    )
    with pytest.raises(sqlite3.IntegrityError):
        s.create_job("no-such-session", "x")
    s.close()
    with pytest.raises(StorageError, match="closed"):
        s.get_session("x")


def test_tokens_are_stored_only_as_digests(tmp_path):
    s = Storage(tmp_path)
    headset, expert = new_token(), new_token()
    rec = s.create_session(token_digest(headset), token_digest(expert))
    assert s.find_token(token_digest(headset)) == (rec.id, "headset")
    assert s.find_token(token_digest(expert)) == (rec.id, "expert")
    assert s.find_token(token_digest(new_token())) is None
    s.close()
    raw = b"".join(p.read_bytes() for p in tmp_path.glob("pipg.sqlite3*"))
    assert token_digest(headset).encode() in raw
    assert headset.encode() not in raw and expert.encode() not in raw


def test_capture_is_published_with_its_row(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    cap = _capture(s, sid)
    assert s.abspath(cap.path).read_bytes() == b"zip"
    assert s.abspath(cap.path).parent == s.session_dir(sid) / "captures"
    assert list(s.tmp_dir.iterdir()) == []
    assert [c.id for c in s.list_captures(sid)] == [cap.id]


def test_capture_row_failure_leaves_no_file(tmp_path):
    s = Storage(tmp_path)
    staged = _staged_zip(s)
    with pytest.raises(sqlite3.IntegrityError):  # no such session: the insert fails
        s.store_capture(
            "missing", staged, sha256="0", n_views=1, n_points=1, n_priors=0, posture_hint=None, simulation=False
        )
    assert not (tmp_path / "sessions" / "missing").exists()
    assert staged.exists(), "the staged file stays where it was, for the caller to delete"


def test_staging_outside_tmp_is_refused(tmp_path):
    s = Storage(tmp_path / "d")
    sid = _session(s).id
    outside = tmp_path / "x.zip"
    outside.write_bytes(b"x")
    with pytest.raises(StorageError, match="staging"):
        s.store_capture(
            sid, outside, sha256="0", n_views=1, n_points=1, n_priors=0, posture_hint=None, simulation=False
        )
    assert s.list_captures(sid) == []


def test_sweep_removes_orphans_and_staging(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    cap = _capture(s, sid)
    orphan = s.session_dir(sid) / "captures" / "orphan.zip"
    orphan.write_bytes(b"x")
    (s.session_dir("ghost") / "captures").mkdir(parents=True)
    s.staging_path(".zip").write_bytes(b"half")
    s.close()
    s2 = Storage.open(tmp_path)
    assert not orphan.exists() and not s2.session_dir("ghost").exists()
    assert list(s2.tmp_dir.iterdir()) == []
    assert s2.abspath(cap.path).exists(), "a file with a row is kept"


def test_interrupted_jobs_fail_on_open(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    queued, running, done = (s.create_job(sid, "k") for _ in range(3))
    s.update_job(running.id, state="running", stage="fit", fraction=0.4)
    s.update_job(done.id, state="done", fraction=1.0, result={"x": 1})
    s.close()
    s2 = Storage.open(tmp_path)
    for j in (queued, running):
        rec = s2.get_job(j.id)
        assert rec.state == "failed" and rec.error == INTERRUPTED_MESSAGE and rec.finished_at is not None
    assert s2.get_job(running.id).stage == "fit", "progress so far is kept"
    assert s2.get_job(done.id).state == "done" and s2.get_job(done.id).result == {"x": 1}


def test_update_job_validates_and_reports_missing(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    j = s.create_job(sid, "k", {"capture_id": "c"})
    assert s.get_job(j.id).params == {"capture_id": "c"}
    with pytest.raises(ValueError, match="unknown job state"):
        s.update_job(j.id, state="exploded")
    with pytest.raises(ValueError, match="unknown job fields"):
        s.update_job(j.id, owner="me")
    assert s.update_job("nope", stage="x") is False


def test_registration_and_targets(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    reg = _registration(s, sid)
    assert (s.abspath(reg.path) / "result.json").exists()
    targets = s.list_targets(reg.id)
    assert [t.plane for t in targets] == ["plax", "a4c"]
    assert all(t.state == "proposed" for t in targets)
    assert np.allclose(targets[0].T_world_probe, POSE)
    assert targets[0].details == {"landmark": "x", "on_surface": True}
    assert s.list_registrations(sid)[0].summary == {"posture": "supine"}


def test_a_pose_that_is_not_rigid_is_refused_and_nothing_is_stored(tmp_path):
    """The store is the last line: a mirrored target or a scaled approval never reaches the database."""
    s = Storage(tmp_path)
    sid = _session(s).id
    reg = _registration(s, sid)
    cap = _capture(s, sid)
    staged = s.staging_path()
    staged.mkdir()
    mirrored = POSE @ np.diag([-1.0, 1, 1, 1])
    with pytest.raises(NotRigidError, match="T_world_probe: not a rigid transform"):
        s.store_registration(sid, cap.id, None, staged, {}, [{"plane": "plax", "T_world_probe": mirrored.tolist()}])
    assert [r.id for r in s.list_registrations(sid)] == [reg.id] and staged.is_dir()  # not published
    with pytest.raises(ValueError, match="not a rigid transform"):  # NotRigidError is a ValueError
        s.approve_target(reg.id, "plax", "expert", T_world_probe=POSE @ np.diag([1.01, 1.01, 1.01, 1]))
    assert s.list_approvals(sid) == [] and s.list_targets(reg.id)[0].state == "proposed"


def test_approvals_are_idempotent_superseded_withdrawn_and_audited(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    reg = _registration(s, sid)
    out = s.approve_target(reg.id, "plax", "expert")
    a1 = out.approval
    assert out.created and out.superseded is None
    assert not a1.adjusted and a1.active and np.allclose(a1.T_world_probe, POSE)
    again = s.approve_target(reg.id, "plax", "expert", POSE)
    assert not again.created and again.approval.id == a1.id, "approving the same pose again changes nothing"

    adjusted_pose = make_transform(np.eye(3), [0.1, 0.25, 0.9])
    out = s.approve_target(reg.id, "plax", "expert", adjusted_pose)
    a2 = out.approval
    assert out.created and a2.adjusted and a2.id != a1.id
    assert out.superseded.id == a1.id and out.superseded.superseded_by == a2.id
    assert s.get_approval(a1.id).superseded_by == a2.id
    assert [a.id for a in s.list_approvals(sid, active_only=True)] == [a2.id]

    assert s.mark_approval_acked(a2.id) is True
    assert s.mark_approval_acked(a2.id) is False, "the first ack wins"
    assert s.get_approval(a2.id).acked_at is not None

    out = s.reject_target(reg.id, "plax", "expert", reason="too medial")
    assert out.changed and out.withdrawn.id == a2.id and out.withdrawn.withdrawn_at is not None
    assert out.target.state == "rejected"
    assert s.reject_target(reg.id, "plax", "expert").changed is False
    assert s.list_approvals(sid, active_only=True) == []

    actions = [(a.action, a.plane, a.actor) for a in s.list_audit(sid)]
    assert actions == [
        ("session_created", None, "operator"),
        ("capture_uploaded", None, "headset"),
        ("registration_stored", None, "system"),
        ("approve", "plax", "expert"),
        ("approve", "plax", "expert"),
        ("approval_acked", "plax", "headset"),
        ("reject", "plax", "expert"),
    ]
    approve2 = s.list_audit(sid)[4]
    assert approve2.registration_id == reg.id
    assert approve2.details["adjusted"] is True and approve2.details["supersedes"] == a1.id
    assert np.allclose(approve2.details["T_world_probe"], adjusted_pose)
    with pytest.raises(KeyError, match="psax"):
        s.approve_target(reg.id, "psax", "expert")


def test_deleting_a_session_keeps_its_audit(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    reg = _registration(s, sid)
    s.approve_target(reg.id, "a4c", "expert")
    assert s.delete_session(sid, "expert") is True
    assert s.get_session(sid) is None and s.list_captures(sid) == [] and s.get_registration(reg.id) is None
    assert s.list_approvals(sid) == []
    assert not s.session_dir(sid).exists()
    assert [a.action for a in s.list_audit(sid)][-1] == "session_deleted"
    tomb = s.get_deleted_session(sid)
    assert (tomb.label, tomb.deleted_by) == ("bed 3", Actor("expert", "expert")) and tomb.deleted_at >= tomb.created_at
    assert s.delete_session(sid, "expert") is False
    assert [d.id for d in s.list_deleted_sessions()] == [sid]


def test_everything_survives_reopening(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    reg = _registration(s, sid)
    a = s.approve_target(reg.id, "plax", "expert").approval
    s.close()
    s2 = Storage.open(tmp_path)
    assert s2.get_session(sid).label == "bed 3"
    assert s2.get_registration(reg.id) is not None
    assert s2.get_approval(a.id).active
    assert len(s2.list_audit(sid)) == 4


def test_concurrent_writers_from_threads(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    jobs = [s.create_job(sid, "k") for _ in range(4)]
    errors = []

    def work(job_id):
        try:
            for i in range(50):
                s.update_job(job_id, stage=f"s{i}", fraction=i / 50)
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(j.id,)) for j in jobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert all(s.get_job(j.id).stage == "s49" for j in jobs)


def test_schema_version_mismatch_is_refused(tmp_path):
    s = Storage(tmp_path)
    with s._tx() as db:
        db.execute("UPDATE meta SET value='99' WHERE key='schema_version'")
    s.close()
    with pytest.raises(StorageError, match="schema version 99"):
        Storage(tmp_path)


def test_one_active_approval_per_plane_across_registrations(tmp_path):
    """A newer registration's approval of a plane replaces the older one's: the headset never shows two poses for
    one plane."""
    s = Storage(tmp_path)
    sid = _session(s).id
    old, new = _registration(s, sid), _registration(s, sid)
    a_old = s.approve_target(old.id, "plax", "expert").approval
    out = s.approve_target(new.id, "plax", "expert")
    assert out.created and out.superseded.id == a_old.id, "same pose, but another registration: a new approval"
    assert [a.id for a in s.list_approvals(sid, active_only=True)] == [out.approval.id]
    assert s.get_target(old.id, "plax").state == "proposed", "the older target awaits a decision again"
    assert s.list_audit(sid)[-1].details["supersedes_registration_id"] == old.id
    # rejecting the older registration's plax leaves the newer approval alone
    out_r = s.reject_target(old.id, "plax", "expert", reason="old")
    assert out_r.changed and out_r.withdrawn is None
    assert s.get_approval(out.approval.id).active


def test_withdrawal_acks_and_pending_withdrawals(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    reg = _registration(s, sid)
    a1 = s.approve_target(reg.id, "plax", "expert").approval
    a2 = s.approve_target(reg.id, "plax", "expert", make_transform(np.eye(3), [0.1, 0.21, 0.9])).approval
    s.approve_target(reg.id, "a4c", "expert")
    assert [a.id for a in s.pending_withdrawals(sid)] == [a1.id], "only ended approvals are withdrawn"
    assert s.mark_withdrawal_acked(a1.id) is True and s.mark_withdrawal_acked(a1.id) is False
    assert s.get_approval(a1.id).withdrawal_acked_at is not None and s.pending_withdrawals(sid) == []
    s.reject_target(reg.id, "plax", "expert")
    assert [a.id for a in s.pending_withdrawals(sid)] == [a2.id]
    assert [e.action for e in s.list_audit(sid)][-3:] == ["approve", "withdrawal_acked", "reject"]


def _drop_schema_4_columns(db: sqlite3.Connection) -> None:
    """What schema 4 added to existing tables (its new tables may stay: schema 3 code ignores them)."""
    db.execute("ALTER TABLE audit DROP COLUMN actor_name")
    db.execute("ALTER TABLE audit DROP COLUMN client")


def test_schema_1_is_migrated(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    reg = _registration(s, sid)
    a = s.approve_target(reg.id, "plax", "expert").approval
    with s._tx() as db:  # make it a schema-1 database, as round one wrote it
        db.execute("ALTER TABLE approvals DROP COLUMN withdrawal_acked_at")
        db.execute("ALTER TABLE approvals DROP COLUMN override_reason")
        _drop_schema_4_columns(db)
        db.execute("UPDATE meta SET value='1' WHERE key='schema_version'")
    s.close()
    s2 = Storage.open(tmp_path)
    assert _on_disk(tmp_path, "SELECT value FROM meta WHERE key='schema_version'") == str(SCHEMA_VERSION)
    assert s2.get_approval(a.id).active and s2.get_approval(a.id).withdrawal_acked_at is None
    assert s2.mark_withdrawal_acked(a.id) is True


def test_schema_2_is_migrated_and_its_approvals_are_no_overrides(tmp_path):
    s = Storage(tmp_path)
    sid = _session(s).id
    reg = _registration(s, sid)
    a = s.approve_target(reg.id, "plax", "expert").approval
    with s._tx() as db:  # a schema-2 database, as written before quality overrides existed
        db.execute("ALTER TABLE approvals DROP COLUMN override_reason")
        _drop_schema_4_columns(db)
        db.execute("UPDATE meta SET value='2' WHERE key='schema_version'")
    s.close()
    s2 = Storage.open(tmp_path)
    assert _on_disk(tmp_path, "SELECT value FROM meta WHERE key='schema_version'") == str(SCHEMA_VERSION)
    assert s2.get_approval(a.id).active and not s2.get_approval(a.id).override
    out = s2.approve_target(reg.id, "a4c", "expert", override_reason="checked by palpation", quality_reasons=["r1"])
    assert out.approval.override and out.approval.override_reason == "checked by palpation"
    entry = s2.list_audit(sid)[-1]
    assert entry.details["override"] is True and entry.details["quality_reasons"] == ["r1"]


# --------------------------------------------------------------------------- schema 3 → 4 (issue 13, item 11)

#: The schema-3 DDL exactly as backend/storage.py created it before schema 4 (a frozen copy: the test
#: builds the database an existing deployment has, not one derived from today's code).
SCHEMA_3_DDL = """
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
    state TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed', 'cancelled')),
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
    state TEXT NOT NULL CHECK (state IN ('proposed', 'approved', 'rejected')),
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
    decided_by TEXT NOT NULL CHECK (decided_by IN ('headset', 'expert', 'operator')),
    decided_at REAL NOT NULL,
    acked_at REAL,
    withdrawn_at REAL,
    superseded_by TEXT,
    withdrawal_acked_at REAL,
    override_reason TEXT
);
CREATE INDEX IF NOT EXISTS approvals_target ON approvals(registration_id, plane, decided_at);
-- The audit log outlives its session on purpose (no foreign key): who decided what stays on record.
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    session_id TEXT NOT NULL,
    actor TEXT NOT NULL,
    action TEXT NOT NULL,
    plane TEXT,
    registration_id TEXT,
    details TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS audit_session ON audit(session_id, id);
"""


def _schema_3_database(data_dir, headset: str, expert: str) -> dict:
    """A schema-3 data directory as a deployment has it: a session with a capture, a registration, an
    approval acknowledged by the headset, and their audit entries (some naming their client)."""
    (data_dir / "sessions" / "s1" / "captures").mkdir(parents=True)
    (data_dir / "sessions" / "s1" / "captures" / "c1.zip").write_bytes(b"zip")
    (data_dir / "sessions" / "s1" / "registrations" / "r1").mkdir(parents=True)
    (data_dir / "sessions" / "s1" / "registrations" / "r1" / "result.json").write_text("{}")
    pose = json.dumps(POSE.tolist())
    db = sqlite3.connect(data_dir / "pipg.sqlite3")
    db.executescript(SCHEMA_3_DDL)
    with db:
        db.execute("INSERT INTO meta VALUES ('schema_version', '3')")
        db.execute(
            "INSERT INTO sessions VALUES ('s1', 100.0, 'bed 3', ?, ?)", (token_digest(headset), token_digest(expert))
        )
        db.execute(
            "INSERT INTO captures VALUES ('c1', 's1', 101.0, 'sessions/s1/captures/c1.zip', 3, ?, 2, 10, 0, "
            "'supine', 1)",
            ("0" * 64,),
        )
        db.execute(
            "INSERT INTO registrations VALUES ('r1', 's1', 'c1', NULL, 102.0, 'sessions/s1/registrations/r1', '{}')"
        )
        db.execute("INSERT INTO targets VALUES ('r1', 'plax', ?, 'approved', '{}', 103.0)", (pose,))
        db.execute(
            "INSERT INTO approvals VALUES ('a1', 's1', 'r1', 'plax', ?, 0, 'expert', 103.0, 104.0, NULL, NULL, "
            "NULL, NULL)",
            (pose,),
        )
        entries = [
            (100.0, "operator", "session_created", None, None, {}),
            (101.0, "headset", "capture_uploaded", None, None, {"capture_id": "c1"}),
            (
                102.0,
                "system",
                "registration_stored",
                None,
                "r1",
                {"capture_id": "c1", "job_id": None, "targets": 1, "requested_by": "expert", "client": "viser-console"},
            ),
            (
                103.0,
                "expert",
                "approve",
                "plax",
                "r1",
                {"approval_id": "a1", "adjusted": False, "client": "expert-page"},
            ),
            (104.0, "headset", "approval_acked", "plax", "r1", {"approval_id": "a1"}),
        ]
        db.executemany(
            "INSERT INTO audit (time, session_id, actor, action, plane, registration_id, details) "
            "VALUES (?, 's1', ?, ?, ?, ?, ?)",
            [(t, actor, action, plane, rid, json.dumps(d)) for t, actor, action, plane, rid, d in entries],
        )
    db.close()
    return {"entries": entries}


def test_a_schema_3_database_is_migrated_keeping_its_sessions_and_audit(tmp_path):
    headset, expert = new_token(), new_token()
    old = _schema_3_database(tmp_path, headset, expert)
    s = Storage.open(tmp_path)
    assert _on_disk(tmp_path, "SELECT value FROM meta WHERE key='schema_version'") == "4" == str(SCHEMA_VERSION)
    assert s.get_session("s1").label == "bed 3" and s.get_session("s1").created_at == 100.0
    assert s.find_token(token_digest(headset)) == ("s1", "headset")
    assert s.find_token(token_digest(expert)) == ("s1", "expert")
    assert [c.id for c in s.list_captures("s1")] == ["c1"]
    assert s.abspath(s.get_capture("c1").path).read_bytes() == b"zip"
    assert s.get_registration("r1") is not None and (s.abspath("sessions/s1/registrations/r1") / "result.json").exists()
    a = s.get_approval("a1")
    assert a.active and a.acked_at == 104.0 and a.decided_by == "expert" and not a.override
    audit = s.list_audit("s1")
    assert [(e.time, e.actor, e.action, e.plane, e.registration_id, dict(e.details)) for e in audit] == old["entries"]
    assert [e.actor_name for e in audit] == [e.actor for e in audit], (
        "old entries: the session's own tokens, named by role"
    )
    assert [e.client for e in audit] == [None, None, "viser-console", "expert-page", None]

    # The migrated store does what a new one does, and a reopening migrates nothing twice.
    s.issue_token("s1", token_digest("ada"), "expert", "Dr. Ada", "expert")
    s.approve_target(
        "r1", "plax", Actor("expert", "Dr. Ada", "expert-page"), make_transform(np.eye(3), [0.1, 0.21, 0.9])
    )
    s.close()
    s = Storage.open(tmp_path)
    assert s.find_token(token_digest("ada")) == ("s1", "expert")
    assert s.delete_session("s1", Actor("expert", "Dr. Ada")) is True
    tomb = s.get_deleted_session("s1")
    assert (tomb.label, tomb.created_at, tomb.deleted_by.name) == ("bed 3", 100.0, "Dr. Ada")
    audit = s.list_audit("s1")
    assert [(e.time, e.actor, e.action) for e in audit[:5]] == [
        (t, actor, action) for t, actor, action, *_ in old["entries"]
    ]
    assert [(e.action, e.actor_name) for e in audit[5:]] == [
        ("token_issued", "expert"),
        ("approve", "Dr. Ada"),
        ("session_deleted", "Dr. Ada"),
    ]


def _check_list(db: sqlite3.Connection, table: str, column: str) -> tuple[str, ...]:
    """The values of ``table``'s ``CHECK (column IN (...))``, as SQLite keeps the table's definition."""
    sql = db.execute("SELECT sql FROM sqlite_master WHERE type='table' AND name=?", (table,)).fetchone()[0]
    m = re.search(rf"\b{column} TEXT NOT NULL CHECK \({column} IN \(([^)]*)\)\)", sql)
    assert m is not None, f"{table}.{column} has no CHECK list: {sql}"
    return tuple(v.strip().strip("'") for v in m.group(1).split(","))


@pytest.mark.parametrize("made_by", ["this version", "schema 3, migrated"])
def test_the_databases_state_constraints_are_the_specs(tmp_path, made_by):
    """The CHECKs are built from pipeline.spec's states; a database made before that holds the same ones."""
    if made_by != "this version":
        _schema_3_database(tmp_path, new_token(), new_token())
    Storage.open(tmp_path).close()
    db = sqlite3.connect(tmp_path / "pipg.sqlite3")
    try:
        assert _check_list(db, "jobs", "state") == JOB_STATES
        assert _check_list(db, "targets", "state") == TARGET_STATES
        assert _check_list(db, "approvals", "decided_by") == DECIDERS
        assert _check_list(db, "tokens", "role") == SESSION_ROLES
        db.execute("INSERT INTO sessions VALUES ('s', 0, NULL, 'h', 'e')")
        insert = "INSERT INTO jobs (id, session_id, kind, state, created_at, updated_at) VALUES (?, 's', 'k', ?, 0, 0)"
        for state in JOB_STATES:
            db.execute(insert, (f"job-{state}", state))
        with pytest.raises(sqlite3.IntegrityError, match="CHECK"):
            db.execute(insert, ("job-outside", "not_a_state"))
    finally:
        db.close()
