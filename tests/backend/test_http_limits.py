"""JSON bodies, error bodies and API paths (issue 13, items 4 and 10), against a real server.

Bodies are bounded before they are parsed, tokens are checked before bodies are read,
validation errors never echo their input, and API paths never fall through to the console.
"""

from __future__ import annotations

import httpx
import pytest

from tests.backend.support import LiveServer, bearer

LIMIT = 4096


@pytest.fixture
def small_json_server(settings):
    s = LiveServer(settings.with_(max_json_bytes=LIMIT)).start()
    yield s
    s.stop()


def _chunks(total: int, size: int = 1024):
    """A body without Content-Length (chunked): the limit cannot trust a header."""
    sent = 0
    while sent < total:
        yield b" " * min(size, total - sent)
        sent += size


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_json_body_over_the_limit_gets_413_with_a_message(small_json_server, chunked):
    url = f"{small_json_server.url}/api/sessions"
    body = b'{"label": "' + b"x" * (2 * LIMIT) + b'"}'
    r = httpx.post(url, content=iter([body]) if chunked else body, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.headers["content-type"] == "application/json", r.text
    assert r.json()["detail"] == f"the request body exceeds the limit of {LIMIT} bytes for this endpoint"
    assert httpx.post(url, json={"label": "bed 3"}).status_code == 201, "the next request is served as usual"


def test_the_token_is_checked_before_the_body_is_read(small_json_server):
    sid = httpx.post(f"{small_json_server.url}/api/sessions").json()["id"]
    url = f"{small_json_server.url}/api/sessions/{sid}/registrations"
    json_headers = {"content-type": "application/json", **bearer("pipg_not-a-token")}
    malformed = httpx.post(url, content=b"[" * 3000, headers=json_headers)
    assert malformed.status_code == 401, "not 422 for a body parsed before the token was checked"
    huge = httpx.post(url, content=_chunks(100 * LIMIT), headers=json_headers)
    assert huge.status_code == 401, "not 413: the body is never read"


def test_session_creation_checks_the_operator_token_before_the_body(settings):
    srv = LiveServer(settings.with_(operator_token="op-secret")).start()
    try:
        url = f"{srv.url}/api/sessions"
        assert httpx.post(url, content=b"{" * 3000, headers={"content-type": "application/json"}).status_code == 401
        r = httpx.post(url, json={"label": 5}, headers=bearer("wrong"))
        assert r.status_code == 403, r.text
        assert httpx.post(url, json={"label": "bed 3"}, headers=bearer("op-secret")).status_code == 201
        spec = httpx.get(f"{srv.url}/openapi.json").json()
        assert spec["paths"]["/api/sessions"]["post"]["security"] == [{"HTTPBearer": []}], "marked where it is true"
    finally:
        srv.stop()


def test_validation_errors_name_the_problem_without_echoing_the_input(server):
    sid = httpx.post(f"{server.url}/api/sessions").json()
    big = httpx.post(f"{server.url}/api/sessions", json={"label": "x" * 500_000})
    assert big.status_code == 422 and len(big.content) < 1000, len(big.content)
    assert big.json()["detail"] == [
        {
            "loc": ["body", "label"],
            "msg": "String should have at most 200 characters",
            "type": "string_too_long",
            "ctx": {"max_length": 200},
        }
    ]
    many = httpx.post(
        f"{server.url}/api/sessions/{sid['id']}/registrations",
        headers=bearer(sid["expert_token"]),
        json={f"field_{i}_{'y' * 1000}": i for i in range(500)},
    )
    issues = many.json()["detail"]
    assert many.status_code == 422 and len(many.content) < 20_000, len(many.content)
    assert len(issues) == 21 and issues[-1] == {"loc": [], "msg": "and 480 more problems", "type": "too_many_errors"}
    assert all(len(str(p)) < 300 for issue in issues for p in issue["loc"]), "long field names are trimmed"
    nan = httpx.post(
        f"{server.url}/api/sessions", content=b'{"label": NaN}', headers={"content-type": "application/json"}
    )
    assert nan.status_code == 422 and "input" not in nan.json()["detail"][0]


def test_api_paths_never_fall_through_to_the_console(tmp_path, settings):
    static = tmp_path / "static"
    static.mkdir()
    (static / "index.html").write_text("<h1>console</h1>")
    srv = LiveServer(settings, static_dir=static).start()
    try:
        get_create = httpx.get(f"{srv.url}/api/sessions", headers={"accept": "text/html"})
        assert get_create.status_code == 405 and get_create.headers["allow"] == "POST"
        options = httpx.options(f"{srv.url}/api/sessions/abc")
        assert options.status_code == 405 and options.headers["allow"] == "DELETE, GET", "every method of the path"
        assert options.json()["detail"].startswith("OPTIONS is not allowed here")
        for path in ("/api/nothing", "/api", "/api/sessions/abc/nothing"):
            r = httpx.get(f"{srv.url}{path}", headers={"accept": "text/html"})
            assert r.status_code == 404 and r.json() == {"detail": "Not Found"}, path
        assert "console" in httpx.get(f"{srv.url}/").text, "the console itself is still served"
    finally:
        srv.stop()


def test_the_openapi_schema_documents_what_the_routes_answer(server):
    spec = httpx.get(f"{server.url}/openapi.json").json()
    paths = spec["paths"]
    assert "security" not in paths["/api/sessions"]["post"], "open on a server without an operator token"
    for path, ops in paths.items():
        for method, op in ops.items():
            if "{session_id}" in path and op.get("security"):
                assert "404" in op["responses"], f"{method} {path}: an unknown session"
            if "requestBody" in op and "application/json" in op["requestBody"]["content"]:
                assert {"400", "413", "422"} <= set(op["responses"]), f"{method} {path}"
    approve = paths["/api/sessions/{session_id}/targets/{plane}/approve"]["post"]["responses"]
    unprocessable = approve["422"]["content"]["application/json"]["schema"]["$ref"].rsplit("/", 1)[1]
    detail = spec["components"]["schemas"][unprocessable]["properties"]["detail"]
    assert {s.get("type") for s in detail["anyOf"]} == {"string", "array"}, "a reason, or the framework's list"
    assert "400" in paths["/api/sessions/{session_id}/targets/{plane}/reject"]["post"]["responses"], "X-PIPG-Client"
