"""The 3D scene behind the service's authentication (backend/routes/scene.py), on a real uvicorn server and a
real console (a viser server): the scene's websocket opens only with a scene ticket, which only the session's
expert token obtains, and then relays viser's messages both ways; viser itself listens on loopback only."""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path

import httpx
import msgspec
import pytest
import viser
import zstandard
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from backend.settings import Settings
from console.client import BackendClient
from console.server import ConsoleServer
from tests.backend.support import LiveServer, bearer, poll_until

SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A service, two sessions, and the first session's console registered as its scene."""
    srv = LiveServer(Settings(data_dir=tmp_path_factory.mktemp("scene") / "data")).start()
    sessions = [httpx.post(f"{srv.url}/api/sessions").json() for _ in range(2)]
    s = sessions[0]
    console = ConsoleServer(BackendClient(srv.url, s["id"], s["expert_token"]), port=0, poll_interval=0.5).start()
    srv.app.state.scenes.register(s["id"], console.port)
    try:
        yield srv, console, sessions
    finally:
        console.stop()
        srv.stop()


def ws_url(srv: LiveServer, session_id: str, ticket: str | None = None) -> str:
    url = "ws" + srv.url[len("http") :] + f"/api/sessions/{session_id}/scene/ws"
    return url if ticket is None else f"{url}?ticket={ticket}"


def issue(srv: LiveServer, session: dict) -> dict:
    r = httpx.post(f"{srv.url}/api/sessions/{session['id']}/scene/tickets", headers=bearer(session["expert_token"]))
    assert r.status_code == 201, r.text
    return r.json()


def decode_batch(frame: bytes) -> list[dict]:
    """The messages of one viser frame (16-byte header of sizes, zstd-compressed msgpack, binary buffers)."""
    size, compressed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], max_output_size=size)
    return msgspec.msgpack.decode(inner)["messages"]


async def refusal(url: str) -> tuple[int, str]:
    """The close code and reason of a websocket that the service refuses."""
    async with connect(url, subprotocols=[SUBPROTOCOL], proxy=None) as ws:
        with pytest.raises(ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), 10)
    assert closed.value.rcvd is not None, "closed without a close frame"
    return closed.value.rcvd.code, closed.value.rcvd.reason


async def test_the_scene_websocket_refuses_no_ticket_an_unknown_one_and_an_expert_token(scene):
    srv, console, (s, _) = scene
    reached_viser: list[object] = []
    console.viser.on_client_connect(reached_viser.append)
    cases = {None: "no scene ticket", "pipgscene_made-up": "unknown", s["expert_token"]: "unknown"}
    for ticket, why in cases.items():
        code, reason = await refusal(ws_url(srv, s["id"], ticket))
        assert code == 1008 and why in reason, (ticket, code, reason)
    assert reached_viser == [], "a refused websocket must never reach viser"


async def test_a_ticket_is_for_one_session_and_one_connection(scene):
    srv, console, (s, other) = scene
    srv.app.state.scenes.register(other["id"], console.port)  # the second session has a scene too
    try:
        stray = issue(srv, other)["ticket"]
        code, reason = await refusal(ws_url(srv, s["id"], stray))
        assert code == 1008 and "another session" in reason
        code, reason = await refusal(ws_url(srv, other["id"], stray))
        assert code == 1008 and "already used" in reason, "a ticket presented once is spent"
    finally:
        srv.app.state.scenes.unregister(other["id"])


def test_only_the_sessions_expert_token_gets_a_ticket(scene):
    srv, _, (s, other) = scene
    url = f"{srv.url}/api/sessions/{s['id']}/scene/tickets"
    assert httpx.post(url).status_code == 401
    assert httpx.post(url, headers=bearer("pipg_unknown")).status_code == 401
    assert httpx.post(url, headers=bearer(s["headset_token"])).status_code == 403
    assert httpx.post(url, headers=bearer(other["expert_token"])).status_code == 403
    r = httpx.post(f"{srv.url}/api/sessions/{other['id']}/scene/tickets", headers=bearer(other["expert_token"]))
    assert r.status_code == 404 and "no 3D scene" in r.json()["detail"], "no ticket for a session without a scene"


async def test_a_ticket_opens_the_scene_and_the_relay_carries_viser_messages_both_ways(scene):
    srv, console, (s, _) = scene
    t = issue(srv, s)
    assert t["expires_in_s"] > 0 and t["websocket"].endswith(f"?ticket={t['ticket']}")
    assert s["expert_token"] not in t["websocket"], "the expert token never goes in a URL"
    url = "ws" + srv.url[len("http") :] + t["websocket"]
    async with connect(url, subprotocols=[SUBPROTOCOL], proxy=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        messages = decode_batch(await asyncio.wait_for(ws.recv(), 10))
        labels = [m.get("label") for m in messages if m["type"] == "SetGuiPanelLabelMessage"]
        assert labels == ["PIPG"], f"not the console's viser: {[m['type'] for m in messages][:20]}"
        # Browser -> viser: the viewer's camera, as viser's client sends it.
        camera = {
            "type": "ViewerCameraMessage",
            "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [0.25, -1.5, 2.0],
            "fov": 1.0,
            "near": 0.01,
            "far": 100.0,
            "image_height": 480,
            "image_width": 640,
            "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0],
        }
        await ws.send(msgspec.msgpack.encode(camera))
        clients = await asyncio.to_thread(poll_until, lambda: console.viser.get_clients() or None, 10, "a viser client")
        (client,) = clients.values()
        await asyncio.to_thread(
            poll_until,
            lambda: tuple(client.camera.position) == (0.25, -1.5, 2.0),
            10,
            "the camera message to reach viser",
        )
    await asyncio.to_thread(poll_until, lambda: console.viser.get_clients() == {}, 10, "viser to see the client leave")
    code, reason = await refusal(url)
    assert code == 1008 and "already used" in reason


def test_the_client_page_is_visers_own_and_needs_no_token(scene):
    srv, console, (s, other) = scene
    page = httpx.get(f"{srv.url}/api/sessions/{s['id']}/scene/client/")
    direct = httpx.get(console.url() + "/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert page.content == direct.content, "the proxy passes viser's client on unchanged"
    assert httpx.get(f"{srv.url}/api/sessions/{s['id']}/scene/client/no-such-file.js").status_code == 404
    r = httpx.get(f"{srv.url}/api/sessions/{other['id']}/scene/client/")
    assert r.status_code == 404 and "no 3D scene" in r.json()["detail"]


def test_a_stopped_console_is_reported_not_relayed(scene):
    srv, _, (_, other) = scene
    with socket.socket() as sock:  # a loopback port nobody listens on
        sock.bind(("127.0.0.1", 0))
        dead_port = sock.getsockname()[1]
    srv.app.state.scenes.register(other["id"], dead_port)
    try:
        r = httpx.get(f"{srv.url}/api/sessions/{other['id']}/scene/client/")
        assert r.status_code == 502 and "does not answer" in r.json()["detail"]
        code, reason = asyncio.run(refusal(ws_url(srv, other["id"], issue(srv, other)["ticket"])))
        assert code == 1011 and "does not answer" in reason
    finally:
        srv.app.state.scenes.unregister(other["id"])


def listening_addresses(port: int) -> set[str]:
    """The local addresses with a TCP socket listening on ``port`` (Linux's /proc/net/tcp and tcp6)."""
    found: set[str] = set()
    for name, width in (("tcp", 8), ("tcp6", 32)):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, _, hex_port = local.partition(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(addr)
                # The kernel prints each 32-bit word in host (little-endian) order.
                raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
                found.add(socket.inet_ntop(socket.AF_INET if width == 8 else socket.AF_INET6, raw))
    return found


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads Linux's /proc/net/tcp")
def test_viser_listens_on_loopback_only(scene):
    _, console, _ = scene
    assert listening_addresses(console.port) == {"127.0.0.1"}
