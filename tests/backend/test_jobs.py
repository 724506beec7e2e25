import asyncio
import json
import threading
import time

import httpx
import pytest

from backend.auth import token_digest
from backend.jobs import JobRunner
from backend.storage import Storage
from pipeline.errors import PipgError
from tests.backend.support import bearer, wait_until


@pytest.fixture
async def runner(tmp_path):
    storage = Storage(tmp_path)
    r = JobRunner(storage, max_workers=2)
    r.start()
    yield r
    await r.shutdown()
    storage.close()


@pytest.fixture
def sid(runner):
    return runner.storage.create_session(token_digest("h"), token_digest("e")).id


async def _finished(runner, job_id, timeout=10.0):
    return await wait_until(lambda: (j := runner.get(job_id)).terminal and j, timeout, what=f"job {job_id} to finish")


def stages(*names, delay=0.0):
    """A job that walks through ``names``, reporting 0, 0.5 and 1 of each."""

    def job(progress):
        for name in names:
            for f in (0.0, 0.5, 1.0):
                progress(name, f)
                time.sleep(delay)
        return {"stages": list(names)}

    return job


async def test_progress_result_and_persistence(runner, sid):
    seen = []
    runner.add_listener(lambda j: seen.append((j.state, j.stage, j.fraction)))
    job = runner.submit(sid, "demo", stages("a", "b"), {"x": 1})
    assert job.state == "queued" and job.params == {"x": 1}
    done = await _finished(runner, job.id)
    assert done.state == "done" and done.result == {"stages": ["a", "b"]} and done.fraction == 1.0
    assert done.started_at <= done.finished_at
    await asyncio.sleep(0.05)  # listeners run on the loop
    assert seen[0][0] == "queued" and seen[-1][0] == "done"
    assert ("running", "a", 0.5) in seen and ("running", "b", 1.0) in seen
    stored = runner.storage.get_job(job.id)
    assert (stored.state, stored.result, stored.stage) == ("done", {"stages": ["a", "b"]}, "b")


async def test_progress_is_throttled_but_keeps_stage_changes(runner, sid):
    def chatty(progress):
        for i in range(10_001):
            progress("iterate", i / 10_000)
        progress("finish", 1.0)

    seen = []
    runner.add_listener(lambda j: seen.append((j.stage, j.fraction)))
    job = runner.submit(sid, "chatty", chatty)
    await _finished(runner, job.id)
    await asyncio.sleep(0.05)
    iterate = [f for s, f in seen if s == "iterate"]
    assert 90 <= len(iterate) <= 102, "about one update per 1 % of progress"
    assert iterate == sorted(iterate) and iterate[-1] == 1.0
    assert ("finish", 1.0) in seen
    stored = runner.storage.get_job(job.id)
    assert (stored.state, stored.stage, stored.fraction) == ("done", "finish", 1.0), "the final progress is stored"


async def test_failure_is_stored_and_the_runner_goes_on(runner, sid):
    def boom(progress):
        progress("parse", 0.2)
        raise ValueError("the point cloud is empty")

    def user_error(progress):
        raise PipgError("capture has no views")

    failed = await _finished(runner, runner.submit(sid, "boom", boom).id)
    assert (
        failed.state == "failed" and failed.error == "ValueError: the point cloud is empty" and failed.stage == "parse"
    )
    assert (await _finished(runner, runner.submit(sid, "user", user_error).id)).error == "capture has no views"
    bad_result = await _finished(runner, runner.submit(sid, "obj", lambda p: object()).id)
    assert bad_result.state == "failed" and "JSON" in bad_result.error
    assert (await _finished(runner, runner.submit(sid, "ok", stages("x")).id)).state == "done"


async def test_cancel_running_and_queued(tmp_path):
    storage = Storage(tmp_path)
    sid = storage.create_session(token_digest("h"), token_digest("e")).id
    runner = JobRunner(storage, max_workers=1)
    runner.start()
    started = threading.Event()

    def forever(progress):
        started.set()
        while True:
            progress("wait", 0.1)
            time.sleep(0.005)

    running = runner.submit(sid, "forever", forever)
    queued = runner.submit(sid, "later", stages("x"))
    assert await asyncio.to_thread(started.wait, 5)
    assert runner.get(queued.id).state == "queued", "one worker: the second job waits"
    assert runner.cancel(queued.id).state == "cancelled"
    runner.cancel(running.id)
    rec = await _finished(runner, running.id)
    assert rec.state == "cancelled" and rec.stage == "wait"
    assert runner.cancel(running.id).state == "cancelled", "idempotent"
    assert storage.get_job(queued.id).state == "cancelled"
    done = await _finished(runner, runner.submit(sid, "after", stages("y")).id)
    assert done.state == "done", "a cancelled job frees its worker"
    await runner.shutdown()
    storage.close()


async def test_two_jobs_run_at_once(runner, sid):
    barrier = threading.Barrier(2, timeout=5)

    def meet(progress):
        progress("meet", 0.5)
        barrier.wait()  # only returns if both jobs are running at the same time
        return "met"

    a, b = runner.submit(sid, "a", meet), runner.submit(sid, "b", meet)
    assert (await _finished(runner, a.id)).result == "met"
    assert (await _finished(runner, b.id)).result == "met"


async def test_watch_yields_changes_until_terminal(runner, sid):
    gate = threading.Event()

    def job(progress):
        gate.wait(5)
        progress("one", 0.25)
        progress("two", 0.75)
        return 1

    rec = runner.submit(sid, "w", job)
    states = []

    async def watch():
        async for j in runner.watch(rec.id):
            states.append((j.state, j.stage, j.fraction))

    task = asyncio.create_task(watch())
    await asyncio.sleep(0.05)
    gate.set()
    await asyncio.wait_for(task, 5)
    assert states[-1][0] == "done"
    assert ("running", "one", 0.25) in states and ("running", "two", 0.75) in states
    # watching a finished job yields its final state once
    assert [j.state async for j in runner.watch(rec.id)] == ["done"]


# --------------------------------------------------------------------------- over HTTP


def _sse_events(response) -> list[dict]:
    events, data = [], None
    for line in response.iter_lines():
        if line.startswith("data: "):
            data = json.loads(line[6:])
        elif line == "" and data is not None:
            events.append(data)
            data = None
    return events


def test_job_endpoints_and_event_stream(server):
    s = httpx.post(f"{server.url}/api/sessions").json()
    gate = threading.Event()

    def job(progress):
        gate.wait(5)
        for stage in ("segment", "fit"):
            for f in (0.0, 0.5):
                progress(stage, f)
                time.sleep(0.02)
        return {"ok": True}

    rec = server.call(lambda: server.ctx.jobs.submit(s["id"], "demo", job))
    url = f"{server.url}/api/jobs/{rec.id}"
    first = httpx.get(url, headers=bearer(s["headset_token"])).json()
    assert first["state"] in ("queued", "running") and first["job_id"] == rec.id
    with httpx.stream("GET", f"{url}/events", headers=bearer(s["expert_token"]), timeout=10) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        gate.set()
        events = _sse_events(r)
    assert events[-1]["state"] == "done" and events[-1]["result"] == {"ok": True}
    seen = [(e["stage"], e["fraction"]) for e in events if e["state"] == "running"]
    assert [x for x in seen if x[0] != "starting"] == [("segment", 0.0), ("segment", 0.5), ("fit", 0.0), ("fit", 0.5)]
    final = httpx.get(url, headers=bearer(s["expert_token"])).json()
    assert final == events[-1]


def test_cancel_endpoint_and_failing_job_over_http(server):
    s = httpx.post(f"{server.url}/api/sessions").json()

    def forever(progress):
        while True:
            progress("loop", 0.5)
            time.sleep(0.01)

    def crash(progress):
        raise RuntimeError("segfault-ish")

    loop_job = server.call(lambda: server.ctx.jobs.submit(s["id"], "forever", forever))
    crash_job = server.call(lambda: server.ctx.jobs.submit(s["id"], "crash", crash))
    h = bearer(s["headset_token"])
    r = httpx.post(f"{server.url}/api/jobs/{loop_job.id}/cancel", headers=h)
    assert r.status_code == 200 and r.json()["job_id"] == loop_job.id
    deadline = time.monotonic() + 5
    while httpx.get(f"{server.url}/api/jobs/{loop_job.id}", headers=h).json()["state"] != "cancelled":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    while (c := httpx.get(f"{server.url}/api/jobs/{crash_job.id}", headers=h).json())["state"] != "failed":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert c["error"] == "RuntimeError: segfault-ish"
    assert httpx.get(f"{server.url}/api/health").status_code == 200, "the server is still up"
    jobs = httpx.get(f"{server.url}/api/sessions/{s['id']}", headers=h).json()["jobs"]
    assert {j["job_id"]: j["state"] for j in jobs} == {loop_job.id: "cancelled", crash_job.id: "failed"}
