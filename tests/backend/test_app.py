import httpx
import pytest

from backend.app import create_app
from backend.settings import MIB, Settings
from tests.backend.support import LiveServer

FILES_PATH = "/api/sessions/{session_id}/registrations/{registration_id}/files/{name}"
CAPTURE_PATH = "/api/sessions/{session_id}/captures/{capture_id}"
#: viser's client files, served without a token (the scene comes only over the ticketed websocket).
SCENE_CLIENT_PATH = "/api/sessions/{session_id}/scene/client/{asset}"
#: The 3D console follows the page's requests for its viewers here (server-sent events).
SCENE_REQUESTS_PATH = "/api/sessions/{session_id}/scene/requests"


def test_openapi_is_complete(server):
    spec = httpx.get(f"{server.url}/openapi.json").json()
    paths = spec["paths"]
    expected = {
        ("get", "/api/health"),
        ("get", "/api/spec"),
        ("post", "/api/sessions"),
        ("get", "/api/sessions/{session_id}"),
        ("delete", "/api/sessions/{session_id}"),
        ("post", "/api/sessions/{session_id}/captures"),
        ("post", "/api/sessions/{session_id}/registrations"),
        ("get", "/api/jobs/{job_id}"),
        ("get", "/api/jobs/{job_id}/events"),
        ("post", "/api/jobs/{job_id}/cancel"),
        ("post", "/api/sessions/{session_id}/webrtc/headset"),
        ("post", "/api/sessions/{session_id}/webrtc/expert"),
        ("get", "/api/sessions/{session_id}/targets"),
        ("post", "/api/sessions/{session_id}/targets/{plane}/approve"),
        ("post", "/api/sessions/{session_id}/targets/{plane}/reject"),
        ("get", "/api/sessions/{session_id}/audit"),
        ("get", "/api/sessions/{session_id}/registrations/{registration_id}/files/{name}"),
        ("get", "/api/sessions/{session_id}/captures/{capture_id}"),
        ("post", "/api/sessions/{session_id}/tokens"),
        ("get", "/api/deleted-sessions"),
        ("get", "/api/deleted-sessions/{session_id}"),
        ("post", "/api/sessions/{session_id}/scene/tickets"),
        ("post", "/api/sessions/{session_id}/scene/viewers/{viewer}/select"),
        ("get", SCENE_REQUESTS_PATH),
        ("get", SCENE_CLIENT_PATH),
    }
    assert {(m, p) for p, ops in paths.items() for m in ops} == expected
    tags = {t["name"] for t in spec["tags"]}
    for path, ops in paths.items():
        for method, op in ops.items():
            assert op.get("summary") and set(op["tags"]) <= tags, (method, path)
            ok = next(c for c in ("200", "201", "202", "204") if c in op["responses"])
            streams = ("/api/jobs/{job_id}/events", SCENE_REQUESTS_PATH)
            if ok != "204" and path not in (*streams, FILES_PATH, CAPTURE_PATH, SCENE_CLIENT_PATH):
                schema = op["responses"][ok]["content"]["application/json"]["schema"]
                assert "$ref" in schema, f"{method} {path} has no response model"
            if path not in ("/api/health", "/api/spec", SCENE_CLIENT_PATH):
                assert {"401", "403"} <= set(op["responses"]), f"{method} {path} documents no auth errors"
    upload = paths["/api/sessions/{session_id}/captures"]["post"]
    assert {"application/zip", "multipart/form-data"} <= set(upload["requestBody"]["content"])
    assert {"413", "422"} <= set(upload["responses"])
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    for stream in ("/api/jobs/{job_id}/events", SCENE_REQUESTS_PATH):
        assert "text/event-stream" in paths[stream]["get"]["responses"]["200"]["content"]
    approve = paths["/api/sessions/{session_id}/targets/{plane}/approve"]["post"]
    assert {"404", "422"} <= set(approve["responses"])
    body = spec["components"]["schemas"]["RegistrationRequest"]["properties"]
    assert body["mode"]["enum"] == ["full", "icp_only", "rgb_only"]
    assert body["preset"]["enum"] == ["paper", "reachable", "all"]


def test_static_console_is_served_when_present(tmp_path):
    static = tmp_path / "static"
    static.mkdir()
    (static / "index.html").write_text("<h1>console</h1>")
    srv = LiveServer(Settings(data_dir=tmp_path / "d"), static_dir=static).start()
    try:
        assert "console" in httpx.get(f"{srv.url}/").text
        assert httpx.get(f"{srv.url}/api/health").json()["status"] == "ok", "the API wins over the mount"
    finally:
        srv.stop()
    assert not any(
        getattr(r, "name", None) == "console"
        for r in create_app(Settings(data_dir=tmp_path / "d"), static_dir=tmp_path / "none").routes
    )


def test_settings_from_env(monkeypatch, tmp_path):
    monkeypatch.setenv("PIPG_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("PIPG_MAX_UPLOAD_MB", "2")
    monkeypatch.setenv("PIPG_WEBRTC_LOOPBACK", "yes")
    monkeypatch.setenv("PIPG_ICE_SERVERS", "stun:a:3478, stun:b:3478")
    s = Settings.from_env()
    assert s.data_dir == tmp_path and s.max_upload_bytes == 2 * MIB and s.webrtc_loopback
    assert s.ice_servers == ("stun:a:3478", "stun:b:3478") and s.max_concurrent_jobs == 2
    assert Settings.from_env(tmp_path / "x", webrtc_loopback=False).webrtc_loopback is False
    assert "s3cret-op" not in repr(Settings(tmp_path, operator_token="s3cret-op")), "the operator token is not logged"


def test_a_heartbeat_that_cannot_tell_a_live_headset_is_refused(tmp_path):
    """Lost after less silence than between two pings would declare every headset lost."""
    for interval, timeout in ((1.0, 1.0), (2.0, 1.0), (0.0, 3.5)):
        with pytest.raises(ValueError, match="heartbeat"):
            Settings(tmp_path, heartbeat_interval_s=interval, heartbeat_timeout_s=timeout)
    assert Settings(tmp_path).heartbeat_interval_s + Settings(tmp_path).heartbeat_timeout_s < 5, "loss seen within 5 s"
