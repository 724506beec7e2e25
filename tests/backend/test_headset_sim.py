"""The reference headset (``pipg headset-sim``): its video sources, in-process runs, and end to end
as a subprocess against a ``pipg serve`` subprocess."""

from __future__ import annotations

import argparse
import asyncio
import math
import re
import signal
import subprocess
import time

import httpx
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from backend.commands import headset_sim as command
from backend.headset_sim import (
    FirstPersonPath,
    HeadsetSimConfig,
    UltrasoundSimulator,
    describe_target,
    run_headset,
    wxyz,
)
from backend.webrtc.client import ExpertClient
from backend.webrtc.messages import TargetApproved
from pipeline.errors import PipgError
from pipeline.geometry import make_transform
from tests.backend.subprocesses import free_port, launcher, start, start_serve
from tests.backend.support import LiveServer, bearer, wait_until

LAUNCH = launcher("serve", "headset_sim")


# --------------------------------------------------------------------------- pieces (fast)


def test_ultrasound_frames_look_like_a_sector_scan():
    us = UltrasoundSimulator(320, 240, heart_rate_bpm=60.0, seed=1)
    frame = us.frame(0.0)
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    gray = frame[..., 0].astype(float)
    outside = ~us.inside
    outside[:40, :150] = False  # the label
    outside[:, 160:] = False  # depth ticks beside the sector's right edge
    assert gray[outside].max() == 0, "nothing outside the sector"
    assert gray[us.inside].mean() > 40, "echoes inside"
    assert (frame[:30, :120, 0] > 200).any() and (frame[:30, :120, 2] < 60).any(), "a yellow SIMULATION label"
    # the chamber is anechoic and beats: its area follows the scale squared (1 Hz beat: max at 0.25 s, min at 0.75 s)
    dark = {t: np.sum(us.echogenicity(t)[us.inside] < 0.06) for t in (0.25, 0.75)}
    expected = (us.chamber_scale(0.25) / us.chamber_scale(0.75)) ** 2
    assert us.chamber_scale(0.25) == pytest.approx(1.12) and dark[0.25] / dark[0.75] == pytest.approx(expected, rel=0.1)
    assert not np.array_equal(us.frame(0.0), us.frame(0.3)), "it moves"


def test_wxyz_and_target_description():
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    assert np.allclose(wxyz(R), [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    turned = Rotation.from_euler("z", 270, degrees=True).as_matrix()
    assert np.allclose(wxyz(turned), [math.cos(math.pi / 4), 0, 0, -math.sin(math.pi / 4)]), "w is never negative"
    msg = TargetApproved("plax", make_transform(R, [0.5, -0.0283, 0.839]), "a1", "r1")
    assert (
        describe_target(msg)
        == "plax: position (500.0, -28.3, 839.0) mm, wxyz (0.7071, 0.0000, 0.0000, 0.7071), approval a1"
    )


def test_config_and_arguments():
    with pytest.raises(PipgError, match="--session and --token"):
        HeadsetSimConfig("http://x")
    with pytest.raises(PipgError, match="at least 1"):
        HeadsetSimConfig("http://x", create=True, exit_after_approvals=0)
    p = argparse.ArgumentParser()
    command.register(p.add_subparsers())
    a = p.parse_args(
        ["headset-sim", "--create", "--loopback", "--preset", "small", "--exit-after-approvals", "2", "--no-register"]
    )
    assert (a.server, a.create, a.loopback, a.preset, a.exit_after_approvals, a.no_register, a.posture) == (
        "http://127.0.0.1:8000",
        True,
        True,
        "small",
        2,
        True,
        "supine",
    )
    with pytest.raises(SystemExit):
        p.parse_args(["headset-sim", "--posture", "kneeling"])


# --------------------------------------------------------------------------- with a simulated case (slow)


@pytest.fixture(scope="module")
def case():
    from pipeline.synthetic.generate import preset, synthesize

    return synthesize(preset("small", seed=31))


@pytest.mark.slow
def test_first_person_path_follows_the_capture_poses(case):
    path = FirstPersonPath(case.scene, case.true_poses, 160, 120, n_frames=15, seconds=3.0)
    assert np.allclose(path.poses[0], case.true_poses[0]) and np.allclose(path.poses[-1], case.true_poses[-1])
    for T in path.poses:
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0
    assert [path.index(t) for t in (0.0, 1.5, 3.0, 4.5, 6.0)] == [0, 7, 14, 7, 0], "back and forth"
    first = path.frame(0.0)
    path.start()
    try:
        asyncio.run(wait_until(lambda: path.rendered == 15, 60, what="the frames to render"))
    finally:
        path.stop()
    frame = path.frame(1.5)
    assert frame.shape == (120, 160, 3) and not np.array_equal(frame, first), "rendered frames replace the placeholder"
    assert frame[40:].std() > 10, "a rendered scene"


@pytest.mark.slow
async def test_run_headset_in_process_streams_uploads_and_stops_cleanly_when_cancelled(settings, case):
    """Without a registration: video, camera poses and the upload; then cancellation (what Ctrl-C does).

    The server's heartbeat is fast (lost after 1 s of silence) and the simulator sends one camera pose
    only: the acks of the pings alone keep the link.
    """
    srv = LiveServer(settings.with_(heartbeat_interval_s=0.2, heartbeat_timeout_s=1.0)).start()
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        lines: list[str] = []
        config = HeadsetSimConfig(
            srv.url, s["id"], s["headset_token"], loopback=True, request_registration=False, pose_interval_s=60.0
        )
        baseline = len(asyncio.all_tasks())
        task = asyncio.create_task(run_headset(config, case=case, out=lines.append))

        async def info():
            async with httpx.AsyncClient() as c:
                return (await c.get(f"{srv.url}/api/sessions/{s['id']}", headers=bearer(s["expert_token"]))).json()

        deadline = time.monotonic() + 60

        def ready(i):
            # The headset prints its line after the upload's response, which can come after the server lists
            # the capture.
            uploaded = "waiting for the expert to start the registration" in lines
            return (
                uploaded
                and i["captures"]
                and i["headset"]["camera_pose"]
                and i["video"].get("ultrasound", {}).get("frames")
            )

        while not ready(i := await info()):
            assert not task.done(), task.exception() if task.done() else None
            assert time.monotonic() < deadline, i
            await asyncio.sleep(0.2)
        assert i["headset"]["client"] == "pipg-headset-sim" and i["headset"]["tracks"] == ["fpv", "ultrasound"]
        assert i["captures"][0]["simulation"] is True and i["captures"][0]["n_views"] == len(case.capture.views)
        assert i["jobs"] == [], "--no-register: the headset does not start the registration"
        assert "waiting for the expert to start the registration" in lines
        link = srv.ctx.hub.headset(s["id"])
        expert = ExpertClient(srv.url, s["id"], s["expert_token"], loopback=True)
        await expert.connect()
        try:
            await wait_until(lambda: all(c.frames >= 3 for c in expert.consumers.values()), 30, what="relayed frames")
            assert expert.consumers["ultrasound"].latest_image().shape == (240, 320, 3)
        finally:
            await expert.close()
        await asyncio.sleep(1.5)  # longer than the heartbeat's timeout, with nothing else to hear from the headset
        assert srv.ctx.hub.headset(s["id"]) is link and link.lost_at is None, "the heartbeat was answered"

        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert lines[-1] == "headset link closed"
        await wait_until(lambda: srv.ctx.hub.peers() == [], 15, what="the server to drop the headset")
        await wait_until(lambda: len(asyncio.all_tasks()) <= baseline, 10, what="the simulator's tasks to end")
    finally:
        await asyncio.to_thread(srv.stop)


# --------------------------------------------------------------------------- subprocesses (slow)


@pytest.mark.slow
def test_headset_sim_end_to_end_against_pipg_serve(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    serve = start_serve(LAUNCH, tmp_path / "data", port, timeout=60)
    sim = None
    try:
        sim = start(
            LAUNCH,
            "headset-sim",
            "--server",
            url,
            "--create",
            "--loopback",
            "--preset",
            "small",
            "--seed",
            "32",
            "--exit-after-approvals",
            "1",
            "--fps",
            "5",
        )
        out: list[str] = []
        session = expert = None
        deadline = time.monotonic() + 300
        while True:  # read the simulator's lines until its registration is ready
            line = sim.stdout.readline()
            assert line or sim.poll() is None, f"headset-sim ended early: {''.join(out)}{sim.stderr.read()[-3000:]}"
            out.append(line)
            if m := re.match(r"session: (\w+)", line):
                session = m.group(1)
            if m := re.match(r"expert_token: (\S+)", line):
                expert = m.group(1)
            if line.startswith("registration ready:"):
                break
            assert time.monotonic() < deadline, "".join(out)
        info = httpx.get(f"{url}/api/sessions/{session}", headers=bearer(expert)).json()
        assert info["headset"]["connected"] and info["headset"]["client"] == "pipg-headset-sim"
        assert all(info["video"][r]["frames"] > 0 for r in ("fpv", "ultrasound"))
        assert info["headset"]["camera_pose"] is not None
        assert (
            info["jobs"][0]["state"] == "done" and info["jobs"][0]["params"]["capture_id"] == info["captures"][0]["id"]
        )
        audit = httpx.get(f"{url}/api/sessions/{session}/audit", headers=bearer(expert)).json()
        stored = next(e for e in audit["entries"] if e["action"] == "registration_stored")
        assert stored["details"]["client"] == "pipg-headset-sim", "the audit log names the program that asked"

        r = httpx.post(f"{url}/api/sessions/{session}/targets/plax/approve", headers=bearer(expert))
        assert r.status_code == 200, r.text
        approval = r.json()["approval"]
        rest, err = sim.communicate(timeout=60)
        assert sim.returncode == 0, err[-3000:]
        text = "".join(out) + rest
        T = np.asarray(approval["T_world_probe"])
        p, q = T[:3, 3] * 1000, wxyz(T[:3, :3])
        expected = (
            f"APPROVED plax: position ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm, "
            f"wxyz ({q[0]:.4f}, {q[1]:.4f}, {q[2]:.4f}, {q[3]:.4f}), approval {approval['approval_id']}"
        )
        assert expected in text, text
        assert "job " in text and "fitting" in text, "it showed the job's progress"
        assert text.rstrip().endswith("done: 1 approved target(s) received and acknowledged")
        targets = httpx.get(f"{url}/api/sessions/{session}/targets", headers=bearer(expert)).json()
        plax = next(t for t in targets["targets"] if t["plane"] == "plax")
        assert plax["approval"]["acked_at"] is not None, "the simulator's ack reached the server before it closed"
        deadline = time.monotonic() + 15
        while httpx.get(f"{url}/api/sessions/{session}", headers=bearer(expert)).json()["headset"]["connected"]:
            assert time.monotonic() < deadline, "the server did not notice the simulator closing its peer"
            time.sleep(0.1)
    finally:
        if sim is not None and sim.poll() is None:
            sim.kill()
            sim.communicate()
        serve.send_signal(signal.SIGINT)
        try:
            serve.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            serve.kill()
            serve.communicate()
    assert serve.returncode == 0
