"""WebRTC with real aiortc peers against the real server (loopback candidates enabled)."""

import asyncio
import json
import logging
import time

import httpx
import numpy as np
import pytest

from backend.webrtc.client import ExpertClient, HeadsetClient, SignallingError
from backend.webrtc.messages import (
    MAX_MESSAGE_BYTES,
    Ack,
    CameraPose,
    CaptureReady,
    Error,
    JobProgress,
    ProbePose,
)
from pipeline.geometry import look_at, make_transform
from tests.backend.support import (
    FPV,
    ULTRASOUND,
    FlatVideoTrack,
    FreezableHeadset,
    LiveServer,
    StoredResult,
    bearer,
    capture_zip,
    headset_tracks,
    registered_session,
    wait_until,
    write_result,
)


@pytest.fixture
def session(server):
    return httpx.post(f"{server.url}/api/sessions").json()


def _info(server, session):
    return httpx.get(f"{server.url}/api/sessions/{session['id']}", headers=bearer(session["expert_token"])).json()


async def _ainfo(server, session):
    async with httpx.AsyncClient() as c:
        r = await c.get(f"{server.url}/api/sessions/{session['id']}", headers=bearer(session["expert_token"]))
        return r.json()


def _headset(server, session, tracks=None, **kw):
    return HeadsetClient(
        server.url,
        session["id"],
        session["headset_token"],
        headset_tracks() if tracks is None else tracks,
        loopback=True,
        **kw,
    )


async def _video_frames(server, session, n: int, roles=("fpv", "ultrasound"), timeout=15.0):
    """Poll the session until every role has received ``n`` frames; returns the last info."""
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        info = await _ainfo(server, session)
        if all(info["video"].get(r, {}).get("frames", 0) >= n for r in roles):
            return info
        assert asyncio.get_running_loop().time() < deadline, f"frames did not arrive: {info['video']}"
        await asyncio.sleep(0.1)


async def test_headset_video_reaches_the_backend_with_fps(server, session):
    headset = _headset(server, session)
    await headset.connect()
    try:
        assert "127.0.0.1" in headset.answer["sdp"], "the answer offers a loopback host candidate"
        assert headset.answer["tracks"] == ["fpv", "ultrasound"]
        t0 = asyncio.get_running_loop().time()
        sent0 = [t.sent for t in headset.tracks]
        info = await _video_frames(server, session, 45)
        elapsed = asyncio.get_running_loop().time() - t0
        rates = [(t.sent - s0) / elapsed for t, s0 in zip(headset.tracks, sent0)]
        for role, spec, rate in [("fpv", FPV, rates[0]), ("ultrasound", ULTRASOUND, rates[1])]:
            v = info["video"][role]
            assert (v["width"], v["height"]) == (spec["width"], spec["height"]), role
            assert v["live"] and v["last_frame_age_s"] < 1.0
            # the measured rate agrees with the rate the tracks actually sent at
            assert 0.5 * rate < v["fps"] < 1.5 * rate + 2, (role, v["fps"], rate)
        h = info["headset"]
        assert h["connected"] and h["connection_state"] == "connected" and h["data_channel_open"]
        assert h["tracks"] == ["fpv", "ultrasound"] and h["client"] == "pipg-aiortc"

        link = server.ctx.hub.headset(session["id"])
        image = server.call(lambda: link.consumer("ultrasound").latest_image())
        assert image.shape == (96, 128, 3) and abs(float(image.mean()) - 200) < 10, "the latest frame is kept"
    finally:
        await headset.close()


async def test_data_channel_poses_acks_and_errors(server, session, tmp_path, rng):
    headset = _headset(server, session)
    await headset.connect()
    try:
        T_cam = look_at(np.array([1.0, 0.5, 1.6]), np.zeros(3))
        T_probe = make_transform(np.eye(3), [0.1, 0.0, 0.9])
        headset.channel.send(CameraPose(12.5, T_cam))
        headset.channel.send(ProbePose(12.6, T_probe))
        info = await wait_until_info(server, session, lambda i: i["headset"]["probe_pose"] is not None)
        assert info["headset"]["camera_pose"]["t"] == 12.5
        assert np.allclose(info["headset"]["camera_pose"]["T"], T_cam)
        assert np.allclose(info["headset"]["probe_pose"]["T"], T_probe)

        # backend -> headset, acknowledged: the server's request returns once the ack is in
        link = server.ctx.hub.headset(session["id"])
        acked_at = await server.acall(lambda: link.channel.request(JobProgress("j1", "fit", 0.5)))
        seq, msg = await headset.next_message("job_progress")
        assert isinstance(msg, JobProgress) and (msg.job_id, msg.stage, msg.fraction) == ("j1", "fit", 0.5)
        assert acked_at > 0

        # headset -> backend: capture_ready is acked for a capture of this session ...
        body = capture_zip(tmp_path, rng)
        async with httpx.AsyncClient() as c:
            r = await c.post(
                f"{server.url}/api/sessions/{session['id']}/captures",
                content=body,
                headers={**bearer(session["headset_token"]), "content-type": "application/zip"},
            )
        await headset.channel.request(CaptureReady(r.json()["capture_id"]), timeout=5)
        # ... and refused with an error (no ack) for an unknown one
        seq = headset.channel.send(CaptureReady("not-a-capture"))
        _, err = await headset.next_message("error")
        assert isinstance(err, Error) and err.ref == seq and "no capture not-a-capture" in err.message

        # malformed input is answered, not dropped
        headset.channel._dc.send("{not json")
        _, err = await headset.next_message("error")
        assert err.ref is None and "not valid JSON" in err.message
        bad = np.diag([1.0, 1.0, -1.0, 1.0])  # a left-handed matrix, e.g. unconverted Unity
        headset.channel._dc.send(
            json.dumps({"type": "camera_pose", "seq": 99, "t": 1.0, "T_world_camera": bad.tolist()})
        )
        _, err = await headset.next_message("error")
        assert err.ref == 99 and "proper rotation" in err.message
        headset.channel._dc.send(json.dumps({"type": "target_approved", "seq": 100}))
        _, err = await headset.next_message("error")
        assert err.ref == 100 and "not accepted in this direction" in err.message
        info = _info(server, session)
        assert info["headset"]["camera_pose"]["t"] == 12.5, "a refused pose does not replace the last good one"
    finally:
        await headset.close()


async def wait_until_info(server, session, predicate, timeout=5.0):
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        info = await _ainfo(server, session)
        if predicate(info):
            return info
        assert asyncio.get_running_loop().time() < deadline, info
        await asyncio.sleep(0.05)


async def test_job_progress_goes_to_the_headset(server, session):
    headset = _headset(server, session)
    await headset.connect()
    try:

        def job(progress):
            progress("segment", 0.5)
            progress("fit", 0.9)
            return {"ok": 1}

        rec = server.call(lambda: server.ctx.jobs.submit(session["id"], "demo", job))
        got = []
        while not got or got[-1].state != "done":
            _, msg = await headset.next_message("job_progress")
            assert msg.job_id == rec.id
            got.append(msg)
        assert ("segment", 0.5) in [(m.stage, m.fraction) for m in got]
        assert got[-1].fraction == 1.0
    finally:
        await headset.close()


async def test_expert_viewer_receives_both_relayed_tracks(server, session):
    headset = _headset(server, session)
    await headset.connect()
    expert = ExpertClient(server.url, session["id"], session["expert_token"], loopback=True)
    try:
        await _video_frames(server, session, 1)
        await expert.connect()
        assert expert.answer["tracks"] == ["fpv", "ultrasound"]
        for role, spec in [("fpv", FPV), ("ultrasound", ULTRASOUND)]:
            c = expert.consumers[role]
            await wait_until(lambda c=c: c.frames >= 10, 15, what=f"relayed {role} frames")
            image = c.latest_image()
            assert image.shape == (spec["height"], spec["width"], 3), role
            assert abs(float(image.mean()) - spec["level"]) < 10, f"{role} carries its own source"
        assert (await _ainfo(server, session))["headset"]["experts"] == 1
    finally:
        await expert.close()
        await headset.close()


async def test_track_roles_from_hello(server, session):
    """A client that adds the ultrasound first says so in hello; roles follow the announcement."""
    us, fpv = FlatVideoTrack(**ULTRASOUND), FlatVideoTrack(**FPV)
    headset = _headset(server, session, tracks=[us, fpv], roles=("ultrasound", "fpv"))
    await headset.connect()
    expert = ExpertClient(server.url, session["id"], session["expert_token"], loopback=True)
    try:
        info = await _video_frames(server, session, 5)
        assert info["headset"]["tracks"] == ["ultrasound", "fpv"]
        assert (info["video"]["fpv"]["width"], info["video"]["ultrasound"]["width"]) == (
            FPV["width"],
            ULTRASOUND["width"],
        )
        await expert.connect()
        c = expert.consumers["fpv"]
        await wait_until(lambda: c.frames >= 3, 15, what="relayed fpv frames")
        assert c.latest_image().shape[1] == FPV["width"], (
            "the expert's first m-line is fpv whatever the headset's order"
        )
    finally:
        await expert.close()
        await headset.close()


def _offer_from(headset_sdp: str, drop_candidates=False, drop: tuple[str, ...] = (), codec: str | None = None) -> str:
    """``headset_sdp`` edited: without candidates, without lines starting with ``drop``, or with every
    video format renamed to ``codec`` (e.g. H265: a codec the backend does not decode)."""
    if codec is not None:
        headset_sdp = headset_sdp.replace("VP8/90000", f"{codec}/90000").replace("H264/90000", f"{codec}/90000")
    lines = headset_sdp.splitlines()
    if drop_candidates:
        drop = (*drop, "a=candidate")
    lines = [ln for ln in lines if not (drop and ln.startswith(drop))]
    return "\r\n".join(lines) + "\r\n"


async def test_unusable_offers_are_refused_with_reasons(server, session):
    from aiortc import RTCPeerConnection
    from aiortc.mediastreams import AudioStreamTrack

    from backend.webrtc.loopback import loopback_candidates

    url = f"{server.url}/api/sessions/{session['id']}/webrtc"
    h = bearer(session["headset_token"])

    async def offer(*, audio=False, channel=True, video=2):
        pc = RTCPeerConnection()
        for t in headset_tracks()[:video]:
            pc.addTransceiver(t, direction="sendonly")
        if audio:
            pc.addTransceiver(AudioStreamTrack(), direction="sendonly")
        if channel:
            pc.createDataChannel("pipg")
        with loopback_candidates():
            await pc.setLocalDescription(await pc.createOffer())
        sdp = pc.localDescription.sdp
        await pc.close()
        return sdp

    async with httpx.AsyncClient() as c:
        cases = [
            ({"sdp": await offer(audio=True), "type": "offer"}, "must not contain audio"),
            ({"sdp": await offer(channel=False), "type": "offer"}, "no data channel"),
            ({"sdp": _offer_from(await offer(), drop_candidates=True), "type": "offer"}, "no ICE candidates"),
            (
                {"sdp": _offer_from(await offer(), codec="H265"), "type": "offer"},
                "no supported video codec in the offer; offer VP8 or H.264",
            ),
            (
                {"sdp": _offer_from(await offer(), drop=("a=setup",)), "type": "offer"},
                "media section 0 (video) has no 'a=setup' attribute",
            ),
            ({"sdp": _offer_from(await offer(), drop=("a=fingerprint",)), "type": "offer"}, "has no DTLS fingerprint"),
            ({"sdp": "v=0 garbage", "type": "offer"}, "cannot be parsed"),
            ({"sdp": await offer(), "type": "answer"}, "expected an SDP offer"),
        ]
        for body, reason in cases:
            r = await c.post(f"{url}/headset", json=body, headers=h)
            assert r.status_code == 400 and reason in r.json()["detail"], (reason, r.text)
        r = await c.post(
            f"{url}/expert",
            json={"sdp": await offer(channel=False), "type": "offer"},
            headers=bearer(session["expert_token"]),
        )
        assert r.status_code == 409 and "no headset is connected" in r.json()["detail"]
    assert server.ctx.hub.peers() == [], "refused offers leave no peer behind"
    with pytest.raises(SignallingError) as e:
        await HeadsetClient(
            server.url, session["id"], session["expert_token"], headset_tracks(), loopback=True
        ).connect()
    assert e.value.status == 403


async def _settled_tasks(server, baseline, timeout=10.0):
    return await wait_until(lambda: server.server_tasks() <= baseline, timeout, what=f"server tasks back to {baseline}")


async def test_closing_peers_leaks_no_tasks(server, session):
    baseline_server = server.server_tasks()
    baseline_local = len(asyncio.all_tasks())

    for round_ in range(2):  # twice: nothing accumulates
        headset = _headset(server, session)
        await headset.connect()
        await _video_frames(server, session, 3)
        expert = ExpertClient(server.url, session["id"], session["expert_token"], loopback=True)
        await expert.connect()
        await wait_until(lambda e=expert: all(c.frames >= 3 for c in e.consumers.values()), 15, what="relayed frames")
        assert server.server_tasks() > baseline_server
        if round_ == 0:  # the clients hang up
            await expert.close()
            await headset.close()
        else:  # the server ends the session while both are connected
            async with httpx.AsyncClient() as c:
                r = await c.delete(
                    f"{server.url}/api/sessions/{session['id']}", headers=bearer(session["expert_token"])
                )
                assert r.status_code == 204
            await wait_until(
                lambda h=headset: h.pc.connectionState in ("closed", "failed"), 15, what="the headset to notice"
            )
            await expert.close()
            await headset.close()
        await wait_until(lambda: server.ctx.hub.peers() == [], 15, what="the server to drop its peers")
        await _settled_tasks(server, baseline_server)
    await wait_until(lambda: len(asyncio.all_tasks()) <= baseline_local, 10, what="client tasks to end")
    assert httpx.get(f"{server.url}/api/health").status_code == 200


async def test_a_new_headset_offer_replaces_the_link(server, session):
    first = _headset(server, session)
    await first.connect()
    await _video_frames(server, session, 2)
    old_link = server.ctx.hub.headset(session["id"])
    second = _headset(server, session)
    try:
        await second.connect()
        assert old_link.closed and server.ctx.hub.headset(session["id"]) is not old_link
        assert len(server.ctx.hub.peers()) == 1
        base = (await _ainfo(server, session))["video"]["fpv"]["frames"]
        await wait_until_info(server, session, lambda i: i["video"]["fpv"]["frames"] > base + 5)
    finally:
        await first.close()
        await second.close()


async def test_an_unusable_offer_leaves_the_working_link_alone(server, session):
    headset = _headset(server, session)
    await headset.connect()
    link = server.ctx.hub.headset(session["id"])
    try:
        sdp = _offer_from(headset.pc.localDescription.sdp, codec="H265")
        async with httpx.AsyncClient() as c:
            r = await c.post(
                f"{server.url}/api/sessions/{session['id']}/webrtc/headset",
                json={"sdp": sdp, "type": "offer"},
                headers=bearer(session["headset_token"]),
            )
        assert r.status_code == 400 and "(video track 0 offers: H265)" in r.json()["detail"], r.text
        assert server.ctx.hub.headset(session["id"]) is link and not link.closed, "the refused offer replaced nothing"
    finally:
        await headset.close()


async def test_ack_timeout_and_closed_channel(server, session):
    headset = _headset(server, session)
    await headset.connect()
    link = server.ctx.hub.headset(session["id"])
    # a headset that does not ack: swallow its automatic acks
    original = headset.channel.send
    headset.channel.send = lambda m: None if isinstance(m, Ack) else original(m)
    with pytest.raises(Exception) as e:
        await server.acall(lambda: link.channel.request(JobProgress("j", "s", 0.1), timeout=0.3))
    assert type(e.value).__name__ == "AckTimeout"
    await headset.close()
    await wait_until(lambda: server.ctx.hub.headset(session["id"]) is None, 15, what="the link to close")
    with pytest.raises(Exception) as e:
        await server.acall(lambda: link.channel.send(JobProgress("j", "s", 0.2)))
    assert type(e.value).__name__ == "ChannelClosed"


async def test_drain_waits_for_what_was_sent_before_it_not_for_the_stream_after(server, session):
    """A client drains before it hangs up: the ack it just sent and the pose before it have reached the
    server when drain() returns, and the camera poses it goes on streaming (as the headset does) do not hold
    drain() up until its timeout."""
    headset = _headset(server, session)
    await headset.connect()
    link = server.ctx.hub.headset(session["id"])
    streaming = True

    async def stream_poses():
        t_cam, t = look_at(np.array([1.0, 0.5, 1.6]), np.zeros(3)), 0.0
        while streaming:
            for _ in range(20):
                t += 1.0
                headset.channel.send(CameraPose(t, t_cam))
            await asyncio.sleep(0.001)

    poses = asyncio.create_task(stream_poses())
    try:
        _, job_ack = await server.acall(lambda: link.channel.send_tracked(JobProgress("j1", "fit", 0.5)))
        await headset.next_message("job_progress")  # the headset acks it as it arrives
        headset.channel.send(ProbePose(777.0, make_transform(np.eye(3), [0.1, 0.0, 0.9])))
        t0 = time.monotonic()
        assert await headset.channel.drain(timeout=3.0), "drain() timed out"
        assert time.monotonic() - t0 < 1.5
        assert job_ack.done(), "the server has the headset's ack"
        assert (await _ainfo(server, session))["headset"]["probe_pose"]["t"] == 777.0
    finally:
        streaming = False
        await poses
        await headset.close()
    assert not await headset.channel.drain(timeout=0.5), "a closed channel cannot be drained"


async def test_a_peer_that_never_connects_is_closed(settings):
    """An offer whose sender vanishes before connecting: the server frees the link after the timeout."""
    from aiortc import RTCPeerConnection

    from backend.webrtc.loopback import loopback_candidates

    srv = LiveServer(settings.with_(webrtc_connect_timeout_s=0.5)).start()
    try:
        session = httpx.post(f"{srv.url}/api/sessions").json()
        baseline = srv.server_tasks()
        pc = RTCPeerConnection()
        for t in headset_tracks():
            pc.addTransceiver(t, direction="sendonly")
        pc.createDataChannel("pipg")
        with loopback_candidates():
            await pc.setLocalDescription(await pc.createOffer())
        async with httpx.AsyncClient() as c:
            r = await c.post(
                f"{srv.url}/api/sessions/{session['id']}/webrtc/headset",
                json={"sdp": pc.localDescription.sdp, "type": "offer"},
                headers=bearer(session["headset_token"]),
            )
        assert r.status_code == 200
        await pc.close()  # gone before applying the answer
        link = srv.ctx.hub.headset(session["id"])
        assert link is not None
        await wait_until(lambda: link.closed and srv.ctx.hub.peers() == [], 10, what="the watchdog to close the link")
        assert link.close_reason == "not connected after 0.5 s"
        await _settled_tasks(srv, baseline)
    finally:
        srv.stop()


async def test_app_shutdown_closes_connected_peers(server, session):
    headset = _headset(server, session)
    await headset.connect()
    expert = ExpertClient(server.url, session["id"], session["expert_token"], loopback=True)
    try:
        await _video_frames(server, session, 2)
        await expert.connect()
        links = server.ctx.hub.peers()
        assert len(links) == 2
        await asyncio.to_thread(server.stop)  # returns only once the lifespan shutdown finished
        assert all(p.closed for p in links)
        await wait_until(lambda: headset.pc.connectionState in ("closed", "failed"), 15, what="the headset to notice")
    finally:
        await expert.close()
        await headset.close()


async def test_track_roles_from_msid(server, session):
    """Without hello, msid track ids naming the roles decide them (here: ultrasound first)."""
    us, fpv = FlatVideoTrack(**ULTRASOUND), FlatVideoTrack(**FPV)
    us._id, fpv._id = "ultrasound", "fpv"  # aiortc puts track ids into a=msid
    headset = _headset(server, session, tracks=[us, fpv])
    await headset.connect(hello=False)
    try:
        assert "a=msid:" in headset.pc.localDescription.sdp and " ultrasound\r\n" in headset.pc.localDescription.sdp
        assert headset.answer["tracks"] == ["ultrasound", "fpv"]
        info = await _video_frames(server, session, 3)
        assert (
            info["video"]["fpv"]["width"] == FPV["width"]
            and info["video"]["ultrasound"]["width"] == ULTRASOUND["width"]
        )
    finally:
        await headset.close()


# --------------------------------------------------------------------------- issue 13: bounded input, honest state


async def test_malformed_messages_leave_the_link_up(server, session, caplog):
    """Each bad message gets its own ``error`` and one log line; the link and the channel keep working."""
    headset = _headset(server, session)
    await headset.connect()
    link = server.ctx.hub.headset(session["id"])
    bad = [
        "[" * 100_000,  # over the size limit
        "[" * 50_000,  # under it, but nested beyond the parser's recursion limit
        '{"type": "camera_pose", "seq": 7, "t": 1' + "0" * 400 + ', "T_world_camera": []}',  # an int beyond float64
        '{"type": ["ack"], "seq": 8}',  # an unhashable type
        b"\xff\xfe",  # binary, not UTF-8
    ]
    try:
        with caplog.at_level(logging.INFO, logger="backend.webrtc.channel"):
            for text in bad:
                headset.channel._dc.send(text)
            errors = [(await headset.next_message("error", timeout=5))[1] for _ in bad]
        assert [e.ref for e in errors] == [None, None, 7, 8, None]
        for err, why in zip(
            errors,
            [
                f"at most {MAX_MESSAGE_BYTES} bytes",
                "nested too deeply",
                "t must be a finite number",
                "'type' must be a string",
                "UTF-8",
            ],
        ):
            assert why in err.message, (why, err.message)
        refused = [r for r in caplog.records if r.name == "backend.webrtc.channel" and "refused" in r.getMessage()]
        assert len(refused) == len(bad) and all(r.exc_info is None and len(r.getMessage()) < 400 for r in refused)

        # the same link still works both ways
        headset.channel.send(CameraPose(3.0, look_at(np.array([1.0, 0.5, 1.6]), np.zeros(3))))
        await wait_until_info(server, session, lambda i: (i["headset"]["camera_pose"] or {}).get("t") == 3.0)
        await server.acall(lambda: link.channel.request(JobProgress("j1", "fit", 0.5)))
        assert server.ctx.hub.headset(session["id"]) is link and link.state == "connected"
    finally:
        await headset.close()


async def test_an_expert_offer_while_the_headset_is_still_connecting_gets_409(server, session):
    """docs/protocol.md: 409 while no headset streams; a headset that has not connected yet streams nothing."""
    from aiortc import RTCPeerConnection

    from backend.webrtc.loopback import loopback_candidates

    pc = RTCPeerConnection()  # a headset that offers and never applies the answer: its link stays "connecting"
    for t in headset_tracks():
        pc.addTransceiver(t, direction="sendonly")
    pc.createDataChannel("pipg")
    expert = ExpertClient(server.url, session["id"], session["expert_token"], loopback=True)
    try:
        with loopback_candidates():
            await pc.setLocalDescription(await pc.createOffer())
        async with httpx.AsyncClient() as c:
            r = await c.post(
                f"{server.url}/api/sessions/{session['id']}/webrtc/headset",
                json={"sdp": pc.localDescription.sdp, "type": "offer"},
                headers=bearer(session["headset_token"]),
            )
        assert r.status_code == 200, r.text
        link = server.ctx.hub.headset(session["id"])
        await wait_until(lambda: link.state == "connecting", 5, what="the link to be connecting")
        with pytest.raises(SignallingError) as e:
            await expert.connect()
        assert e.value.status == 409 and "not connected yet (connection state 'connecting')" in e.value.detail
        assert server.ctx.hub.experts(session["id"]) == [], "the refused viewer left nothing behind"
    finally:
        await expert.close()
        await pc.close()


@pytest.fixture
def quick_heartbeat(settings, tmp_path):
    """A server whose heartbeat is five times faster than the default (0.2 s pings, lost after 1 s of silence),
    and whose registrations copy a stored result (targets to approve without running the pipeline)."""
    srv = LiveServer(
        settings.with_(heartbeat_interval_s=0.2, heartbeat_timeout_s=1.0),
        register=StoredResult(write_result(tmp_path / "result")),
    ).start()
    yield srv
    srv.stop()


async def test_a_dead_headset_is_seen_lost_at_once_and_approvals_wait_for_it(quick_heartbeat, tmp_path, rng):
    srv = quick_heartbeat
    s = await asyncio.to_thread(registered_session, srv.url, tmp_path, rng)
    dead = FreezableHeadset(srv.url, s)
    again = _headset(srv, s)
    try:
        await asyncio.to_thread(dead.connect)
        await wait_until_info(srv, s, lambda i: i["headset"]["connected"])
        link = srv.ctx.hub.headset(s["id"])
        await asyncio.sleep(0.6)  # several heartbeats answered: a live headset is not lost
        assert link.lost_at is None and not link.closed

        dead.freeze()
        t0 = time.monotonic()
        info = await wait_until_info(srv, s, lambda i: i["headset"]["connection_state"] == "lost", timeout=5)
        lost_after = time.monotonic() - t0
        assert 0.8 < lost_after < 3.0, f"lost after {lost_after:.2f} s (timeout 1 s)"
        assert not info["headset"]["connected"] and info["headset"]["lost_at"] == pytest.approx(time.time(), abs=5)
        assert link.closed and "heartbeat lost" in link.close_reason

        # an approval made now is queued, not sent into the dead link ...
        async with httpx.AsyncClient() as c:
            r = await c.post(
                f"{srv.url}/api/sessions/{s['id']}/targets/plax/approve", headers=bearer(s["expert_token"])
            )
        assert r.status_code == 200 and r.json()["sent"] == 0, r.text
        approval_id = r.json()["approval"]["approval_id"]

        # ... and delivered once the headset is back
        await again.connect()
        _, msg = await again.next_message("target_approved")
        assert msg.approval_id == approval_id
        info = await wait_until_info(srv, s, lambda i: i["headset"]["connected"])
        assert info["headset"]["connection_state"] == "connected" and info["headset"]["lost_at"] is None
    finally:
        await again.close()
        await asyncio.to_thread(dead.close)


async def test_a_busy_server_loop_does_not_count_as_a_silent_headset(quick_heartbeat):
    """The backend's own stall (here 2 s, twice the timeout) is not the headset's silence."""
    srv = quick_heartbeat
    async with httpx.AsyncClient() as c:
        s = (await c.post(f"{srv.url}/api/sessions")).json()
    headset = _headset(srv, s)
    await headset.connect()
    try:
        link = srv.ctx.hub.headset(s["id"])
        await asyncio.to_thread(srv.call, time.sleep, 2.0)  # blocks the server's event loop
        await asyncio.sleep(0.5)
        assert link.lost_at is None and not link.closed and srv.ctx.hub.headset(s["id"]) is link
    finally:
        await headset.close()
