"""The whole flow with the real registration pipeline, a real server and real aiortc peers (slow).

One module-scoped server registers two simulated patients in two sessions at the same
time: A (supine, preset ``all``) with a headset connected throughout, streaming the
simulator's first-person and ultrasound video, and B (left lateral, preset ``paper``)
without one. The tests then play the expert on those registrations: approvals reach
the headset and are acknowledged, proposed and rejected targets never do, adjusted
approvals replace earlier ones, everything is audited, the result files are served,
and, last, a server restart keeps it all and re-sends what the headset must know.
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass

import httpx
import numpy as np
import pytest
import pytest_asyncio
from scipy.spatial.transform import Rotation

from backend.headset_sim import FirstPersonPath, SimVideoTrack, UltrasoundSimulator
from backend.settings import Settings
from backend.webrtc.client import ExpertClient, HeadsetClient
from backend.webrtc.messages import CaptureReady, JobProgress, RegistrationReady, TargetApproved, TargetWithdrawn
from pipeline.geometry import make_transform
from pipeline.guidance import planes_for
from pipeline.registration import load_result
from pipeline.spec import RESULT_FILES
from pipeline.synthetic.generate import preset, synthesize
from tests.backend.support import LiveServer, bearer, finished_job, headset_tracks, simulated_zip, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.asyncio(loop_scope="module")]

PIPELINE_STAGES = {"priors", "icp", "prior_fit", "segmentation", "fitting", "anatomy", "guidance", "done"}
SERVICE_STAGES = {"queued", "starting", "load_capture", "saving"}


@dataclass
class Flow:
    server: LiveServer
    a: dict  # session A (POST /api/sessions answer) ...
    b: dict  # ... and B
    jobs: dict[str, dict]  # "a", "b": the finished registration jobs
    headset: HeadsetClient  # A's headset, connected from before the upload
    during_registration: list  # what A's headset received until both registrations were done
    received: list  # everything A's headset receives, for the whole module

    @property
    def url(self) -> str:
        return self.server.url


async def _req(method: str, url: str, token: str | None = None, **kw) -> httpx.Response:
    headers = {**(bearer(token) if token else {}), **kw.pop("headers", {})}
    async with httpx.AsyncClient(timeout=60) as c:
        return await c.request(method, url, headers=headers, **kw)


async def _upload(url: str, session: dict, body: bytes) -> str:
    r = await _req(
        "POST",
        f"{url}/api/sessions/{session['id']}/captures",
        session["headset_token"],
        content=body,
        headers={"content-type": "application/zip"},
    )
    assert r.status_code == 201, r.text
    return r.json()["capture_id"]


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def flow(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("flow")
    case_a = await asyncio.to_thread(synthesize, preset("small", seed=21))
    case_b = await asyncio.to_thread(synthesize, preset("small", seed=22, posture="left_lateral"))
    settings = Settings(data_dir=tmp / "data", webrtc_loopback=True, webrtc_connect_timeout_s=30.0, ack_timeout_s=5.0)
    server = LiveServer(settings).start()  # the real pipeline.registration.register
    path = FirstPersonPath(case_a.scene, case_a.true_poses, n_frames=8)
    path.start()
    tracks = [SimVideoTrack(path.frame), SimVideoTrack(UltrasoundSimulator().frame)]
    headset = None
    try:
        a = (await _req("POST", f"{server.url}/api/sessions", json={"label": "A"})).json()
        b = (await _req("POST", f"{server.url}/api/sessions", json={"label": "B"})).json()
        headset = HeadsetClient(server.url, a["id"], a["headset_token"], tracks, loopback=True)
        received: list = []
        headset.channel.add_handler(lambda seq, m: received.append(m))
        await headset.connect()
        cid_a = await _upload(server.url, a, simulated_zip(case_a, tmp, "a.zip"))
        await _upload(server.url, b, simulated_zip(case_b, tmp, "b.zip"))
        await headset.channel.request(CaptureReady(cid_a))
        ja = await _req(
            "POST", f"{server.url}/api/sessions/{a['id']}/registrations", a["headset_token"], json={"preset": "all"}
        )
        jb = await _req("POST", f"{server.url}/api/sessions/{b['id']}/registrations", b["expert_token"])
        assert ja.status_code == jb.status_code == 202, (ja.text, jb.text)
        job_a, job_b = await asyncio.gather(
            finished_job(server.url, ja.json()["job_id"], a["expert_token"]),
            finished_job(server.url, jb.json()["job_id"], b["expert_token"]),
        )
        await wait_until(lambda: any(isinstance(m, RegistrationReady) for m in received), 10, what="registration_ready")
        yield Flow(server, a, b, {"a": job_a, "b": job_b}, headset, list(received), received)
    finally:
        if headset is not None:
            await headset.close()
        await asyncio.to_thread(path.stop)
        await asyncio.to_thread(server.stop)


def _registration_id(flow: Flow, key: str) -> str:
    return flow.jobs[key]["result"]["registration_id"]


async def _targets(flow: Flow, session: dict, role: str = "expert", **params) -> dict:
    r = await _req("GET", f"{flow.url}/api/sessions/{session['id']}/targets", session[f"{role}_token"], params=params)
    assert r.status_code == 200, r.text
    return r.json()


async def _target(flow: Flow, session: dict, plane: str) -> dict:
    return next(t for t in (await _targets(flow, session))["targets"] if t["plane"] == plane)


async def _decide(
    flow: Flow, session: dict, plane: str, verb: str, body: dict | None = None, expect: int = 200
) -> dict:
    r = await _req(
        "POST", f"{flow.url}/api/sessions/{session['id']}/targets/{plane}/{verb}", session["expert_token"], json=body
    )
    assert r.status_code == expect, r.text
    return r.json()


async def _target_message(headset: HeadsetClient, predicate, timeout: float = 15.0):
    """The next target_approved/target_withdrawn for which ``predicate(msg)`` holds (others are skipped)."""

    async def find():
        while True:
            _, msg = await headset.inbox.get()
            if isinstance(msg, (TargetApproved, TargetWithdrawn)) and predicate(msg):
                return msg

    return await asyncio.wait_for(find(), timeout)


async def _audit(flow: Flow, session: dict) -> list[dict]:
    r = await _req("GET", f"{flow.url}/api/sessions/{session['id']}/audit", session["expert_token"])
    assert r.status_code == 200, r.text
    return r.json()["entries"]


def _adjusted(T, dx: float, degrees: float = 0.0) -> np.ndarray:
    """``T`` moved ``dx`` metres along the probe's x (along the skin) and turned about its beam axis."""
    R = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
    return np.asarray(T) @ make_transform(R, [dx, 0.0, 0.0])


# --------------------------------------------------------------------------- registration


async def test_two_sessions_register_at_once(flow):
    ja, jb = flow.jobs["a"], flow.jobs["b"]
    assert ja["state"] == jb["state"] == "done", (ja, jb)
    assert ja["started_at"] < jb["finished_at"] and jb["started_at"] < ja["finished_at"], "the two ran at the same time"
    for session, job, preset_name in ((flow.a, ja, "all"), (flow.b, jb, "paper")):
        info = (await _req("GET", f"{flow.url}/api/sessions/{session['id']}", session["expert_token"])).json()
        (reg,) = info["registrations"]
        assert reg["id"] == job["result"]["registration_id"] and reg["job_id"] == job["job_id"]
        assert reg["capture_id"] == info["captures"][0]["id"] == job["params"]["capture_id"]
        assert job["params"]["preset"] == preset_name
        summary = reg["summary"]
        assert summary["simulation"] is True and summary["body_model"] == "anny"
        assert {"prior_fit", "fitting", "guidance"} <= set(summary["timings_s"]) and summary["total_s"] > 0
        assert set(summary["residuals_m"]) >= {"mean", "median"}
        targets = await _targets(flow, session)
        assert targets["registration_id"] == reg["id"]
        planes = [t["plane"] for t in targets["targets"]]
        # the preset option reached the pipeline: the planes it offers in the fitted posture
        assert planes == list(planes_for(summary["posture"], preset_name)) == summary["planes"]
        assert job["result"]["targets"] == len(planes)
        assert all(t["state"] == "proposed" and t["approval"] is None for t in targets["targets"])


async def test_progress_and_registration_ready_reached_only_this_sessions_headset(flow):
    progress = [m for m in flow.during_registration if isinstance(m, JobProgress)]
    assert {m.job_id for m in progress} == {flow.jobs["a"]["job_id"]}, "B's job is not shown on A's headset"
    stages = {m.stage for m in progress}
    assert {"prior_fit", "fitting", "guidance"} <= stages <= PIPELINE_STAGES | SERVICE_STAGES
    fractions = [m.fraction for m in progress]
    assert fractions == sorted(fractions) and len(set(fractions)) > 10, "one progress bar that never goes back"
    assert progress[-1].state == "done" and progress[-1].fraction == 1.0
    ready = [m.registration_id for m in flow.during_registration if isinstance(m, RegistrationReady)]
    assert ready == [_registration_id(flow, "a")]
    assert not any(isinstance(m, (TargetApproved, TargetWithdrawn)) for m in flow.during_registration)


async def test_expert_viewer_receives_both_simulated_tracks(flow):
    expert = ExpertClient(flow.url, flow.a["id"], flow.a["expert_token"], loopback=True)
    await expert.connect()
    try:
        assert expert.answer["tracks"] == ["fpv", "ultrasound"]
        for role in ("fpv", "ultrasound"):
            await wait_until(lambda role=role: expert.consumers[role].frames >= 5, 30, what=f"relayed {role} frames")
        fpv, us = expert.consumers["fpv"].latest_image(), expert.consumers["ultrasound"].latest_image()
        assert fpv.shape == us.shape == (240, 320, 3)
        assert fpv.std() > 10, "first-person frames show the rendered scene, not a flat image"
        assert us[-30:, :30].mean() < 10, "outside the ultrasound sector the image is black"
        assert us[40:70, 140:180].mean() > 20, "inside it, echoes"
        info = (await _req("GET", f"{flow.url}/api/sessions/{flow.a['id']}", flow.a["expert_token"])).json()
        assert info["headset"]["experts"] == 1
        assert all(info["video"][r]["fps"] > 0 and info["video"][r]["width"] == 320 for r in ("fpv", "ultrasound"))
    finally:
        await expert.close()


# --------------------------------------------------------------------------- approvals


async def test_an_approval_reaches_the_headset_and_its_ack_is_recorded(flow):
    proposed = await _target(flow, flow.a, "plax")
    out = await _decide(flow, flow.a, "plax", "approve")
    a = out["approval"]
    assert out["created"] and out["sent"] == 1 and out["superseded"] is None
    assert not a["adjusted"] and a["decided_by"] == "expert" and a["registration_id"] == _registration_id(flow, "a")
    assert np.allclose(a["T_world_probe"], proposed["T_world_probe"], rtol=0, atol=1e-12)

    msg = await _target_message(flow.headset, lambda m: m.approval_id == a["approval_id"])
    assert isinstance(msg, TargetApproved) and msg.plane == "plax" and msg.registration_id == a["registration_id"]
    assert np.allclose(msg.T_world_probe, proposed["T_world_probe"], rtol=0, atol=1e-12)

    async def acked():
        return (await _target(flow, flow.a, "plax"))["approval"]["acked_at"]

    deadline = asyncio.get_running_loop().time() + 10
    while (at := await acked()) is None:
        assert asyncio.get_running_loop().time() < deadline, "the server never recorded the headset's ack"
        await asyncio.sleep(0.05)
    assert at >= a["decided_at"]
    target = await _target(flow, flow.a, "plax")
    assert target["state"] == "approved" and target["approval"]["active"]


async def test_proposed_and_rejected_targets_never_reach_the_headset(flow):
    out = await _decide(flow, flow.a, "psax", "reject", {"reason": "rib shadow"})
    assert out["changed"] and out["withdrawn"] is None and out["sent"] == 0
    assert out["target"]["state"] == "rejected" and out["target"]["reason"] == "rib shadow"
    assert (await _decide(flow, flow.a, "psax", "reject"))["changed"] is False, "rejecting again changes nothing"

    approved = (await _decide(flow, flow.a, "lung_r_ant_upper", "approve"))["approval"]["approval_id"]
    await _target_message(flow.headset, lambda m: isinstance(m, TargetApproved) and m.approval_id == approved)
    out = await _decide(flow, flow.a, "lung_r_ant_upper", "reject", {"reason": "not reachable"})
    assert out["withdrawn"]["approval_id"] == approved and out["sent"] == 1
    msg = await _target_message(flow.headset, lambda m: m.approval_id == approved)
    assert isinstance(msg, TargetWithdrawn) and msg.plane == "lung_r_ant_upper"

    await asyncio.sleep(1.0)  # let anything else that might come arrive
    audit = await _audit(flow, flow.a)
    approvals = {e["details"]["approval_id"]: e for e in audit if e["action"] == "approve"}
    sent = [m for m in flow.received if isinstance(m, TargetApproved)]
    assert sent, "the headset did receive approved targets"
    for m in sent:  # every pose the headset ever got is an approval, with exactly the approved pose
        assert m.approval_id in approvals and m.plane == approvals[m.approval_id]["plane"]
        assert np.allclose(m.T_world_probe, approvals[m.approval_id]["details"]["T_world_probe"], rtol=0, atol=1e-12)
    never_approved = {t["plane"] for t in (await _targets(flow, flow.a))["targets"]} - {
        e["plane"] for e in approvals.values()
    }
    assert "psax" in never_approved and not never_approved & {m.plane for m in sent}
    states = {t["plane"]: t["state"] for t in (await _targets(flow, flow.a))["targets"]}
    assert states["psax"] == states["lung_r_ant_upper"] == "rejected"


async def test_an_adjusted_approval_replaces_the_previous_one_and_repeats_change_nothing(flow):
    proposed = np.asarray((await _target(flow, flow.a, "a4c"))["T_world_probe"])
    first = (await _decide(flow, flow.a, "a4c", "approve"))["approval"]["approval_id"]
    await _target_message(flow.headset, lambda m: m.approval_id == first)

    T = _adjusted(proposed, 0.02, degrees=5.0)
    out = await _decide(flow, flow.a, "a4c", "approve", {"T_world_probe": T.tolist()})
    second = out["approval"]["approval_id"]
    assert (
        out["created"]
        and out["approval"]["adjusted"]
        and out["superseded"]["approval_id"] == first
        and out["sent"] == 2
    )
    m1 = await _target_message(flow.headset, lambda m: m.plane == "a4c")
    m2 = await _target_message(flow.headset, lambda m: m.plane == "a4c")
    assert isinstance(m1, TargetWithdrawn) and m1.approval_id == first, "the old approval is withdrawn first"
    assert isinstance(m2, TargetApproved) and m2.approval_id == second
    assert np.allclose(m2.T_world_probe, T, rtol=0, atol=1e-12)

    again = await _decide(flow, flow.a, "a4c", "approve", {"T_world_probe": T.tolist()})
    assert not again["created"] and again["approval"]["approval_id"] == second and again["sent"] == 0
    n = sum(1 for m in flow.received if getattr(m, "plane", None) == "a4c")
    await asyncio.sleep(1.0)
    n_after = sum(1 for m in flow.received if getattr(m, "plane", None) == "a4c")
    assert n_after == n == 3, "one message per change, none for the repeat"
    audit = await _audit(flow, flow.a)
    assert [e["action"] for e in audit if e["plane"] == "a4c" and e["action"] == "approve"] == ["approve"] * 2

    target = await _target(flow, flow.a, "a4c")
    assert np.allclose(target["T_world_probe"], proposed) and np.allclose(target["approval"]["T_world_probe"], T)
    assert target["approval"]["adjusted"]


async def test_invalid_adjustments_are_refused_and_change_nothing(flow):
    b = flow.b
    proposed = np.asarray((await _target(flow, b, "plax"))["T_world_probe"])
    before = await _audit(flow, b)
    scaled = proposed.copy()
    scaled[:3, :3] *= 1.1
    mirrored = proposed @ np.diag([-1.0, 1, 1, 1])  # a left-handed (unconverted Unity) pose
    bottom = proposed.copy()
    bottom[3] = [0, 0, 0.5, 1]
    for body, reason in [
        ({"T_world_probe": scaled.tolist()}, "proper rotation"),
        ({"T_world_probe": mirrored.tolist()}, "proper rotation"),
        ({"T_world_probe": bottom.tolist()}, "last row"),
        ({"T_world_probe": proposed[:3].tolist()}, "4x4"),
        ({"T_world_probe": [[float("nan")] * 4] * 4}, None),
        ({"pose": proposed.tolist()}, None),
    ]:
        r = await _req(
            "POST",
            f"{flow.url}/api/sessions/{b['id']}/targets/plax/approve",
            b["expert_token"],
            content=json.dumps(body),
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 422, (body, r.text)
        if reason:
            assert reason in r.text, r.text
    far = await _decide(flow, b, "plax", "approve", {"T_world_probe": _adjusted(proposed, 0.06).tolist()}, expect=422)
    assert "6.0 cm from the proposed" in far["detail"] and "at most 5 cm" in far["detail"]
    missing = await _decide(flow, b, "heart", "approve", expect=404)
    assert "no target for plane 'heart'" in missing["detail"] and "plax" in missing["detail"]
    other = await _decide(flow, b, "plax", "approve", {"registration_id": _registration_id(flow, "a")}, expect=404)
    assert "no registration" in other["detail"], "another session's registration is not visible"
    assert await _audit(flow, b) == before, "nothing refused was stored or audited"
    assert (await _target(flow, b, "plax"))["state"] == "proposed"

    near = await _decide(flow, b, "plax", "approve", {"T_world_probe": _adjusted(proposed, 0.045).tolist()})
    assert near["created"] and near["approval"]["adjusted"] and near["sent"] == 0, "4.5 cm is allowed; B has no headset"


async def test_targets_as_the_headset_sees_them(flow):
    expert = await _targets(flow, flow.a)
    headset = await _targets(flow, flow.a, role="headset")
    assert [(t["plane"], t["state"]) for t in headset["targets"]] == [
        (t["plane"], t["state"]) for t in expert["targets"]
    ]
    for t in headset["targets"]:
        assert t["T_world_probe"] is t["position"] is t["wxyz"] is None, "the headset never sees an unapproved pose"
    assert any(t["approval"] for t in headset["targets"]), "approved targets carry the approved pose"
    for t in expert["targets"]:
        T = np.asarray(t["T_world_probe"])
        assert np.allclose(T[:3, 3], t["position"], atol=1e-6) and t["landmark"] and t["on_surface"] is not None
        w, x, y, z = t["wxyz"]
        assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), T[:3, :3], atol=1e-5)
    # the pipeline's own check of the fit, the same for both roles and in the job's result
    assert headset["quality"] == expert["quality"] == flow.jobs["a"]["result"]["quality"]
    assert isinstance(expert["quality"]["ok"], bool) and isinstance(expert["quality"]["reasons"], list)
    same = await _targets(flow, flow.a, registration_id=_registration_id(flow, "a"))
    assert same == expert
    r = await _req(
        "GET",
        f"{flow.url}/api/sessions/{flow.a['id']}/targets",
        flow.a["expert_token"],
        params={"registration_id": _registration_id(flow, "b")},
    )
    assert r.status_code == 404
    fresh = (await _req("POST", f"{flow.url}/api/sessions")).json()
    assert await _targets(flow, fresh) == {
        "registration_id": None,
        "capture_id": None,
        "created_at": None,
        "quality": None,
        "targets": [],
    }
    assert (await _decide(flow, fresh, "plax", "approve", expect=404))["detail"].startswith(
        "this session has no registration"
    )


async def test_the_audit_log_records_every_decision(flow):
    r = await _req("GET", f"{flow.url}/api/sessions/{flow.a['id']}/audit", flow.a["headset_token"])
    assert r.status_code == 403
    audit = await _audit(flow, flow.a)
    assert [e["id"] for e in audit] == sorted(e["id"] for e in audit)
    assert [e["time"] for e in audit] == sorted(e["time"] for e in audit)
    actions = [e["action"] for e in audit]
    assert actions[:3] == ["session_created", "capture_uploaded", "registration_stored"]
    assert {"approve", "reject", "approval_acked", "withdrawal_acked"} <= set(actions)
    rid = _registration_id(flow, "a")
    for e in audit:
        if e["action"] in ("approve", "reject"):
            assert e["actor"] == "expert" and e["registration_id"] == rid and e["plane"]
            assert np.asarray(e["details"]["T_world_probe"]).shape == (4, 4)
        if e["action"] in ("approval_acked", "withdrawal_acked"):
            assert e["actor"] == "headset" and e["details"]["approval_id"]
    reject = next(e for e in audit if e["action"] == "reject" and e["plane"] == "psax")
    proposed = await _target(flow, flow.a, "psax")
    assert reject["details"]["reason"] == "rib shadow"
    assert np.allclose(reject["details"]["T_world_probe"], proposed["T_world_probe"])
    adjusted = [e for e in audit if e["action"] == "approve" and e["details"]["adjusted"]]
    assert adjusted and all(e["details"]["supersedes"] for e in adjusted)
    acked = {e["details"]["approval_id"] for e in audit if e["action"] == "approval_acked"}
    assert (await _target(flow, flow.a, "plax"))["approval"]["approval_id"] in acked


async def test_registration_result_files(flow, tmp_path):
    b, rid = flow.b, _registration_id(flow, "b")
    base = f"{flow.url}/api/sessions/{b['id']}/registrations/{rid}/files"
    for name in RESULT_FILES:
        r = await _req("GET", f"{base}/{name}", b["expert_token"])
        assert r.status_code == 200, (name, r.text)
        (tmp_path / name).write_bytes(r.content)
    assert json.loads((tmp_path / "result.json").read_text())["format"] == "pipg-registration"
    result = load_result(tmp_path)
    served = (await _targets(flow, b))["targets"]
    assert [t.plane for t in result.targets] == [t["plane"] for t in served]
    for t, s in zip(result.targets, served):
        assert np.allclose(t.T_world_probe, s["T_world_probe"], atol=1e-9)
    r = await _req("GET", f"{base}/mesh.ply", b["headset_token"])
    assert r.status_code == 200 and r.content == (tmp_path / "mesh.ply").read_bytes()
    r = await _req("GET", f"{base}/targets.json", b["headset_token"])
    assert r.status_code == 403 and "unapproved" in r.json()["detail"]
    for name in ("pipg.sqlite3", "result.json.bak", "..%2F..%2Fpipg.sqlite3"):
        assert (await _req("GET", f"{base}/{name}", b["expert_token"])).status_code == 404, name
    r = await _req(
        "GET",
        f"{flow.url}/api/sessions/{b['id']}/registrations/{_registration_id(flow, 'a')}/files/result.json",
        b["expert_token"],
    )
    assert r.status_code == 404, "another session's registration"


async def test_cancelling_a_running_registration_stores_nothing(flow):
    b = flow.b
    r = await _req(
        "POST", f"{flow.url}/api/sessions/{b['id']}/registrations", b["expert_token"], json={"mode": "icp_only"}
    )
    job_id = r.json()["job_id"]
    deadline = asyncio.get_running_loop().time() + 120
    while (job := (await _req("GET", f"{flow.url}/api/jobs/{job_id}", b["expert_token"])).json())[
        "stage"
    ] not in PIPELINE_STAGES:
        assert job["state"] in ("queued", "running") and asyncio.get_running_loop().time() < deadline, job
        await asyncio.sleep(0.05)
    await _req("POST", f"{flow.url}/api/jobs/{job_id}/cancel", b["expert_token"])
    job = await finished_job(flow.url, job_id, b["expert_token"], timeout=60)
    assert job["state"] == "cancelled" and job["result"] is None, job
    assert (await _targets(flow, b))["registration_id"] == _registration_id(flow, "b"), "no new registration"
    assert [x.id for x in flow.server.ctx.storage.list_registrations(b["id"])] == [_registration_id(flow, "b")]
    assert list(flow.server.ctx.storage.tmp_dir.iterdir()) == [], "nothing staged is left behind"


# --------------------------------------------------------------------------- restart (last: it restarts the server)


async def test_a_restart_keeps_everything_and_the_headset_is_resent_what_it_must_know(flow):
    a, srv = flow.a, flow.server
    shown = (await _decide(flow, a, "ssn", "approve"))["approval"]["approval_id"]
    await _target_message(flow.headset, lambda m: m.approval_id == shown)
    await wait_until(lambda: srv.ctx.storage.get_approval(shown).acked_at is not None, 10, what="the ack of ssn")
    await flow.headset.close()
    await wait_until(lambda: srv.ctx.hub.headset(a["id"]) is None, 15, what="the server to drop the headset")
    await wait_until(
        lambda: srv.call(lambda: len(srv.ctx.approvals._tasks)) == 0, 10, what="no ack is awaited any more"
    )
    # decided while the headset is away: nothing can be sent now
    out = await _decide(flow, a, "ssn", "reject", {"reason": "changed my mind"})
    assert out["withdrawn"]["approval_id"] == shown and out["sent"] == 0
    pending = await _decide(flow, a, "sc_ivc", "approve")
    assert pending["sent"] == 0 and pending["approval"]["acked_at"] is None

    async def state(session):
        info = (await _req("GET", f"{flow.url}/api/sessions/{session['id']}", session["expert_token"])).json()
        return (
            {k: info[k] for k in ("id", "created_at", "label", "captures", "jobs", "registrations")},
            await _targets(flow, session),
            await _audit(flow, session),
        )

    before = [await state(s) for s in (flow.a, flow.b)]
    await asyncio.to_thread(srv.stop)
    await asyncio.to_thread(srv.start)
    after = [await state(s) for s in (flow.a, flow.b)]
    assert after == before, "sessions, registrations, targets, approvals and the audit log survive"

    headset = HeadsetClient(flow.url, a["id"], a["headset_token"], headset_tracks(), loopback=True)
    await headset.connect()
    try:
        active = {t["approval"]["approval_id"]: t["plane"] for t in after[0][1]["targets"] if t["approval"]}
        assert pending["approval"]["approval_id"] in active and shown not in active
        got = []
        while not {m.approval_id for m in got if isinstance(m, TargetApproved)} >= set(active):
            got.append(await _target_message(headset, lambda m: True))
        assert isinstance(got[0], TargetWithdrawn) and got[0].approval_id == shown, "the missed withdrawal comes first"
        assert {(m.approval_id, m.plane) for m in got if isinstance(m, TargetApproved)} == set(active.items())
        storage = srv.ctx.storage
        await wait_until(
            lambda: storage.get_approval(pending["approval"]["approval_id"]).acked_at is not None,
            10,
            what="the ack of the approval made while the headset was away",
        )
        await wait_until(
            lambda: storage.get_approval(shown).withdrawal_acked_at is not None, 10, what="the withdrawal's ack"
        )
    finally:
        await headset.close()
