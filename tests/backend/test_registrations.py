"""The registration seam: a job that loads the stored capture, registers it and stores the result.

Here the registration function is a minimal real one (one target at the point cloud's
centroid) written in the conventions' result format, which keeps these tests fast; the
real pipeline runs in test_flow.py.
"""

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest

from pipeline.capture import Capture, load_capture
from pipeline.geometry import make_transform
from tests.backend.support import LiveServer, bearer, capture_zip


@dataclass
class CentroidResult:
    capture: Capture
    targets_json: object = None

    def save(self, out_dir):
        out = Path(out_dir)
        assert out.is_dir() and not any(out.iterdir()), "save() gets an empty, existing directory"
        centroid = self.capture.pointcloud.points.mean(axis=0).astype(float)
        T = make_transform(np.eye(3), centroid)
        (out / "result.json").write_text(
            json.dumps({"body_model": "none", "posture": self.capture.posture_hint, "icp": {}})
        )
        targets = self.targets_json or {
            "targets": [{"plane": "plax", "T_world_probe": T.tolist(), "position": centroid.tolist()}]
        }
        (out / "targets.json").write_text(json.dumps(targets))


calls = []


def centroid_register(capture, config=None, progress=None):
    calls.append((len(capture.views), config))
    progress("centroid", 0.5)
    return CentroidResult(capture)


def broken_targets_register(capture, config=None, progress=None):
    return CentroidResult(capture, targets_json={"targets": [{"plane": "plax"}]})


def failing_register(capture, config=None, progress=None):
    progress("fit", 0.3)
    raise RuntimeError("optimizer diverged")


def _serve(settings, register):
    return LiveServer(settings, register=register).start()


def _finished(url, job_id, token, timeout=10):
    deadline = time.monotonic() + timeout
    while (j := httpx.get(f"{url}/api/jobs/{job_id}", headers=bearer(token)).json())["state"] in ("queued", "running"):
        assert time.monotonic() < deadline
        time.sleep(0.02)
    return j


def _session_with_capture(url, tmp_path, rng):
    s = httpx.post(f"{url}/api/sessions").json()
    body = capture_zip(tmp_path, rng, n_views=3)
    r = httpx.post(
        f"{url}/api/sessions/{s['id']}/captures",
        content=body,
        headers={**bearer(s["headset_token"]), "content-type": "application/zip"},
    )
    return s, r.json()["capture_id"]


def test_registration_job_stores_result_and_targets(settings, tmp_path, rng):
    srv = _serve(settings, centroid_register)
    try:
        s, cid = _session_with_capture(srv.url, tmp_path, rng)
        r = httpx.post(f"{srv.url}/api/sessions/{s['id']}/registrations", headers=bearer(s["expert_token"]))
        assert r.status_code == 202 and r.json()["state"] in ("queued", "running")
        assert r.json()["params"] == {"capture_id": cid, "mode": "full", "priors": "auto", "preset": "paper"}, (
            "defaults"
        )
        job = _finished(srv.url, r.json()["job_id"], s["headset_token"])
        assert job["state"] == "done", job
        rid = job["result"]["registration_id"]
        reg = srv.ctx.storage.get_registration(rid)
        assert reg.capture_id == cid and reg.job_id == job["job_id"]
        assert reg.summary == {"body_model": "none", "posture": "supine"}, "the summary keys result.json has"
        assert sorted(p.name for p in srv.ctx.storage.abspath(reg.path).iterdir()) == ["result.json", "targets.json"]
        (target,) = srv.ctx.storage.list_targets(rid)
        cap = load_capture(srv.ctx.storage.abspath(srv.ctx.storage.get_capture(cid).path))
        assert np.allclose(np.asarray(target.T_world_probe)[:3, 3], cap.pointcloud.points.mean(axis=0), atol=1e-6)
        assert target.state == "proposed" and target.details["position"] == pytest.approx(
            np.asarray(target.T_world_probe)[:3, 3].tolist()
        )
        info = httpx.get(f"{srv.url}/api/sessions/{s['id']}", headers=bearer(s["expert_token"])).json()
        assert [x["id"] for x in info["registrations"]] == [rid]
        n_views, config = calls[-1]
        assert n_views == 3 and (config.mode, config.priors, config.guidance_preset) == ("full", "auto", "paper")
    finally:
        srv.stop()


def test_registration_options_reach_the_pipeline_config(settings, tmp_path, rng):
    srv = _serve(settings, centroid_register)
    try:
        s, cid = _session_with_capture(srv.url, tmp_path, rng)
        url = f"{srv.url}/api/sessions/{s['id']}/registrations"
        body = {"capture_id": cid, "mode": "icp_only", "priors": "pointcloud", "preset": "all"}
        r = httpx.post(url, json=body, headers=bearer(s["expert_token"]))
        assert r.status_code == 202 and r.json()["params"] == body
        assert _finished(srv.url, r.json()["job_id"], s["expert_token"])["state"] == "done"
        config = calls[-1][1]
        assert (config.mode, config.priors, config.guidance_preset) == ("icp_only", "pointcloud", "all")
        for bad in ({"mode": "fast"}, {"priors": "sam3d"}, {"preset": "everything"}, {"mode": 3}):
            r = httpx.post(url, json=bad, headers=bearer(s["expert_token"]))
            assert r.status_code == 422, bad
            assert r.json()["detail"][0]["loc"][-1] == next(iter(bad)), "the error names the field"
        assert len(srv.ctx.storage.list_jobs(s["id"])) == 1, "a refused request queues nothing"
    finally:
        srv.stop()


def test_option_values_match_the_pipeline():
    """The HTTP schema reads the pipeline's choices from the light spec (to avoid importing torch); they must agree."""
    from backend import registrations
    from pipeline.guidance import AVAILABILITY_PRESETS
    from pipeline.registration import MODES
    from pipeline.registration.providers import provider_names

    assert registrations.MODES == MODES
    assert set(registrations.PRESETS) == set(AVAILABILITY_PRESETS)
    assert set(registrations.PRIORS) == {"auto", *provider_names()}


MALFORMED_TARGETS = [
    {"targets": {"plane": "plax"}},
    {"targets": [{"plane": 3, "T_world_probe": [[1, 0, 0, 0]] * 4}]},
    {"targets": [{"plane": "plax", "T_world_probe": [[1, 0, 0, 0]] * 3}]},
    {"planes": []},
]


def test_a_malformed_targets_json_is_refused_even_without_asserts(tmp_path):
    """The check must hold under ``python -O``, which strips ``assert`` statements."""
    for i, doc in enumerate(MALFORMED_TARGETS):
        (tmp_path / str(i)).mkdir()
        (tmp_path / str(i) / "targets.json").write_text(json.dumps(doc))
    code = (
        "import sys; from pathlib import Path\n"
        "from backend.registrations import _targets\n"
        "from pipeline.errors import PipgError\n"
        "for d in sorted(Path(sys.argv[1]).iterdir()):\n"
        "    try:\n"
        "        print(d.name, 'accepted', _targets(d))\n"
        "    except PipgError as e:\n"
        "        print(d.name, 'refused', e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-O", "-c", code, str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
        timeout=120,
        check=True,
    ).stdout
    lines = out.splitlines()
    refused = [line for line in lines if " refused the registration result has no valid targets.json" in line]
    assert len(lines) == len(refused) == len(MALFORMED_TARGETS), out


@pytest.mark.parametrize(
    "register, error",
    [(failing_register, "RuntimeError: optimizer diverged"), (broken_targets_register, "no valid targets.json")],
)
def test_failed_registration_stores_nothing(settings, tmp_path, rng, register, error):
    srv = _serve(settings, register)
    try:
        s, cid = _session_with_capture(srv.url, tmp_path, rng)
        r = httpx.post(
            f"{srv.url}/api/sessions/{s['id']}/registrations",
            json={"capture_id": cid},
            headers=bearer(s["headset_token"]),
        )
        job = _finished(srv.url, r.json()["job_id"], s["headset_token"])
        assert job["state"] == "failed" and error in job["error"]
        assert srv.ctx.storage.list_registrations(s["id"]) == []
        assert not (srv.ctx.storage.session_dir(s["id"]) / "registrations").exists()
        assert list(srv.ctx.storage.tmp_dir.iterdir()) == []
    finally:
        srv.stop()


def test_registration_request_errors(settings, tmp_path, rng):
    srv = _serve(settings, centroid_register)
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        url = f"{srv.url}/api/sessions/{s['id']}/registrations"
        r = httpx.post(url, headers=bearer(s["expert_token"]))
        assert r.status_code == 409 and "no capture" in r.json()["detail"]
        other, other_cid = _session_with_capture(srv.url, tmp_path, rng)
        r = httpx.post(url, json={"capture_id": other_cid}, headers=bearer(s["expert_token"]))
        assert r.status_code == 404, "another session's capture is not visible"
        r = httpx.post(url, json={"capture": "x"}, headers=bearer(s["expert_token"]))
        assert r.status_code == 422
    finally:
        srv.stop()


def test_the_audit_log_names_the_client_of_each_decision(settings, tmp_path, rng):
    srv = _serve(settings, centroid_register)
    try:
        s, _ = _session_with_capture(srv.url, tmp_path, rng)
        url = f"{srv.url}/api/sessions/{s['id']}"
        console = {**bearer(s["expert_token"]), "X-PIPG-Client": "viser-console"}
        r = httpx.post(f"{url}/registrations", headers=console)
        assert _finished(srv.url, r.json()["job_id"], s["expert_token"])["state"] == "done"
        assert (
            httpx.post(
                f"{url}/targets/plax/approve", headers={**bearer(s["expert_token"]), "X-PIPG-Client": "expert-page"}
            ).status_code
            == 200
        )
        assert (
            httpx.post(f"{url}/targets/plax/reject", headers=console, json={"reason": "rib shadow"}).status_code == 200
        )
        assert httpx.post(f"{url}/targets/plax/approve", headers=bearer(s["expert_token"])).status_code == 200
        r = httpx.post(f"{url}/targets/plax/approve", headers={**bearer(s["expert_token"]), "X-PIPG-Client": "-x;rm"})
        assert r.status_code == 400 and "X-PIPG-Client must be 1 to 64 characters" in r.json()["detail"], r.text
        audit = httpx.get(f"{url}/audit", headers=bearer(s["expert_token"])).json()["entries"]
        decisions = [
            (e["action"], e["actor"], e["details"].get("client"))
            for e in audit
            if e["action"] in ("registration_stored", "approve", "reject")
        ]
        assert decisions == [
            ("registration_stored", "system", "viser-console"),
            ("approve", "expert", "expert-page"),
            ("reject", "expert", "viser-console"),
            ("approve", "expert", None),
        ]
        assert next(e for e in audit if e["action"] == "registration_stored")["details"]["requested_by"] == "expert"
    finally:
        srv.stop()


def test_option_combinations_the_pipeline_refuses_get_422_when_requested(settings, tmp_path, rng):
    srv = _serve(settings, centroid_register)
    try:
        s, cid = _session_with_capture(srv.url, tmp_path, rng)  # a capture without priors
        url = f"{srv.url}/api/sessions/{s['id']}/registrations"
        r = httpx.post(url, json={"mode": "rgb_only", "priors": "pointcloud"}, headers=bearer(s["expert_token"]))
        assert r.status_code == 422 and "cannot use priors 'pointcloud'" in r.json()["detail"][0]["msg"], r.text
        for options, reason in (
            ({"mode": "rgb_only"}, "has none; use mode full or icp_only"),
            ({"priors": "capture"}, "need a capture with priors"),
        ):
            r = httpx.post(url, json=options, headers=bearer(s["expert_token"]))
            assert r.status_code == 422 and reason in r.json()["detail"], (options, r.text)
        assert srv.ctx.storage.list_jobs(s["id"]) == [], "nothing was queued to fail later"
        r = httpx.post(url, json={"mode": "icp_only", "priors": "pointcloud"}, headers=bearer(s["expert_token"]))
        assert r.status_code == 202 and _finished(srv.url, r.json()["job_id"], s["expert_token"])["state"] == "done"
    finally:
        srv.stop()
