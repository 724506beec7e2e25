"""A server restart (a new app on the same data directory) loses nothing."""

import threading
import time

import httpx
import numpy as np

from backend.storage import INTERRUPTED_MESSAGE
from tests.backend.support import LiveServer, bearer, capture_zip


def test_restart_keeps_sessions_captures_jobs_registrations_and_approvals(settings, tmp_path, rng):
    srv = LiveServer(settings).start()
    s = httpx.post(f"{srv.url}/api/sessions", json={"label": "ward 5"}).json()
    h, e = bearer(s["headset_token"]), bearer(s["expert_token"])
    body = capture_zip(tmp_path, rng)
    cid = httpx.post(
        f"{srv.url}/api/sessions/{s['id']}/captures", content=body, headers={**h, "content-type": "application/zip"}
    ).json()["capture_id"]

    done = srv.call(lambda: srv.ctx.jobs.submit(s["id"], "quick", lambda p: {"answer": 42}))
    started = threading.Event()

    def long_job(progress):
        started.set()
        while True:  # stops only when the shutdown cancels it
            progress("fit", 0.3)
            time.sleep(0.01)

    running = srv.call(lambda: srv.ctx.jobs.submit(s["id"], "long", long_job))
    assert started.wait(5)
    storage = srv.ctx.storage
    staged = storage.staging_path()
    staged.mkdir()
    (staged / "targets.json").write_text("{}")
    reg = storage.store_registration(
        s["id"], cid, None, staged, {}, [{"plane": "plax", "T_world_probe": np.eye(4).tolist()}]
    )
    approval = storage.approve_target(reg.id, "plax", "expert").approval
    storage.mark_approval_acked(approval.id)
    while httpx.get(f"{srv.url}/api/jobs/{done.id}", headers=h).json()["state"] != "done":
        time.sleep(0.01)
    before = httpx.get(f"{srv.url}/api/sessions/{s['id']}", headers=e).json()
    srv.stop()

    srv2 = LiveServer(settings).start()
    try:
        after = httpx.get(f"{srv2.url}/api/sessions/{s['id']}", headers=e).json()
        assert after["label"] == "ward 5" and after["created_at"] == before["created_at"]
        assert after["captures"] == before["captures"]
        assert after["registrations"] == before["registrations"]
        jobs = {j["job_id"]: j for j in after["jobs"]}
        assert jobs[done.id]["state"] == "done" and jobs[done.id]["result"] == {"answer": 42}
        assert jobs[running.id]["state"] == "failed" and jobs[running.id]["error"] == INTERRUPTED_MESSAGE
        assert jobs[running.id]["stage"] == "fit"
        a = srv2.ctx.storage.get_approval(approval.id)
        assert a.active and a.acked_at is not None
        assert srv2.ctx.storage.get_target(reg.id, "plax").state == "approved"
        assert [x.action for x in srv2.ctx.storage.list_audit(s["id"])][-2:] == ["approve", "approval_acked"]
        stored = srv2.ctx.storage.abspath(srv2.ctx.storage.get_capture(cid).path)
        assert stored.read_bytes() == body
        # both tokens still work, with their roles
        assert httpx.get(f"{srv2.url}/api/sessions/{s['id']}", headers=h).json()["role"] == "headset"
        assert httpx.get(f"{srv2.url}/api/jobs/{done.id}", headers=e).status_code == 200
    finally:
        srv2.stop()
