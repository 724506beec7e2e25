import hashlib
import io
import json
import zipfile

import httpx
import pytest

from pipeline.capture import load_capture
from tests.backend.support import LiveServer, bearer, capture_zip


@pytest.fixture
def session(server):
    return httpx.post(f"{server.url}/api/sessions").json()


def _upload(server, session, body: bytes, content_type="application/zip", **kw):
    return httpx.post(
        f"{server.url}/api/sessions/{session['id']}/captures",
        content=body,
        headers={**bearer(session["headset_token"]), "content-type": content_type},
        **kw,
    )


def _stored_files(server):
    """Files under the data directory but the database and the disk reserve (set aside at start)."""
    return sorted(
        p.relative_to(server.settings.data_dir).as_posix()
        for p in server.settings.data_dir.rglob("*")
        if p.is_file() and "sqlite" not in p.name and p.name != "reserve"
    )


def _assert_nothing_stored(server, session):
    info = httpx.get(f"{server.url}/api/sessions/{session['id']}", headers=bearer(session["expert_token"])).json()
    assert info["captures"] == []
    assert server.ctx.storage.list_captures(session["id"]) == []
    assert _stored_files(server) == [], "no file kept, not even in the staging area"


def test_upload_raw_zip(server, session, tmp_path, rng):
    body = capture_zip(tmp_path, rng, n_views=3, n_points=400)
    r = _upload(server, session, body)
    assert r.status_code == 201, r.text
    out = r.json()
    cap = out["capture"]
    assert cap["id"] == out["capture_id"]
    assert (cap["n_views"], cap["n_points"], cap["n_priors"]) == (3, 400, 0)
    assert cap["posture_hint"] == "supine" and cap["simulation"] is True
    assert cap["sha256"] == hashlib.sha256(body).hexdigest() and cap["size_bytes"] == len(body)
    rec = server.ctx.storage.get_capture(out["capture_id"])
    stored = server.ctx.storage.abspath(rec.path)
    assert stored.read_bytes() == body
    assert len(load_capture(stored).views) == 3, "the stored file is the capture, readable by the pipeline"
    info = httpx.get(f"{server.url}/api/sessions/{session['id']}", headers=bearer(session["headset_token"])).json()
    assert [c["id"] for c in info["captures"]] == [out["capture_id"]]


def test_download_a_capture(server, session, tmp_path, rng):
    body = capture_zip(tmp_path, rng)
    cid = _upload(server, session, body).json()["capture_id"]
    url = f"{server.url}/api/sessions/{session['id']}/captures/{cid}"
    for token in (session["expert_token"], session["headset_token"]):
        r = httpx.get(url, headers=bearer(token))
        assert r.status_code == 200 and r.content == body and r.headers["content-type"] == "application/zip"
    assert httpx.get(url).status_code == 401
    other = httpx.post(f"{server.url}/api/sessions").json()
    assert httpx.get(url, headers=bearer(other["expert_token"])).status_code == 403
    r = httpx.get(f"{server.url}/api/sessions/{other['id']}/captures/{cid}", headers=bearer(other["expert_token"]))
    assert r.status_code == 404, "another session's capture is not visible"


def test_upload_multipart(server, session, tmp_path, rng):
    body = capture_zip(tmp_path, rng)
    r = httpx.post(
        f"{server.url}/api/sessions/{session['id']}/captures",
        files={"capture": ("capture.zip", body, "application/zip")},
        headers=bearer(session["headset_token"]),
    )
    assert r.status_code == 201, r.text
    rec = server.ctx.storage.get_capture(r.json()["capture_id"])
    assert server.ctx.storage.abspath(rec.path).read_bytes() == body


def test_multipart_without_the_field_is_refused(server, session, tmp_path, rng):
    r = httpx.post(
        f"{server.url}/api/sessions/{session['id']}/captures",
        files={"file": ("capture.zip", capture_zip(tmp_path, rng), "application/zip")},
        headers=bearer(session["headset_token"]),
    )
    assert r.status_code == 400 and "'capture'" in r.json()["detail"]
    _assert_nothing_stored(server, session)


def _rezip(body: bytes, edit) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(body))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        for name in src.namelist():
            data = edit(name, src.read(name))
            if data is not None:
                zf.writestr(name, data)
    return out.getvalue()


def test_malformed_zip_is_rejected_with_nothing_stored(server, session):
    r = _upload(server, session, b"PK\x03\x04 definitely not a zip")
    assert r.status_code == 422
    assert "not a readable capture" in r.json()["detail"]
    _assert_nothing_stored(server, session)


def test_truncated_zip_is_rejected(server, session, tmp_path, rng):
    body = capture_zip(tmp_path, rng)
    r = _upload(server, session, body[: len(body) // 2])
    assert r.status_code == 422
    _assert_nothing_stored(server, session)


@pytest.mark.parametrize(
    "edit, reason",
    [
        (lambda n, d: None if n == "pointcloud.npz" else d, "pointcloud.npz: file is missing"),
        (lambda n, d: b"{broken" if n == "manifest.json" else d, "not valid JSON"),
        (
            lambda n, d: (
                json.dumps({**json.loads(d), "posture_hint": "sitting"}).encode() if n == "manifest.json" else d
            ),
            "posture_hint",
        ),
    ],
)
def test_invalid_capture_is_rejected_with_the_reason(server, session, tmp_path, rng, edit, reason):
    r = _upload(server, session, _rezip(capture_zip(tmp_path, rng), edit))
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert detail.startswith("invalid capture: ") and reason in detail
    assert str(server.settings.data_dir) not in detail, "no server paths in the message"
    _assert_nothing_stored(server, session)


def test_empty_and_wrong_type_bodies(server, session, tmp_path, rng):
    r = _upload(server, session, b"")
    assert r.status_code == 400 and "empty" in r.json()["detail"]
    r = _upload(server, session, capture_zip(tmp_path, rng), content_type="application/json")
    assert r.status_code == 415 and "application/zip" in r.json()["detail"]
    _assert_nothing_stored(server, session)


@pytest.fixture
def small_limit_server(settings):
    srv = LiveServer(settings.with_(max_upload_bytes=20_000)).start()
    yield srv
    srv.stop()


def test_upload_over_the_limit_gets_413(small_limit_server, tmp_path, rng):
    server = small_limit_server
    session = httpx.post(f"{server.url}/api/sessions").json()
    body = capture_zip(tmp_path, rng, n_views=4, n_points=2000)
    assert len(body) > 20_000
    r = _upload(server, session, body)
    assert r.status_code == 413 and "20000 bytes" in r.json()["detail"]

    # Without a Content-Length (chunked), the limit is enforced while streaming.
    def chunks():
        for i in range(0, len(body), 4096):
            yield body[i : i + 4096]

    r = _upload(server, session, chunks())
    assert r.status_code == 413
    _assert_nothing_stored(server, session)

    small = capture_zip(tmp_path, rng, name="small.zip", n_views=1, n_points=50)
    assert len(small) < 20_000
    assert _upload(server, session, small).status_code == 201
