import argparse
import hashlib
import re

import httpx
import pytest

from backend.auth import new_token, token_digest
from backend.commands import headset_sim
from tests.backend.support import LiveServer, bearer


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
    for header, detail in [("Basic dXNlcjpwYXNz", "expected 'Authorization: Bearer <token>', not the 'Basic' scheme"),
                           (s["expert_token"], "expected 'Authorization: Bearer <token>'"),
                           ("Bearer", "the bearer token is empty")]:  # fmt: skip
        for path in ("", "/audit"):
            r = httpx.get(url + path, headers={"Authorization": header})
            assert r.status_code == 401 and detail in r.json()["detail"], (header, path, r.text)
    job = server.ctx.jobs.submit(s["id"], "noop", lambda progress: None)
    r = httpx.get(f"{server.url}/api/jobs/{job.id}", headers={"Authorization": "Basic dXNlcjpwYXNz"})
    assert r.status_code == 401 and "not the 'Basic' scheme" in r.json()["detail"]

    r = httpx.post(f"{url}/captures", content=b"x", headers={**bearer(s["expert_token"]), "content-type": "application/zip"})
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
    assert httpx.get(f"{url}/{s['id']}", headers=bearer("op-secret")).status_code == 401, "the operator token is no session token"
