"""A fit that knows when it failed (issue 12), the service's side: the registration's quality check is
served wherever a client reads a registration, and the targets of a low-confidence registration are
approved only through an explicit, audited override.

The registrations are result directories in the pipeline's output format, written by the test
(``support.write_result``) and stored through a real registration job (``support.StoredResult``)
on a real server.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from backend.quality import MAX_OVERRIDE_REASON, normalize_quality
from backend.webrtc.client import HeadsetClient
from pipeline.geometry import make_transform
from tests.backend.support import (
    LOW_CONFIDENCE_QUALITY,
    RESULT_TARGETS,
    LiveServer,
    StoredResult,
    bearer,
    capture_zip,
    headset_tracks,
    write_result,
)

OK_QUALITY = {
    **LOW_CONFIDENCE_QUALITY,
    "ok": True,
    "reasons": [],
    "free_space_violation": 0.01,
    "left_right_consistent": True,
}


@pytest.fixture
def results(tmp_path):
    """Result directories: a low-confidence one, a passing one, and one from before the quality check."""
    return {
        "low": write_result(tmp_path / "low", LOW_CONFIDENCE_QUALITY),
        "ok": write_result(tmp_path / "ok", OK_QUALITY),
        "old": write_result(tmp_path / "old", None),
    }


@pytest.fixture
def stored(results):
    return StoredResult(results["low"])


@pytest.fixture
def srv(settings, stored):
    s = LiveServer(settings, register=stored).start()
    yield s
    s.stop()


def _register(srv: LiveServer, stored: StoredResult, source, tmp_path, rng, session: dict | None = None):
    """A session (new unless given) with a capture and a finished registration copying ``source``."""
    s = session or httpx.post(f"{srv.url}/api/sessions").json()
    r = httpx.post(
        f"{srv.url}/api/sessions/{s['id']}/captures",
        content=capture_zip(tmp_path, rng, name=f"capture-{len(list(tmp_path.glob('capture-*')))}.zip"),
        headers={**bearer(s["headset_token"]), "content-type": "application/zip"},
    )
    assert r.status_code == 201, r.text
    stored.source = source
    r = httpx.post(f"{srv.url}/api/sessions/{s['id']}/registrations", headers=bearer(s["expert_token"]))
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + 20
    while (job := httpx.get(f"{srv.url}/api/jobs/{r.json()['job_id']}", headers=bearer(s["expert_token"])).json())[
        "state"
    ] in ("queued", "running"):
        assert time.monotonic() < deadline, job
        time.sleep(0.02)
    assert job["state"] == "done", job
    return s, job


def _approve(srv: LiveServer, s: dict, plane: str, body: dict | None = None) -> httpx.Response:
    return httpx.post(
        f"{srv.url}/api/sessions/{s['id']}/targets/{plane}/approve",
        json=body,
        headers={**bearer(s["expert_token"]), "X-PIPG-Client": "expert-page"},
    )


def _targets(srv: LiveServer, s: dict, role: str = "expert") -> dict:
    r = httpx.get(f"{srv.url}/api/sessions/{s['id']}/targets", headers=bearer(s[f"{role}_token"]))
    assert r.status_code == 200, r.text
    return r.json()


def _audit(srv: LiveServer, s: dict) -> list[dict]:
    return httpx.get(f"{srv.url}/api/sessions/{s['id']}/audit", headers=bearer(s["expert_token"])).json()["entries"]


def test_the_quality_check_is_served_with_the_job_the_session_and_the_targets(srv, stored, results, tmp_path, rng):
    s, job = _register(srv, stored, results["low"], tmp_path, rng)
    expected = {**LOW_CONFIDENCE_QUALITY, "assessed": True}
    assert job["result"]["quality"] == expected, "whoever follows the job learns it at once"
    info = httpx.get(f"{srv.url}/api/sessions/{s['id']}", headers=bearer(s["expert_token"])).json()
    assert info["registrations"][-1]["quality"] == expected
    for role in ("expert", "headset"):  # a verdict, not a pose: the headset may know it too
        doc = _targets(srv, s, role)
        assert doc["registration_id"] == job["result"]["registration_id"] and doc["quality"] == expected
    rid = job["result"]["registration_id"]
    raw = httpx.get(
        f"{srv.url}/api/sessions/{s['id']}/registrations/{rid}/files/result.json", headers=bearer(s["expert_token"])
    )
    assert raw.json()["quality"] == LOW_CONFIDENCE_QUALITY, "result.json is served as the pipeline wrote it"
    empty = httpx.post(f"{srv.url}/api/sessions").json()
    assert _targets(srv, empty) == {
        "registration_id": None,
        "capture_id": None,
        "created_at": None,
        "quality": None,
        "targets": [],
    }


def test_a_low_confidence_target_is_not_approved_without_an_override(srv, stored, results, tmp_path, rng):
    s, _ = _register(srv, stored, results["low"], tmp_path, rng)
    for body in (
        None,
        {},
        {"override": False},
        {"T_world_probe": make_transform(np.eye(3), RESULT_TARGETS["plax"]).tolist()},
    ):
        r = _approve(srv, s, "plax", body)
        assert r.status_code == 409, (body, r.text)
        detail = r.json()["detail"]
        assert "low-confidence" in detail and all(reason in detail for reason in LOW_CONFIDENCE_QUALITY["reasons"])
        assert '"override": true' in detail and "override_reason" in detail, "the refusal says how to override"
    assert all(t["state"] == "proposed" and t["approval"] is None for t in _targets(srv, s)["targets"])
    assert srv.ctx.storage.list_approvals(s["id"]) == []
    assert not any(e["action"] == "approve" for e in _audit(srv, s)), "a refusal decides nothing"
    # rejecting needs no override: it sends nothing to the patient
    r = httpx.post(
        f"{srv.url}/api/sessions/{s['id']}/targets/psax/reject",
        json={"reason": "fit looks off"},
        headers=bearer(s["expert_token"]),
    )
    assert r.status_code == 200 and r.json()["changed"]


def test_an_override_with_a_reason_approves_and_is_audited_with_the_failed_checks(srv, stored, results, tmp_path, rng):
    s, job = _register(srv, stored, results["low"], tmp_path, rng)
    why = "  checked the landmarks by palpation; the fit is off at the legs only  "
    r = _approve(srv, s, "plax", {"override": True, "override_reason": why})
    assert r.status_code == 200, r.text
    approval = r.json()["approval"]
    assert r.json()["created"] and approval["override"] is True and approval["override_reason"] == why.strip()
    plax = next(t for t in _targets(srv, s)["targets"] if t["plane"] == "plax")
    assert (
        plax["state"] == "approved"
        and plax["approval"]["override"]
        and plax["approval"]["override_reason"] == why.strip()
    )
    (entry,) = [e for e in _audit(srv, s) if e["action"] == "approve"]
    assert entry["plane"] == "plax" and entry["registration_id"] == job["result"]["registration_id"]
    d = entry["details"]
    assert d["override"] is True and d["override_reason"] == why.strip() and d["client"] == "expert-page"
    assert d["quality_reasons"] == LOW_CONFIDENCE_QUALITY["reasons"] and d["approval_id"] == approval["approval_id"]
    # the same pose again: idempotent, and an adjusted pose needs the override as well
    again = _approve(srv, s, "plax", {"override": True, "override_reason": "again"})
    assert again.status_code == 200 and again.json()["created"] is False
    moved = make_transform(np.eye(3), np.array(RESULT_TARGETS["psax"]) + [0.01, 0, 0]).tolist()
    assert _approve(srv, s, "psax", {"T_world_probe": moved}).status_code == 409
    r = _approve(srv, s, "psax", {"T_world_probe": moved, "override": True, "override_reason": "moved onto the PMI"})
    assert r.status_code == 200, r.text
    assert r.json()["approval"]["adjusted"] and r.json()["approval"]["override"]


@pytest.mark.parametrize(
    "body, field",
    [
        ({"override": True}, "override_reason"),
        ({"override": True, "override_reason": ""}, "override_reason"),
        ({"override": True, "override_reason": "   "}, "override_reason"),
        ({"override": True, "override_reason": "x" * (MAX_OVERRIDE_REASON + 1)}, "override_reason"),
        ({"override": True, "override_reason": 42}, "override_reason"),
        ({"override_reason": "no override asked for"}, "override_reason"),
        ({"override": "yes", "override_reason": "why"}, "override"),
    ],
)
def test_an_override_needs_a_bounded_reason(srv, stored, results, tmp_path, rng, body, field):
    s, _ = _register(srv, stored, results["low"], tmp_path, rng)
    r = _approve(srv, s, "plax", body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert any(field in (e.get("loc") or []) or field in e.get("msg", "") for e in detail), detail
    assert srv.ctx.storage.list_approvals(s["id"]) == []


def test_the_longest_override_reason_is_accepted(srv, stored, results, tmp_path, rng):
    s, _ = _register(srv, stored, results["low"], tmp_path, rng)
    r = _approve(srv, s, "plax", {"override": True, "override_reason": "x" * MAX_OVERRIDE_REASON})
    assert r.status_code == 200 and len(r.json()["approval"]["override_reason"]) == MAX_OVERRIDE_REASON


def test_a_result_from_before_the_quality_check_is_ok_and_unassessed(srv, stored, results, tmp_path, rng):
    s, job = _register(srv, stored, results["old"], tmp_path, rng)
    expected = {"ok": True, "assessed": False, "reasons": []}
    assert job["result"]["quality"] == expected
    q = _targets(srv, s)["quality"]
    assert q == expected, "no measured terms: there was no check"
    r = _approve(srv, s, "plax")
    assert r.status_code == 200 and r.json()["approval"]["override"] is False, "approving works as it always did"
    # an override where nothing failed overrides nothing: ignored, and not recorded as one
    r = _approve(srv, s, "psax", {"override": True, "override_reason": "just in case"})
    assert r.status_code == 200 and r.json()["approval"]["override"] is False
    assert r.json()["approval"]["override_reason"] is None
    assert [e["details"]["override"] for e in _audit(srv, s) if e["action"] == "approve"] == [False, False]
    assert all("override_reason" not in e["details"] for e in _audit(srv, s))


def test_a_passing_registration_is_approved_as_before(srv, stored, results, tmp_path, rng):
    s, job = _register(srv, stored, results["ok"], tmp_path, rng)
    assert job["result"]["quality"]["ok"] is True and job["result"]["quality"]["assessed"] is True
    r = _approve(srv, s, "plax")
    assert r.status_code == 200 and r.json()["created"] and not r.json()["approval"]["override"]


def test_a_newer_passing_registration_needs_no_override(srv, stored, results, tmp_path, rng):
    """The verdict belongs to one registration: registering again (the advice of the 409) clears it."""
    s, low = _register(srv, stored, results["low"], tmp_path, rng)
    s, ok = _register(srv, stored, results["ok"], tmp_path, rng, session=s)
    assert _targets(srv, s)["quality"]["ok"] is True
    assert _approve(srv, s, "plax").status_code == 200
    r = _approve(srv, s, "plax", {"registration_id": low["result"]["registration_id"]})
    assert r.status_code == 409, "the older, low-confidence registration still needs an override"


async def test_the_headset_is_told_that_an_approval_overrode_the_check(srv, stored, results, tmp_path, rng):
    """``target_approved`` carries ``override: true`` for an override, now and on every reconnection."""
    s, _ = _register(srv, stored, results["low"], tmp_path, rng)
    headset = HeadsetClient(srv.url, s["id"], s["headset_token"], headset_tracks(), loopback=True)
    await headset.connect()
    try:
        async with httpx.AsyncClient() as c:
            r = await c.post(
                f"{srv.url}/api/sessions/{s['id']}/targets/plax/approve",
                headers=bearer(s["expert_token"]),
                json={"override": True, "override_reason": "checked at the bedside"},
            )
        assert r.status_code == 200 and r.json()["sent"] == 1
        _, msg = await headset.next_message("target_approved")
        assert msg.plane == "plax" and msg.override is True and msg.approval_id == r.json()["approval"]["approval_id"]
    finally:
        await headset.close()
    again = HeadsetClient(srv.url, s["id"], s["headset_token"], headset_tracks(), loopback=True)
    await again.connect()
    try:
        _, msg = await again.next_message("target_approved")
        assert msg.override is True, "the re-sent approval still says it was an override"
    finally:
        await again.close()


@pytest.mark.parametrize(
    "raw, ok, why",
    [
        (None, True, None),
        ({"ok": True, "reasons": []}, True, None),
        ({"ok": False, "reasons": ["free-space violations"]}, False, "free-space violations"),
        ({"ok": False}, False, "gave no reason"),
        ({"ok": "yes", "reasons": []}, False, "no true/false verdict"),
        ({"reasons": []}, False, "no true/false verdict"),
        (["not", "an", "object"], False, "unreadable"),
    ],
)
def test_a_verdict_that_cannot_be_read_is_not_taken_for_a_good_one(raw, ok, why):
    q = normalize_quality(raw)
    assert q["ok"] is ok and q["assessed"] is (raw is not None)
    assert (why is None and q["reasons"] == []) or any(why in r for r in q["reasons"]), q


def test_an_unreadable_result_json_is_low_confidence(srv, stored, results, tmp_path, rng):
    broken = write_result(tmp_path / "broken", None)
    (broken / "result.json").write_text("{not json")
    s, job = _register(srv, stored, broken, tmp_path, rng)
    q = job["result"]["quality"]
    assert q["ok"] is False and q["assessed"] is False and "cannot be read" in q["reasons"][0]
    assert _approve(srv, s, "plax").status_code == 409
