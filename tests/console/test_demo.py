"""The console against the real stack (``pipg demo`` in-process): the service, the viser console and the
simulated headset. What the expert does in the viser panel reaches the service and the headset; what
the service decides shows in the scene. Each test uses its own plane."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from console import palette
from console.client import BackendError
from console.state import ConsoleError
from tests.backend.support import poll_until

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


def wait(predicate, timeout: float = 20.0, what: str = "condition"):
    return poll_until(predicate, timeout, what)


def headset_line(demo, pattern: str, timeout: float = 20.0) -> str:
    rx = re.compile(pattern)
    return wait(lambda: next((ln for ln in demo.headset_lines if rx.search(ln)), None), timeout, f"headset: {pattern}")


def target(demo, plane: str):
    _, targets = demo.console.client.targets()
    return next(t for t in targets if t.plane == plane)


def probe_color(demo, plane: str) -> tuple[int, ...]:
    return tuple(int(c) for c in demo.console.scene.handle(f"/targets/{plane}/transducer").color)


def test_the_demo_serves_the_page_and_the_console(demo):
    assert any("service on" in ln for ln in demo.lines) and any("3D console" in ln for ln in demo.lines)
    q = httpx.URL(demo.url).params
    assert dict(q) == {"session": demo.session_id, "token": demo.expert_token}, "the page finds the scene itself"
    page = httpx.get(demo.base_url + "/", timeout=10)
    assert page.status_code == 200 and "remote expert console" in page.text and "app.js" in page.text
    assert httpx.get(demo.base_url + "/app.js", timeout=10).status_code == 200
    # The console listens on loopback, and the service serves it behind the expert's credential.
    assert demo.console.host == "127.0.0.1"
    scene = f"{demo.base_url}/api/sessions/{demo.session_id}/scene"
    viser_page = httpx.get(f"{scene}/client/", timeout=10)
    assert viser_page.status_code == 200 and "<html" in viser_page.text.lower()
    assert httpx.post(f"{scene}/tickets", timeout=10).status_code == 401
    ticket = httpx.post(f"{scene}/tickets", headers={"Authorization": f"Bearer {demo.expert_token}"}, timeout=10)
    assert ticket.status_code == 201
    assert ticket.json()["websocket"].startswith(f"/api/sessions/{demo.session_id}/scene/ws?ticket=")


def test_the_console_shows_the_services_registration(demo):
    c = demo.console
    rid, targets = c.client.targets()
    assert rid == c.registration_id
    assert set(c.scene.targets) == {t.plane for t in targets} and len(targets) > 0
    assert c.status is not None and c.status.simulation and c.status.headset_connected
    assert "SIMULATION" in c.gui.header.content
    assert "connected" in c.gui.status.content and "done" in c.gui.status.content
    assert set(c.gui.plane.options) == set(c.scene.targets)


def test_approving_in_the_viser_panel_reaches_the_headset_and_turns_the_probe_green(demo):
    gui = demo.console.gui
    gui.plane.value = "psax"
    assert demo.console.scene.selected == "psax" and not gui.approve_btn.disabled
    gui.approve_btn.value = True  # a click, as viser delivers it
    line = headset_line(demo, r"APPROVED psax")
    t = target(demo, "psax")
    assert t.state == "approved" and t.approval_id in line
    np.testing.assert_allclose(t.pose, t.proposal)
    wait(lambda: probe_color(demo, "psax") == palette.STATE_COLORS["approved"], what="a green psax probe")
    wait(lambda: target(demo, "psax").acknowledged, what="the headset's ack")
    audit = demo.console.client.audit()
    assert any(e.action == "approval_acked" and e.plane == "psax" for e in audit)
    approve = next(e for e in audit if e.action == "approve" and e.plane == "psax")
    assert approve.details["client"] == "viser-console", "the audit log names the console the decision came from"
    assert (approve.actor, approve.actor_name, approve.client) == ("expert", "demo expert", "viser-console"), (
        "and the person: the demo's console decides with a token issued to its expert"
    )


def test_an_adjusted_pose_stays_on_the_skin_and_is_what_the_headset_gets(demo):
    c, gui = demo.console, demo.console.gui
    plane = "lung_r_ant_upper"
    gui.plane.value = plane
    with pytest.raises(ConsoleError, match="no adjustment"):
        gui.move_gizmo(np.eye(4))
    gui.adjust.value = True
    assert "/adjust/gizmo" in c.scene.nodes() and gui.approve_adjusted_btn.disabled, "nothing moved yet"
    skin = gui.adjuster.T_world_skin
    g = gui.adjuster.spun(np.radians(20))
    g[:3, 3] += 0.02 * skin[:3, 0]
    pose = gui.move_gizmo(g)
    assert not gui.approve_adjusted_btn.disabled
    assert "/adjust/probe/transducer" in c.scene.nodes()
    assert "cm" in gui.adjust_info.content
    gui.approve_adjusted_btn.value = True
    line = headset_line(demo, rf"APPROVED {plane}")
    t = target(demo, plane)
    assert t.state == "approved" and t.adjusted and t.approval_id in line
    np.testing.assert_allclose(t.pose, pose, atol=1e-9), "the service stored exactly the adjusted pose"
    mm = [float(x) for x in re.search(r"position \(([^)]*)\) mm", line).group(1).split(",")]
    np.testing.assert_allclose(np.array(mm) / 1000, pose[:3, 3], atol=2e-4), "and the headset received it"
    wait(
        lambda: np.allclose(c.scene.handle(f"/targets/{plane}").position, pose[:3, 3], atol=1e-6),
        what="the moved probe",
    )
    gui.adjust.value = False
    assert "/adjust/gizmo" not in c.scene.nodes()


def test_a_pose_beyond_the_services_limit_is_refused_with_its_reason(demo):
    c, gui = demo.console, demo.console.gui
    plane = "lung_l_ant_upper"
    gui.plane.value = plane
    gui.adjust.value = True
    g = gui.adjuster.T_world_skin.copy()
    g[:3, 3] += 0.08 * g[:3, 1]
    gui.move_gizmo(g)
    assert gui.approve_adjusted_btn.disabled and "limit" in gui.adjust_info.content
    gui.adjust.value = False
    far = target(demo, plane).proposal.copy()
    far[:3, 3] += [0.0, 0.0, 0.08]
    with pytest.raises(BackendError) as e:
        c.approve(plane, far)
    assert e.value.status == 422 and e.value.detail
    assert target(demo, plane).state == "proposed"


def test_rejecting_an_approved_target_withdraws_it_from_the_headset(demo):
    c = demo.console
    plane = "ssn"
    assert "approved" in c.approve(plane)
    headset_line(demo, rf"APPROVED {plane}")
    assert "withdrawn" in c.reject(plane)
    headset_line(demo, rf"WITHDRAWN {plane}")
    assert target(demo, plane).state == "rejected"
    wait(lambda: probe_color(demo, plane) == palette.STATE_COLORS["rejected"], what="a red ssn probe")
    assert "already rejected" in c.reject(plane)


def test_rerunning_the_registration_shows_the_new_one(demo):
    c = demo.console
    old = c.registration_id
    assert "queued" in c.rerun_registration()
    wait(lambda: c.registration_id not in (None, old), timeout=600, what="the new registration")
    rid, targets = c.client.targets()
    assert rid == c.registration_id and all(t.state == "proposed" for t in targets)
    wait(
        lambda: all(probe_color(demo, t.plane) == palette.STATE_COLORS["proposed"] for t in targets),
        what="fresh probes",
    )


def test_the_command_line_refuses_bad_options():
    r = subprocess.run(
        [sys.executable, "-m", "backend.commands.demo", "--exit-after-approvals", "0"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "--exit-after-approvals: expected an integer >= 1, got 0" in r.stderr
