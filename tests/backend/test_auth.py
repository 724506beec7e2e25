import argparse
import hashlib
import re

import httpx
import pytest

from backend.auth import new_token, token_digest
from backend.commands import headset_sim
from tests.backend.support import (
    LiveServer,
    StoredResult,
    bearer,
    registered_session,
    write_result,
)


def test_tokens_are_random_and_hashed_with_sha256():
    a, b = new_token(), new_token()
    assert a != b and len(a) >= 43
    assert token_digest(a) == hashlib.sha256(a.encode()).hexdigest()


def test_tokens_never_look_like_command_line_options():
    # token_urlsafe alone starts with "-" once in 64 tokens: 2000 draws would all but surely show one.
    tokens = [new_token() for _ in range(2000)]
    assert not [t for t in tokens if t.startswith("-")]
    assert all(re.fullmatch(r"pipg_[A-Za-z0-9_-]{43}", t) for t in tokens)
    p = argparse.ArgumentParser()
    headset_sim.register(p.add_subparsers())
    for token in ["-" + tokens[0][1:], *tokens[:50]]:
        if token.startswith("-"):  # what a bare token_urlsafe could give: argparse takes it for an option
            with pytest.raises(SystemExit):
                p.parse_args(["headset-sim", "--session", "s1", "--token", token])
            assert p.parse_args(["headset-sim", "--session", "s1", f"--token={token}"]).token == token
        else:
            assert p.parse_args(["headset-sim", "--session", "s1", "--token", token]).token == token


def _two_sessions(url):
    return [httpx.post(f"{url}/api/sessions").json() for _ in range(2)]


def test_health_needs_no_token_and_everything_else_does(server):
    assert httpx.get(f"{server.url}/api/health").json()["status"] == "ok"
    s, _ = _two_sessions(server.url)
    sid = s["id"]
    for method, path in [
        ("GET", f"/api/sessions/{sid}"),
        ("DELETE", f"/api/sessions/{sid}"),
        ("POST", f"/api/sessions/{sid}/captures"),
        ("POST", f"/api/sessions/{sid}/registrations"),
        ("POST", f"/api/sessions/{sid}/webrtc/headset"),
        ("POST", f"/api/sessions/{sid}/webrtc/expert"),
        ("GET", f"/api/sessions/{sid}/targets"),
        ("POST", f"/api/sessions/{sid}/targets/plax/approve"),
        ("POST", f"/api/sessions/{sid}/targets/plax/reject"),
        ("GET", f"/api/sessions/{sid}/audit"),
        ("GET", f"/api/sessions/{sid}/captures/0123"),
        ("GET", f"/api/sessions/{sid}/registrations/0123/files/result.json"),
        ("GET", "/api/jobs/0123"),
        ("GET", "/api/jobs/0123/events"),
        ("POST", "/api/jobs/0123/cancel"),
    ]:
        r = httpx.request(method, server.url + path)
        assert r.status_code == 401, (method, path, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
        assert "missing bearer token" in r.json()["detail"]
        r = httpx.request(method, server.url + path, headers=bearer(new_token()))
        assert r.status_code == 401 and r.json()["detail"] == "unknown bearer token", (method, path)


def test_roles_and_sessions_are_enforced(server):
    s, other = _two_sessions(server.url)
    url = f"{server.url}/api/sessions/{s['id']}"
    assert httpx.get(url, headers=bearer(s["headset_token"])).json()["role"] == "headset"
    assert httpx.get(url, headers=bearer(s["expert_token"])).json()["role"] == "expert"

    r = httpx.get(url, headers=bearer(other["expert_token"]))
    assert r.status_code == 403 and "another session" in r.json()["detail"]
    for token in (s["headset_token"], other["expert_token"]):  # a valid token may learn that a session does not exist
        r = httpx.get(f"{server.url}/api/sessions/no-such-id/targets", headers=bearer(token))
        assert r.status_code == 404 and r.json()["detail"] == "no such session no-such-id", r.text
    r = httpx.get(f"{server.url}/api/sessions/no-such-id", headers=bearer(new_token()))
    assert r.status_code == 401, "an unknown token learns nothing"
    for header, detail in [
        ("Basic dXNlcjpwYXNz", "expected 'Authorization: Bearer <token>', not the 'Basic' scheme"),
        (s["expert_token"], "expected 'Authorization: Bearer <token>'"),
        ("Bearer", "the bearer token is empty"),
    ]:
        for path in ("", "/audit"):
            r = httpx.get(url + path, headers={"Authorization": header})
            assert r.status_code == 401 and detail in r.json()["detail"], (header, path, r.text)
    job = server.ctx.jobs.submit(s["id"], "noop", lambda progress: None)
    r = httpx.get(f"{server.url}/api/jobs/{job.id}", headers={"Authorization": "Basic dXNlcjpwYXNz"})
    assert r.status_code == 401 and "not the 'Basic' scheme" in r.json()["detail"]

    r = httpx.post(
        f"{url}/captures", content=b"x", headers={**bearer(s["expert_token"]), "content-type": "application/zip"}
    )
    assert r.status_code == 403 and "needs the headset token" in r.json()["detail"]
    r = httpx.post(f"{url}/webrtc/expert", json={"sdp": "", "type": "offer"}, headers=bearer(s["headset_token"]))
    assert r.status_code == 403 and "needs the expert token" in r.json()["detail"]
    r = httpx.delete(url, headers=bearer(s["headset_token"]))
    assert r.status_code == 403
    for path in ("/targets/plax/approve", "/targets/plax/reject"):
        r = httpx.post(url + path, headers=bearer(s["headset_token"]))
        assert r.status_code == 403 and "needs the expert token" in r.json()["detail"], path
    assert httpx.get(f"{url}/audit", headers=bearer(s["headset_token"])).status_code == 403
    assert httpx.get(f"{url}/targets", headers=bearer(s["headset_token"])).status_code == 200
    assert httpx.get(url, headers=bearer(s["expert_token"])).status_code == 200, "nothing was deleted"


def test_job_tokens(server):
    s, other = _two_sessions(server.url)
    job = server.ctx.jobs.submit(s["id"], "noop", lambda progress: None)
    url = f"{server.url}/api/jobs/{job.id}"
    assert httpx.get(url, headers=bearer(s["headset_token"])).status_code == 200
    assert httpx.get(url, headers=bearer(s["expert_token"])).status_code == 200
    assert httpx.get(url, headers=bearer(other["headset_token"])).status_code == 403
    assert httpx.get(f"{server.url}/api/jobs/nope", headers=bearer(s["expert_token"])).status_code == 404
    assert httpx.get(f"{server.url}/api/jobs/nope", headers=bearer(new_token())).status_code == 401


def test_deleted_session_tokens_stop_working(server):
    s, _ = _two_sessions(server.url)
    url = f"{server.url}/api/sessions/{s['id']}"
    assert httpx.delete(url, headers=bearer(s["expert_token"])).status_code == 204
    assert httpx.get(url, headers=bearer(s["expert_token"])).status_code == 401


@pytest.fixture
def operator_server(settings):
    srv = LiveServer(settings.with_(operator_token="op-secret")).start()
    yield srv
    srv.stop()


def test_operator_token_gates_session_creation(operator_server):
    url = f"{operator_server.url}/api/sessions"
    assert httpx.post(url).status_code == 401
    assert httpx.post(url, headers=bearer("wrong")).status_code == 403
    r = httpx.post(url, headers=bearer("op-secret"), json={"label": "bay 2"})
    assert r.status_code == 201
    s = r.json()
    info = httpx.get(f"{url}/{s['id']}", headers=bearer(s["expert_token"])).json()
    assert info["label"] == "bay 2"
    assert httpx.get(f"{url}/{s['id']}", headers=bearer("op-secret")).status_code == 401, (
        "the operator token is no session token"
    )


# --------------------------------------------------------------------------- named tokens (issue 13, item 11)


@pytest.fixture
def stored_server(settings, tmp_path):
    """A server whose registrations copy a passing result directory (targets plax, psax, a4c)."""
    srv = LiveServer(settings, register=StoredResult(write_result(tmp_path / "result"))).start()
    yield srv
    srv.stop()


def _issue(url: str, sid: str, credential: str, name: str, role: str = "expert") -> httpx.Response:
    return httpx.post(f"{url}/api/sessions/{sid}/tokens", json={"name": name, "role": role}, headers=bearer(credential))


def _decide(url: str, sid: str, token: str, plane: str, verb: str, client: str) -> httpx.Response:
    return httpx.post(
        f"{url}/api/sessions/{sid}/targets/{plane}/{verb}", headers={**bearer(token), "X-PIPG-Client": client}
    )


def test_a_named_tokens_decisions_are_audited_with_its_name(stored_server, tmp_path, rng):
    url = stored_server.url
    s = registered_session(url, tmp_path, rng)
    r = _issue(url, s["id"], s["expert_token"], "Dr. Ada Lovelace")
    assert r.status_code == 201, r.text
    ada = r.json()
    assert (ada["name"], ada["role"], ada["session_id"]) == ("Dr. Ada Lovelace", "expert", s["id"])
    assert ada["token"].startswith("pipg_") and ada["token"] not in (s["expert_token"], s["headset_token"])
    # The client header is what a script may set at will (once "operator"): it stays a client, never a person.
    assert _decide(url, s["id"], ada["token"], "plax", "approve", "operator").status_code == 200
    assert _decide(url, s["id"], ada["token"], "psax", "reject", "expert-page").status_code == 200
    assert _decide(url, s["id"], s["expert_token"], "a4c", "approve", "viser-console").status_code == 200
    audit = httpx.get(f"{url}/api/sessions/{s['id']}/audit", headers=bearer(ada["token"])).json()["entries"]
    who = {(e["action"], e["plane"]): (e["actor"], e["actor_name"], e["client"]) for e in audit}
    assert who["approve", "plax"] == ("expert", "Dr. Ada Lovelace", "operator")
    assert who["reject", "psax"] == ("expert", "Dr. Ada Lovelace", "expert-page")
    assert who["approve", "a4c"] == ("expert", "expert", "viser-console"), "the session's own token goes by its role"
    issued = next(e for e in audit if e["action"] == "token_issued")
    assert (issued["actor"], issued["actor_name"]) == ("expert", "expert")
    assert issued["details"] == {"token_id": ada["id"], "name": "Dr. Ada Lovelace", "role": "expert"}
    assert ada["token"] not in str(audit), "the token itself is never on record"
    raw = b"".join(p.read_bytes() for p in (tmp_path / "data").glob("pipg.sqlite3*"))
    assert ada["token"].encode() not in raw and token_digest(ada["token"]).encode() in raw


def test_a_token_cannot_name_itself_otherwise(server):
    url = server.url
    s, other = _two_sessions(url)
    ada = _issue(url, s["id"], s["expert_token"], "Dr. Ada").json()["token"]
    for name in ("Dr. Bob", "Dr. Ada"):  # neither another person's token nor a second one of its own
        r = _issue(url, s["id"], ada, name)
        assert r.status_code == 403 and "a named token cannot issue tokens" in r.json()["detail"], r.text
    for credential, status in [(s["headset_token"], 403), (other["expert_token"], 403), (new_token(), 401)]:
        assert _issue(url, s["id"], credential, "Dr. Eve").status_code == status
    r = httpx.post(
        f"{url}/api/sessions/{s['id']}/tokens",
        content=b'{"name": "Dr. Eve", ',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 401, "the credential is checked before the body is read"
    for name in ("operator", "Expert", " system ", "", "   ", "Dr.\nEve", "x" * 101):
        r = _issue(url, s["id"], s["expert_token"], name)
        assert r.status_code == 422, (name, r.text)
    assert _issue(url, s["id"], s["expert_token"], "Dr. Eve", role="operator").status_code == 422
    r = httpx.post(
        f"{url}/api/sessions/{s['id']}/tokens",
        json={"name": "Dr. Eve", "actor_name": "Dr. Ada"},
        headers=bearer(s["expert_token"]),
    )
    assert r.status_code == 422, "no field but name and role"
    nurse = _issue(url, s["id"], s["expert_token"], "nurse Kim", role="headset").json()["token"]
    assert httpx.get(f"{url}/api/sessions/{s['id']}", headers=bearer(nurse)).json()["role"] == "headset"
    assert _decide(url, s["id"], nurse, "plax", "approve", "x").status_code == 403, "a headset token, named or not"
    assert httpx.get(f"{url}/api/sessions/{other['id']}", headers=bearer(ada)).status_code == 403
    issued = [
        e
        for e in httpx.get(f"{url}/api/sessions/{s['id']}/audit", headers=bearer(s["expert_token"])).json()["entries"]
        if e["action"] == "token_issued"
    ]
    assert [e["details"]["name"] for e in issued] == ["Dr. Ada", "nurse Kim"], "refused issues leave nothing"
    assert httpx.delete(f"{url}/api/sessions/{s['id']}", headers=bearer(ada)).status_code == 204
    assert httpx.get(f"{url}/api/sessions/{s['id']}", headers=bearer(nurse)).status_code == 401, "gone with the session"


def test_with_an_operator_token_only_the_operator_issues_named_tokens(operator_server):
    url = operator_server.url
    s = httpx.post(f"{url}/api/sessions", headers=bearer("op-secret")).json()
    r = _issue(url, s["id"], s["expert_token"], "Dr. Ada")
    assert r.status_code == 403 and "only with the operator token" in r.json()["detail"]
    assert _issue(url, "no-such-session", "op-secret", "Dr. Ada").status_code == 404
    r = _issue(url, s["id"], "op-secret", "Dr. Ada")
    assert r.status_code == 201, r.text
    audit = httpx.get(f"{url}/api/sessions/{s['id']}/audit", headers=bearer(r.json()["token"])).json()["entries"]
    assert [(e["action"], e["actor"], e["actor_name"]) for e in audit] == [
        ("session_created", "operator", "operator"),
        ("token_issued", "operator", "operator"),
    ]
