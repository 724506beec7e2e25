"""Bombs and hostile manifests over the real API: a quick 422 with the reason, nothing stored."""

import io
import json
import time
import zipfile

import httpx
import pytest

from pipeline.capture import CaptureLimits
from tests.backend.support import LiveServer, bearer, capture_zip
from tests.pipeline.bombs import npz_bomb, png_bomb, stored, zeros_member, zip_archive

MAX_SECONDS = 2.0  # the refusal itself takes milliseconds (tests/pipeline); this adds HTTP and a busy machine


def _files(body: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(body)) as zf:
        return {name: zf.read(name) for name in zf.namelist()}


def _bomb(kind: str, files: dict[str, bytes]) -> bytes:
    members = {name: stored(name, data) for name, data in files.items()}
    extra = []
    if kind == "zip member of 1.5 GB":
        members["pointcloud.npz"] = zeros_member("pointcloud.npz", 1_500_000_000)
    elif kind == "npz of 3 GiB":
        members["pointcloud.npz"] = stored("pointcloud.npz", npz_bomb("points", (268_435_456, 3)))
    elif kind == "png of 20000x20000":
        members["views/000.png"] = stored("views/000.png", png_bomb(20000, 20000))
    elif kind == "two manifests":
        extra.append(stored("manifest.json", json.dumps({**json.loads(files["manifest.json"]), "views": []}).encode()))
    elif kind == "manifest nested 100k deep":
        members["manifest.json"] = stored("manifest.json", b"[" * 100_000 + b"]" * 100_000)
    elif kind == "integer of 5000 digits":
        members["manifest.json"] = stored("manifest.json", b'{"version": ' + b"7" * 5000 + b"}")
    return zip_archive([*members.values(), *extra])


@pytest.mark.parametrize(
    "kind, reason",
    [
        ("zip member of 1.5 GB", "zip entry 'pointcloud.npz' inflates"),
        ("npz of 3 GiB", "pointcloud.npz: 'points' has 268435456 points; the limit is 2000000"),
        ("png of 20000x20000", "views/000.png: image of 20000x20000 exceeds 16777216 pixels"),
        ("two manifests", "zip entry 'manifest.json' appears twice"),
        ("manifest nested 100k deep", "manifest.json: nested too deeply"),
        ("integer of 5000 digits", "manifest.json: holds an integer of 5000 digits"),
    ],
)
def test_a_bomb_upload_gets_a_quick_422(server, tmp_path, rng, kind, reason):
    session = httpx.post(f"{server.url}/api/sessions").json()
    body = _bomb(kind, _files(capture_zip(tmp_path, rng)))
    assert len(body) < 5_000_000
    start = time.perf_counter()
    r = httpx.post(
        f"{server.url}/api/sessions/{session['id']}/captures",
        content=body,
        headers={**bearer(session["headset_token"]), "content-type": "application/zip"},
        timeout=60,
    )
    seconds = time.perf_counter() - start
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith("invalid capture: ") and reason in r.json()["detail"]
    assert seconds < MAX_SECONDS, f"{kind}: 422 after {seconds:.2f} s"
    assert server.ctx.storage.list_captures(session["id"]) == []
    assert not any(p.is_file() for p in (server.settings.data_dir / "tmp").rglob("*")), "no staging file left"


@pytest.fixture
def strict_server(settings):
    srv = LiveServer(settings.with_(capture_limits=CaptureLimits(max_points=100))).start()
    yield srv
    srv.stop()


def test_the_capture_limits_are_the_servers_settings(strict_server, tmp_path, rng):
    session = httpx.post(f"{strict_server.url}/api/sessions").json()
    r = httpx.post(
        f"{strict_server.url}/api/sessions/{session['id']}/captures",
        content=capture_zip(tmp_path, rng, n_points=300),
        headers={**bearer(session["headset_token"]), "content-type": "application/zip"},
    )
    assert r.status_code == 422 and "'points' has 300 points; the limit is 100" in r.json()["detail"]
    assert strict_server.ctx.registrations.capture_limits.max_points == 100, "a job loads with the same limits"
