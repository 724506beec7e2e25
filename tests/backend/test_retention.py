"""A deleted session's record (backend/retention.py): its data goes, its tombstone and audit log stay,
exported as JSON or CSV by the operator's endpoints and by ``pipg audit``, on a real server."""

from __future__ import annotations

import csv
import io
import json

import httpx
import pytest

from backend.cli import main
from tests.backend.support import (
    LiveServer,
    StoredResult,
    bearer,
    registered_session,
    write_result,
)

OPERATOR = "op-secret"


@pytest.fixture
def operator_server(settings, tmp_path):
    srv = LiveServer(
        settings.with_(operator_token=OPERATOR), register=StoredResult(write_result(tmp_path / "result"))
    ).start()
    yield srv
    srv.stop()


def _deleted_session(srv: LiveServer, tmp_path, rng) -> tuple[dict, str]:
    """A session decided on by a named expert, then deleted by her; returns it and her token."""
    url = srv.url
    s = registered_session(url, tmp_path, rng, headers=bearer(OPERATOR))
    ada = httpx.post(f"{url}/api/sessions/{s['id']}/tokens", json={"name": "Dr. Ada"}, headers=bearer(OPERATOR)).json()
    headers = {**bearer(ada["token"]), "X-PIPG-Client": "expert-page"}
    assert httpx.post(f"{url}/api/sessions/{s['id']}/targets/plax/approve", headers=headers).status_code == 200
    assert (
        httpx.post(
            f"{url}/api/sessions/{s['id']}/targets/psax/reject", json={"reason": "rib shadow"}, headers=headers
        ).status_code
        == 200
    )
    assert httpx.delete(f"{url}/api/sessions/{s['id']}", headers=headers).status_code == 204
    return s, ada["token"]


def test_a_deleted_sessions_record_is_exported_and_its_data_is_gone(operator_server, tmp_path, rng):
    url = operator_server.url
    s, ada = _deleted_session(operator_server, tmp_path, rng)
    sid = s["id"]
    for token in (s["expert_token"], s["headset_token"], ada):
        assert httpx.get(f"{url}/api/sessions/{sid}", headers=bearer(token)).status_code == 401
    storage = operator_server.ctx.storage
    assert (
        storage.get_session(sid) is None and storage.list_captures(sid) == [] and storage.list_registrations(sid) == []
    )
    assert storage.list_approvals(sid) == [] and storage.list_named_tokens(sid) == []
    assert not (tmp_path / "data" / "sessions" / sid).exists()

    listing = httpx.get(f"{url}/api/deleted-sessions", headers=bearer(OPERATOR)).json()["sessions"]
    assert [d["id"] for d in listing] == [sid]
    assert listing[0]["deleted_by"] == {"role": "expert", "name": "Dr. Ada", "client": "expert-page"}

    r = httpx.get(f"{url}/api/deleted-sessions/{sid}", headers=bearer(OPERATOR))
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    record = r.json()
    assert (record["format"], record["version"], record["session"]) == ("pipg-session-record", 1, listing[0])
    entries = record["entries"]
    assert [e["action"] for e in entries] == [
        "session_created",
        "capture_uploaded",
        "registration_stored",
        "token_issued",
        "approve",
        "reject",
        "session_deleted",
    ]
    approve = entries[4]
    assert (approve["actor"], approve["actor_name"], approve["client"], approve["plane"]) == (
        "expert",
        "Dr. Ada",
        "expert-page",
        "plax",
    )
    assert len(approve["details"]["T_world_probe"]) == 4, "the approved pose stays on record"
    assert entries[5]["details"]["reason"] == "rib shadow"
    assert entries[-1]["details"]["created_at"] == record["session"]["created_at"]

    r = httpx.get(f"{url}/api/deleted-sessions/{sid}", params={"format": "csv"}, headers=bearer(OPERATOR))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [int(row["id"]) for row in rows] == [e["id"] for e in entries]
    for row, e in zip(rows, entries):
        assert row["session_id"] == sid and float(row["time"]) == e["time"]
        assert (row["actor"], row["actor_name"], row["action"]) == (e["actor"], e["actor_name"], e["action"])
        assert json.loads(row["details"]) == e["details"]
    assert rows[4]["client"] == "expert-page" and rows[0]["time_utc"].endswith("+00:00")


def test_only_the_operator_reads_the_records(operator_server, tmp_path, rng):
    url = operator_server.url
    s, _ = _deleted_session(operator_server, tmp_path, rng)
    live = httpx.post(f"{url}/api/sessions", headers=bearer(OPERATOR)).json()
    path = f"{url}/api/deleted-sessions/{s['id']}"
    assert httpx.get(path).status_code == 401
    for token in (live["expert_token"], "wrong"):
        r = httpx.get(path, headers=bearer(token))
        assert r.status_code == 403 and r.json()["detail"] == "this endpoint needs the operator token"
    assert httpx.get(f"{url}/api/deleted-sessions", headers=bearer(live["expert_token"])).status_code == 403
    r = httpx.get(f"{url}/api/deleted-sessions/{live['id']}", headers=bearer(OPERATOR))
    assert r.status_code == 404 and "is not deleted" in r.json()["detail"]
    assert httpx.get(f"{url}/api/deleted-sessions/nope", headers=bearer(OPERATOR)).status_code == 404
    assert httpx.get(path, params={"format": "xml"}, headers=bearer(OPERATOR)).status_code == 422


def test_a_server_without_an_operator_token_serves_no_records(server):
    s = httpx.post(f"{server.url}/api/sessions").json()
    assert httpx.delete(f"{server.url}/api/sessions/{s['id']}", headers=bearer(s["expert_token"])).status_code == 204
    r = httpx.get(f"{server.url}/api/deleted-sessions/{s['id']}", headers=bearer(s["expert_token"]))
    assert r.status_code == 403 and "pipg audit" in r.json()["detail"]
    assert server.ctx.storage.get_deleted_session(s["id"]) is not None, "the record is kept all the same"


def test_pipg_audit_exports_the_record_where_the_data_lives(operator_server, tmp_path, rng, capsys):
    s, _ = _deleted_session(operator_server, tmp_path, rng)
    data = str(tmp_path / "data")
    api = httpx.get(f"{operator_server.url}/api/deleted-sessions/{s['id']}", headers=bearer(OPERATOR)).json()
    assert main(["audit", "--data-dir", data, s["id"]]) == 0, "while the server runs"
    assert json.loads(capsys.readouterr().out) == api
    operator_server.stop()
    assert main(["audit", "--data-dir", data, s["id"], "--format", "csv", "--out", str(tmp_path / "r.csv")]) == 0
    rows = list(csv.DictReader(io.StringIO((tmp_path / "r.csv").read_text())))
    assert [r["action"] for r in rows] == [e["action"] for e in api["entries"]]
    assert main(["audit", "--data-dir", data, "--format", "csv"]) == 0
    (listed,) = csv.DictReader(io.StringIO(capsys.readouterr().out))
    assert (listed["id"], listed["deleted_by_name"]) == (s["id"], "Dr. Ada")
    assert main(["audit", "--data-dir", data, "0123"]) == 2
    assert "no deleted session 0123" in capsys.readouterr().err
    assert main(["audit", "--data-dir", str(tmp_path / "none")]) == 2
    assert "no PIPG database" in capsys.readouterr().err and not (tmp_path / "none").exists()
