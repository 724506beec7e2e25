"""The console against the real stack (``pipg demo`` in-process): the service, the viser console and the
simulated headset, with viewers connected over real websockets (tests/console/viewers.py). What the
expert does on the page (its requests, as it makes them) reaches the service and the headset; what the
service decides shows in every viewer's scene; what one viewer does in its panel stays its own. Each
test uses its own plane."""

from __future__ import annotations

import html
import json
import re
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from console import palette
from console.scene import dimmed
from console.state import ConsoleError
from tests.backend.support import poll_until
from tests.console.viewers import ViserTab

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


def probe_color(viewer, plane: str) -> tuple[int, ...]:
    return tuple(int(c) for c in viewer.scene.handle(f"/targets/{plane}/transducer").color)


def page_post(demo, path: str, body: dict | None = None) -> httpx.Response:
    """A request as the expert page makes it (its token, its client name)."""
    headers = {"Authorization": f"Bearer {demo.expert_token}", "X-PIPG-Client": "expert-page"}
    return httpx.post(f"{demo.base_url}/api/sessions/{demo.session_id}{path}", json=body, headers=headers, timeout=30)


def link(viewer) -> dict[str, str]:
    """The attributes of the tag the viewer's panel publishes for the page."""
    tag = re.search(r"<div ([^>]*data-pipg-viewer[^>]*)>", viewer.gui.link.content).group(1)
    return {k: html.unescape(v) for k, v in re.findall(r'(data-pipg-[a-z]+)="([^"]*)"', tag)}


@pytest.fixture
def tab(demo):
    with ViserTab(demo.console) as t:
        yield t.viewer


@pytest.fixture
def two_tabs(demo):
    with ViserTab(demo.console) as a, ViserTab(demo.console) as b:
        yield a.viewer, b.viewer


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


def test_a_viewer_that_connects_is_shown_the_services_registration(demo, tab):
    c = demo.console
    rid, targets = c.client.targets()
    assert rid == c.registration_id and len(targets) > 0
    assert set(tab.scene.targets) == {t.plane for t in targets} and tab.scene.result is c.result
    assert c.status is not None and c.status.simulation and c.status.headset_connected
    assert "SIMULATION" in tab.gui.header.content
    assert "connected" in tab.gui.status.content and "done" in tab.gui.status.content
    assert set(tab.gui.plane.options) == {"—", *tab.scene.targets}
    assert tab.scene.selected is None and link(tab)["data-pipg-viewer"] == tab.id
    assert not hasattr(tab.gui, "approve_btn"), "the panel decides nothing: the page holds the actions"


def test_each_viewer_has_its_own_selection_layers_and_gizmo(two_tabs):
    a, b = two_tabs
    a.gui.plane.value = "psax"  # as viser delivers a tab's choice
    assert a.scene.selected == "psax" and b.scene.selected is None
    assert link(a)["data-pipg-selected"] == "psax" and link(b)["data-pipg-selected"] == ""
    assert "/targets/psax/sector" in a.scene.nodes() and "/targets/psax/sector" not in b.scene.nodes()
    a.gui.layer_boxes["skin_lines"].value = True
    assert a.scene.layer_visible("skin_lines") and not b.scene.layer_visible("skin_lines")
    a.gui.adjust.value = True
    assert "/adjust/gizmo" in a.scene.nodes() and "/adjust/gizmo" not in b.scene.nodes()
    a.gui.adjust.value = False


def test_selecting_on_the_page_selects_and_frames_the_target_in_that_viewer_only(demo, two_tabs):
    a, b = two_tabs
    r = page_post(demo, f"/scene/viewers/{a.id}/select", {"plane": "a4c"})
    assert r.status_code == 200 and r.json() == {"delivered": True}
    wait(lambda: link(a)["data-pipg-selected"] == "a4c", what="the viewer's selection, published for its page")
    assert a.scene.selected == "a4c" and b.scene.selected is None
    pose = a.scene.target_camera_pose("a4c")
    wait(lambda: np.allclose(a.client.camera.look_at, pose.look_at, atol=1e-4), what="the camera framing a4c")
    np.testing.assert_allclose(a.client.camera.position, pose.position, atol=1e-4)
    # Clearing; a plane of no target; a malformed viewer id.
    assert page_post(demo, f"/scene/viewers/{a.id}/select", {"plane": None}).json() == {"delivered": True}
    wait(lambda: link(a)["data-pipg-selected"] == "", what="the selection cleared")
    assert a.scene.selected is None
    bad = page_post(demo, f"/scene/viewers/{a.id}/select", {"plane": "plx"})
    assert bad.status_code == 422 and "unknown scan plane" in bad.text
    assert page_post(demo, "/scene/viewers/a b/select", {"plane": "plax"}).status_code == 422


def test_a_click_on_a_probe_selects_and_frames_it(tab):
    tab.gui.select("sc4c")  # what the probe's click handler calls
    assert tab.scene.selected == "sc4c" and tab.gui.plane.value == "sc4c"
    np.testing.assert_allclose(tab.client.camera.look_at, tab.scene.target_camera_pose("sc4c").look_at, atol=1e-6)
    with pytest.raises(ConsoleError, match="no target"):
        tab.gui.select("not_a_plane")


def test_an_approval_on_the_page_reaches_the_headset_and_turns_the_probe_green_in_every_viewer(demo, two_tabs):
    r = page_post(demo, "/targets/psax/approve")
    assert r.status_code == 200, r.text
    line = headset_line(demo, r"APPROVED psax")
    t = target(demo, "psax")
    assert t.state == "approved" and t.approval_id in line
    np.testing.assert_allclose(t.pose, t.proposal)
    for v in two_tabs:
        wait(lambda v=v: probe_color(v, "psax") == palette.STATE_COLORS["approved"], what="a green psax probe")
    wait(lambda: target(demo, "psax").acknowledged, what="the headset's ack")
    audit = demo.console.client.audit()
    assert any(e.action == "approval_acked" and e.plane == "psax" for e in audit)
    approve = next(e for e in audit if e.action == "approve" and e.plane == "psax")
    assert (approve.actor, approve.actor_name, approve.client) == ("expert", "demo expert", "expert-page")


def test_an_adjusted_pose_stays_on_the_skin_and_is_what_the_page_approves_and_the_headset_gets(demo, tab):
    gui = tab.gui
    plane = "lung_r_ant_upper"
    gui.plane.value = plane
    with pytest.raises(ConsoleError, match="no adjustment"):
        gui.move_gizmo(np.eye(4))
    gui.adjust.value = True
    assert "/adjust/gizmo" in tab.scene.nodes() and gui.adjustment_draft() is None, "nothing moved yet"
    assert "data-pipg-adjusted" not in link(tab)
    skin = gui.adjuster.T_world_skin
    g = gui.adjuster.spun(np.radians(20))
    g[:3, 3] += 0.02 * skin[:3, 0]
    pose = gui.move_gizmo(g)
    assert "/adjust/probe/transducer" in tab.scene.nodes() and "cm" in gui.adjust_info.content
    draft = json.loads(link(tab)["data-pipg-adjusted"])
    assert draft["plane"] == plane and draft["within_limit"] and 1.5 < 100 * draft["distance_m"] < 2.5
    assert 19.5 < draft["angle_deg"] < 26, "the 20° spin, and the skin's normal turning under a 2 cm slide"
    np.testing.assert_allclose(draft["T_world_probe"], pose, atol=1e-8)
    # The page approves the pose its viewer published.
    r = page_post(demo, f"/targets/{plane}/approve", {"T_world_probe": draft["T_world_probe"]})
    assert r.status_code == 200, r.text
    line = headset_line(demo, rf"APPROVED {plane}")
    t = target(demo, plane)
    assert t.state == "approved" and t.adjusted and t.approval_id in line
    np.testing.assert_allclose(t.pose, pose, atol=1e-8), "the service stored the adjusted pose"
    mm = [float(x) for x in re.search(r"position \(([^)]*)\) mm", line).group(1).split(",")]
    np.testing.assert_allclose(np.array(mm) / 1000, pose[:3, 3], atol=2e-4), "and the headset received it"
    wait(
        lambda: np.allclose(tab.scene.handle(f"/targets/{plane}").position, pose[:3, 3], atol=1e-6),
        what="the moved probe",
    )
    gui.adjust.value = False
    assert "/adjust/gizmo" not in tab.scene.nodes() and "data-pipg-adjusted" not in link(tab)


def test_a_pose_beyond_the_services_limit_is_flagged_in_the_draft_and_refused_by_the_service(demo, tab):
    gui = tab.gui
    plane = "lung_l_ant_upper"
    gui.plane.value = plane
    gui.adjust.value = True
    g = gui.adjuster.T_world_skin.copy()
    g[:3, 3] += 0.08 * g[:3, 1]
    gui.move_gizmo(g)
    draft = json.loads(link(tab)["data-pipg-adjusted"])
    assert not draft["within_limit"] and draft["limit_m"] == demo.console.max_adjustment_m
    assert "limit" in gui.adjust_info.content
    gui.adjust.value = False
    r = page_post(demo, f"/targets/{plane}/approve", {"T_world_probe": draft["T_world_probe"]})
    assert r.status_code == 422 and r.json()["detail"]
    assert target(demo, plane).state == "proposed"


def test_rejecting_an_approved_target_withdraws_it_from_the_headset(demo, tab):
    plane = "ssn"
    assert page_post(demo, f"/targets/{plane}/approve").status_code == 200
    headset_line(demo, rf"APPROVED {plane}")
    r = page_post(demo, f"/targets/{plane}/reject", {"reason": "notch not reachable"})
    assert r.status_code == 200 and r.json()["withdrawn"]
    headset_line(demo, rf"WITHDRAWN {plane}")
    assert target(demo, plane).state == "rejected"
    wait(lambda: probe_color(tab, plane) == palette.STATE_COLORS["rejected"], what="a red ssn probe")


def test_a_new_registration_reaches_every_viewer(demo, tab):
    c = demo.console
    old = c.registration_id
    tab.gui.plane.value = "plax"
    assert page_post(demo, "/registrations").status_code == 202
    wait(lambda: c.registration_id not in (None, old), timeout=600, what="the new registration")
    rid, targets = c.client.targets()
    assert rid == c.registration_id and all(t.state == "proposed" for t in targets)
    proposed = palette.STATE_COLORS["proposed"]
    # Fresh probes; the viewer's selection (plax) carries over, the others dimmed beside it.
    wait(
        lambda: all(
            probe_color(tab, t.plane) == (proposed if t.plane == "plax" else dimmed(proposed)) for t in targets
        ),
        what="fresh probes",
    )
    assert tab.scene.result is c.result and tab.scene.selected == "plax"


def test_the_command_line_refuses_bad_options():
    r = subprocess.run(
        [sys.executable, "-m", "backend.commands.demo", "--exit-after-approvals", "0"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "--exit-after-approvals: expected an integer >= 1, got 0" in r.stderr
