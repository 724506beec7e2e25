"""The page's requests for its viewer of the 3D scene (backend/routes/scene.py): posted by the page, passed
to the console that follows them, nothing stored. On a real uvicorn server, with a real console (a viser
server) following the stream and a real websocket viewer."""

from __future__ import annotations

import asyncio
import json
import threading

import httpx
import pytest

from backend.scenes import MAX_PENDING_REQUESTS, SceneRequests
from backend.settings import Settings
from console.client import BackendClient
from tests.backend.support import LiveServer, bearer, poll_until


@pytest.fixture
def service(tmp_path):
    srv = LiveServer(Settings(data_dir=tmp_path / "data")).start()
    try:
        yield srv, httpx.post(f"{srv.url}/api/sessions").json()
    finally:
        srv.stop()


def select(srv, s, viewer: str, plane, token: str | None = None) -> httpx.Response:
    return httpx.post(
        f"{srv.url}/api/sessions/{s['id']}/scene/viewers/{viewer}/select",
        json={"plane": plane},
        headers=bearer(token or s["expert_token"]),
    )


def test_a_selection_reaches_the_console_that_follows_and_only_it(service):
    srv, s = service
    srv.app.state.scenes.register(s["id"], 9)  # a scene is registered; nothing listens there (not needed)
    assert select(srv, s, "viewer-aaaa", "plax").json() == {"delivered": False}, "nobody follows yet"
    client = BackendClient(srv.url, s["id"], s["expert_token"])
    stop, got = threading.Event(), []

    def follow():
        for request in client.scene_requests(stop=stop):
            got.append(request)

    follower = threading.Thread(target=follow, daemon=True)
    follower.start()
    try:
        poll_until(lambda: srv.app.state.scene_requests.following(s["id"]) == 1, 10, "the follower")
        assert select(srv, s, "viewer-aaaa", "psax").json() == {"delivered": True}
        assert select(srv, s, "viewer-bbbb", None).json() == {"delivered": True}
        poll_until(lambda: len(got) == 2, 10, "the two requests")
        assert [(r.viewer, r.plane) for r in got] == [("viewer-aaaa", "psax"), ("viewer-bbbb", None)]
        assert got[0].seq < got[1].seq
    finally:
        stop.set()
        follower.join(10)  # the stream's keep-alives let the follower see the stop within seconds
        client.close()
    assert not follower.is_alive()
    poll_until(lambda: srv.app.state.scene_requests.following(s["id"]) == 0, 10, "the follower gone")


def test_only_the_sessions_expert_may_post_or_follow_and_a_bad_request_is_refused(service):
    srv, s = service
    assert select(srv, s, "viewer-aaaa", "plax").status_code == 404, "no scene for this session"
    srv.app.state.scenes.register(s["id"], 9)
    assert select(srv, s, "viewer-aaaa", "plax", token=s["headset_token"]).status_code == 403
    assert select(srv, s, "viewer-aaaa", "plax", token="pipg_nonsense").status_code == 401
    bad_plane = select(srv, s, "viewer-aaaa", "plx")
    assert bad_plane.status_code == 422 and "unknown scan plane 'plx'" in bad_plane.text
    assert select(srv, s, "short", "plax").status_code == 422, "not a viewer id"
    extra = httpx.post(
        f"{srv.url}/api/sessions/{s['id']}/scene/viewers/viewer-aaaa/select",
        json={"plane": "plax", "camera": [0, 0, 1]},
        headers=bearer(s["expert_token"]),
    )
    assert extra.status_code == 422
    follow = f"{srv.url}/api/sessions/{s['id']}/scene/requests"
    assert httpx.get(follow, headers=bearer(s["headset_token"])).status_code == 403
    assert httpx.get(follow).status_code == 401


def test_a_stalled_follower_keeps_the_latest_requests():
    """A console that does not read its stream holds at most MAX_PENDING_REQUESTS: the oldest are dropped
    (a selection is superseded by the next), and a request reaches every console that follows."""

    async def run():
        requests = SceneRequests()
        with requests.follow("s1") as a, requests.follow("s1") as b, requests.follow("s2") as other:
            for i in range(MAX_PENDING_REQUESTS + 5):
                assert requests.publish("s1", "viewer-aaaa", f"p{i}") == 2
            seen = [a.get_nowait().plane for _ in range(a.qsize())]
            assert seen == [f"p{i}" for i in range(5, MAX_PENDING_REQUESTS + 5)]
            assert b.qsize() == MAX_PENDING_REQUESTS and other.empty()
        assert requests.following("s1") == 0 and requests.publish("s1", "viewer-aaaa", None) == 0

    asyncio.run(run())


def test_the_stream_says_what_it_carries(service):
    """The wire format a console reads: `event: select` with the request as JSON data."""
    srv, s = service
    srv.app.state.scenes.register(s["id"], 9)
    lines: list[str] = []
    with httpx.stream(
        "GET", f"{srv.url}/api/sessions/{s['id']}/scene/requests", headers=bearer(s["expert_token"]), timeout=10
    ) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        posted = False
        for line in r.iter_lines():
            lines.append(line)
            if line.startswith(": following") and not posted:
                posted = True
                assert select(srv, s, "viewer-cccc", "a4c").json() == {"delivered": True}
            if line.startswith("data:"):
                break
    assert "event: select" in lines
    data = json.loads(lines[-1][5:])
    assert data["viewer"] == "viewer-cccc" and data["plane"] == "a4c" and isinstance(data["seq"], int)
