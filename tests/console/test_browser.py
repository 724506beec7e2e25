"""The new user's path in Debian's real Chromium: ``pipg demo``, open the URL, watch, approve; and the
expert page's warning of a low-confidence registration.

The flow (browser_flow.py) runs with the demo inside a network namespace whose only
interface is ``lo``: there Chromium and the service's aiortc peer connect over
127.0.0.1, and no test traffic leaves the machine. The screenshot is saved to
``artifacts/console-screenshot.png``.

Without Chromium, playwright or network namespaces the test is skipped, unless
``PIPG_REQUIRE_BROWSER=1`` (CI, .ci/run): then it fails with the reason.

The low-confidence test needs no video, so no namespace: the page talks to a service on
127.0.0.1 that stored a result whose quality check failed (the pipeline's result format).
Nor does the wrong-credential test: a service and a real 3D console, opened with a wrong
token or session (no scene, an error) and then with the right one (the scene, through the
service's proxy).
"""

from __future__ import annotations

import concurrent.futures
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
SCREENSHOT = REPO / "artifacts" / "console-screenshot.png"
#: How many action buttons a person can see on the page (hidden panels' buttons are not counted).
VISIBLE_ACTIONS = (
    "[...document.querySelectorAll('button[data-action], #rerun, #register-newer')]"
    ".filter(b => b.getClientRects().length > 0).length"
)


def _netns() -> list[str] | None:
    """The ``unshare`` prefix that gives a network namespace here, or None."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    for prefix in (["unshare", "-n"], ["unshare", "-rn"]):  # as root; else as a user with user namespaces
        if subprocess.run([*prefix, "true"], capture_output=True).returncode == 0:
            return prefix
    return None


NETNS = _netns()
MISSING = (
    f"{CHROMIUM} is missing (Debian: apt-get install chromium; scripts/setup.sh --test installs it)"
    if not os.access(CHROMIUM, os.X_OK)
    else "the playwright package is missing (pip install -e '.[test]')"
    if importlib.util.find_spec("playwright") is None
    else "`unshare` or `ip` is missing (Debian: util-linux, iproute2; scripts/setup.sh --test installs iproute2)"
    if shutil.which("unshare") is None or shutil.which("ip") is None
    else "network namespaces are not permitted here (unshare -n / -rn)"
    if NETNS is None
    else None
)
REQUIRED = os.environ.get("PIPG_REQUIRE_BROWSER", "") == "1"
#: What the page-only test lacks: the browser test's needs but the network namespace.
PAGE_MISSING = MISSING if MISSING is not None and (MISSING.startswith(CHROMIUM) or "playwright" in MISSING) else None


@dataclass
class Registered:
    """A running service with one session whose capture is registered (its job stored a given result)."""

    srv: Any
    session: dict
    url: str  #: the session's API URL
    expert: dict[str, str]  #: the expert's bearer header
    upload: dict[str, str]  #: the headset's, for a capture upload

    @property
    def page_url(self) -> str:
        return f"{self.srv.url}/?session={self.session['id']}&token={self.session['expert_token']}"


def start_registered(tmp_path: Path, rng, result: Path | None = None) -> Registered:
    """Start a service whose registration job stores ``result`` (default a small written one), open a
    session, upload a capture and register it. The caller stops ``.srv``."""
    from backend.settings import Settings
    from tests.backend.support import LiveServer, StoredResult, bearer, capture_zip, poll_until, write_result

    stored = StoredResult(result if result is not None else write_result(tmp_path / "r"))
    srv = LiveServer(Settings(data_dir=tmp_path / "data"), register=stored).start()
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        r = Registered(
            srv,
            s,
            f"{srv.url}/api/sessions/{s['id']}",
            bearer(s["expert_token"]),
            {**bearer(s["headset_token"]), "content-type": "application/zip"},
        )
        httpx.post(f"{r.url}/captures", content=capture_zip(tmp_path, rng), headers=r.upload).raise_for_status()
        job = httpx.post(f"{r.url}/registrations", headers=r.expert).json()
        job_url = f"{srv.url}/api/jobs/{job['job_id']}"
        poll_until(lambda: httpx.get(job_url, headers=r.expert).json()["state"] == "done", what="the registration job")
        return r
    except BaseException:
        srv.stop()
        raise


@pytest.fixture(scope="module")
def chromium():
    """One Chromium for this module's page tests, each in a context of its own: a launch takes seconds.

    (The new-user flow starts its own, in its network namespace.)
    """
    if PAGE_MISSING is not None:
        pytest.fail(f"PIPG_REQUIRE_BROWSER=1, but the browser test cannot run: {PAGE_MISSING}", pytrace=False)
    from playwright.sync_api import sync_playwright

    from tests.console.browser_flow import CHROMIUM_ARGS

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def browser(chromium):
    """A fresh browser context (no cookies, storage or pages of an earlier test), closed after the test."""
    context = chromium.new_context()
    try:
        yield context
    finally:
        context.close()


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(MISSING is not None and not REQUIRED, reason=f"{MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)")
def test_a_new_user_opens_the_url_sees_the_scene_and_videos_and_approves_a_target():
    if MISSING is not None:
        pytest.fail(f"PIPG_REQUIRE_BROWSER=1, but the browser test cannot run: {MISSING}", pytrace=False)
    if SCREENSHOT.exists():
        SCREENSHOT.unlink()
    flow = REPO / "tests" / "console" / "browser_flow.py"
    cmd = f"ip link set lo up && exec {sys.executable} {flow} --screenshot {SCREENSHOT}"
    r = subprocess.run(
        [*NETNS, "sh", "-c", cmd],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=560,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert r.returncode == 0, r.stderr[-4000:] or r.stdout[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    print(json.dumps(out, indent=1))  # the figures, for the log (-s)
    assert out["demo_exit"] == 0
    assert out["targets"] > 0 and out["scene_nodes"] > out["targets"] * 5
    assert min(out["video_frames_advanced"].values()) >= 10 and min(out["video_fps_steady"].values()) > 0.5
    assert all(w > 0 and h > 0 for w, h in out["video_size"].values())
    assert SCREENSHOT.is_file() and SCREENSHOT.stat().st_size > 50_000


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(
    PAGE_MISSING is not None and not REQUIRED, reason=f"{PAGE_MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)"
)
def test_the_page_warns_of_a_low_confidence_registration_and_approves_only_with_a_reason(tmp_path, rng, browser):
    from backend.quality import MAX_OVERRIDE_REASON
    from backend.settings import Settings
    from console.palette import STATE_COLORS
    from console.state import LOW_CONFIDENCE_TITLE
    from pipeline.guidance import RULES, marker_description
    from tests.backend.support import (
        LOW_CONFIDENCE_QUALITY,
        LiveServer,
        StoredResult,
        bearer,
        capture_zip,
        write_result,
    )
    from tests.console.browser_flow import open_decision

    srv = LiveServer(
        Settings(data_dir=tmp_path / "data"),
        register=StoredResult(write_result(tmp_path / "low", LOW_CONFIDENCE_QUALITY)),
    ).start()
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        expert = bearer(s["expert_token"])
        httpx.post(
            f"{srv.url}/api/sessions/{s['id']}/captures",
            content=capture_zip(tmp_path, rng),
            headers={**bearer(s["headset_token"]), "content-type": "application/zip"},
        ).raise_for_status()
        job = httpx.post(f"{srv.url}/api/sessions/{s['id']}/registrations", headers=expert).json()
        deadline = time.monotonic() + 30
        while httpx.get(f"{srv.url}/api/jobs/{job['job_id']}", headers=expert).json()["state"] != "done":
            assert time.monotonic() < deadline, "the registration job did not finish"
            time.sleep(0.05)

        def plax() -> dict:
            targets = httpx.get(f"{srv.url}/api/sessions/{s['id']}/targets", headers=expert).json()["targets"]
            return next(t for t in targets if t["plane"] == "plax")

        page = browser.new_page()
        page.set_viewport_size({"width": 1600, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        calls: list[tuple[str, dict[str, str]]] = []  # (path, headers) of each request of the page's own script
        page.on(
            "request",
            lambda r: (
                calls.append((urlsplit(r.url).path, r.headers))
                if r.resource_type == "fetch" and r.frame == page.main_frame
                else None
            ),
        )
        # No 3D console here: the page says the scene is unavailable and works without it.
        page.goto(f"{srv.url}/?session={s['id']}&token={s['expert_token']}")
        page.wait_for_selector("#quality-banner:not([hidden])", timeout=30_000)
        banner = page.inner_text("#quality-banner")
        assert LOW_CONFIDENCE_TITLE in banner and all(r in banner for r in LOW_CONFIDENCE_QUALITY["reasons"])
        assert page.get_attribute("#quality-banner", "role") == "alert" and "token=" not in page.url
        # Every panel; videos that play without a gesture; each caption a bar below its video, so the
        # SIMULATION label burnt into the frames' top-left corner stays visible.
        for panel in (
            "scene",
            "video-fpv",
            "video-ultrasound",
            "targets",
            "audit",
            "registration-bar",
            "sim-banner",
            "rerun",
        ):
            assert page.query_selector(f"#{panel}") is not None, panel
        assert (
            page.evaluate("[...document.querySelectorAll('video')].map(v => v.autoplay && v.muted && v.playsInline)")
            == [True] * 2
        )
        below = (
            "[...document.querySelectorAll('.video-panel')].map(p => p.querySelector('figcaption')"
            ".getBoundingClientRect().top >= p.querySelector('video').getBoundingClientRect().bottom - 0.5)"
        )
        assert page.evaluate(below) == [True] * 2, "a caption lies over its video"
        # Approving is deliberate: the dialog repeats the rule, the marker and the expected view, and for a
        # low-confidence registration the reasons, and asks why.
        dialog = open_decision(page, "approve", "plax")
        assert page.inner_text("#approve") == "Approve…" and "override" in page.get_attribute("#approve", "class")
        assert LOW_CONFIDENCE_QUALITY["reasons"][0] in dialog and "Why approve anyway?" in dialog
        assert f"at most {MAX_OVERRIDE_REASON} characters" in dialog
        assert (plax()["rule"] or "—") in dialog, "the target's own rule"
        assert marker_description("plax") in dialog and RULES["plax"].expected_view in dialog
        assert page.is_disabled("#decision-confirm"), "no reason, no override"
        # The plane's reference card: the schematic of the expected view and the marker on the chest.
        assert page.locator("#decision-refcard figure.refcard[data-plane=plax] svg").count() == 2
        assert "marker 10:30" in page.inner_text("#decision-refcard") and "cardiac convention" in dialog
        cards = page.evaluate(
            "Object.fromEntries(Object.values(planeSpecs).map(p => [p.plane, "
            "(window.pipgReferenceCard(p.plane, p.marker).match(/<svg/g) || []).length]))"
        )
        assert cards == {p: 2 for p in RULES}, "every plane has its reference card: the view and the marker"
        # Cancelling approves nothing.
        page.click("#decision-cancel")
        page.wait_for_selector("#decision:not([open])", state="attached")
        time.sleep(1.0)
        assert plax()["state"] == "proposed"
        # A reason longer than the service takes is refused on the page, with the limit.
        open_decision(page, "approve", "plax")
        page.fill("#decision-reason", "x" * (MAX_OVERRIDE_REASON + 1))
        assert page.is_disabled("#decision-confirm")
        assert f"at most {MAX_OVERRIDE_REASON}" in page.inner_text("#decision-count")
        page.keyboard.press("Escape")
        page.wait_for_selector("#decision:not([open])", state="attached")
        assert plax()["state"] == "proposed"
        # A reason approves it as an override, shown in the page's history.
        open_decision(page, "approve", "plax")
        page.fill("#decision-reason", "landmarks checked by palpation")
        page.click("#decision-confirm")
        page.wait_for_function(
            "window.pipg.targets.some(t => t.plane === 'plax' && t.state === 'approved' "
            "&& t.approval && t.approval.override)",
            timeout=15_000,
        )
        page.click("#tab-history")
        page.wait_for_selector("#audit li[data-action=approve]", timeout=15_000)
        assert "OVERRIDE" in page.inner_text("#audit li[data-action=approve]")
        page.click("#tab-targets")
        assert page.is_disabled("#approve[data-plane=plax]"), "an approved target is not approved twice"
        # Rejecting asks why; the reason reaches the audit log.
        dialog = open_decision(page, "reject", "a4c")
        assert "Why reject it?" in dialog and page.is_disabled("#decision-confirm")
        page.fill("#decision-reason", "apex not reachable: patient cannot turn")
        page.click("#decision-confirm")
        page.wait_for_selector("#targets tr[data-plane=a4c][data-state=rejected]", timeout=15_000)
        # Each state's dot in the targets table has the 3D scene's colour for that state.
        dots = page.evaluate(
            "Object.fromEntries([...document.querySelectorAll('#targets .state')].map(e => "
            "[e.className.split('state-')[1], getComputedStyle(e, '::before').backgroundColor]))"
        )
        assert dots == {state: "rgb({}, {}, {})".format(*rgb) for state, rgb in STATE_COLORS.items()}
        page.screenshot(path=str(tmp_path / "low-confidence.png"))
        assert errors == [], errors
        page.close()
        approval = plax()["approval"]
        assert approval["override"] and approval["override_reason"] == "landmarks checked by palpation"
        audit = httpx.get(f"{srv.url}/api/sessions/{s['id']}/audit", headers=expert).json()["entries"]
        entry = next(e for e in audit if e["action"] == "approve")
        assert (
            entry["details"]["client"] == "expert-page"
            and entry["details"]["override_reason"] == "landmarks checked by palpation"
        )
        rejection = next(e for e in audit if e["action"] == "reject")
        assert (
            rejection["plane"] == "a4c" and rejection["details"]["reason"] == "apex not reachable: patient cannot turn"
        )
        # The page called only documented endpoints, each with the expert's token as a bearer and its own name.
        documented = re.compile(
            rf"/api/(spec|sessions/{s['id']}(/targets(/plax/approve|/a4c/reject)?|/audit|/registrations"
            r"|/webrtc/expert|/scene/tickets)?)"
        )
        assert calls and [p for p, _ in calls if not documented.fullmatch(p)] == [], calls
        assert all(
            h.get("authorization") == f"Bearer {s['expert_token']}" and h.get("x-pipg-client") == "expert-page"
            for _, h in calls
        ), calls
    finally:
        srv.stop()


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(
    PAGE_MISSING is not None and not REQUIRED, reason=f"{PAGE_MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)"
)
def test_the_page_with_a_wrong_token_or_session_shows_an_error_and_no_scene(tmp_path, browser):
    from backend.settings import Settings
    from console.client import BackendClient
    from console.server import ConsoleServer
    from tests.backend.support import LiveServer
    from tests.console.browser_flow import scene_frame

    srv = LiveServer(Settings(data_dir=tmp_path / "data")).start()
    console = None
    try:
        s, other = (httpx.post(f"{srv.url}/api/sessions").json() for _ in range(2))
        console = ConsoleServer(BackendClient(srv.url, s["id"], s["expert_token"]), port=0, poll_interval=0.5).start()
        srv.app.state.scenes.register(s["id"], console.port)
        viewers: list[object] = []
        console.viser.on_client_connect(viewers.append)
        # (session, token, what the page must say); each URL also names viser's port, as the page's URLs
        # did before the scene moved behind the service: the page must not embed it.
        wrong = [
            (s["id"], "pipg_not-a-token", "unknown token"),
            (s["id"], s["headset_token"], "not this session's expert token"),
            (s["id"], other["expert_token"], "not this session's expert token"),
            ("0" * 32, s["expert_token"], "no such session"),
        ]
        for session_id, token, why in wrong:
            page = browser.new_page()
            scene_requests: list[str] = []
            page.on("request", lambda r, seen=scene_requests: seen.append(r.url) if "/scene/" in r.url else None)
            page.goto(f"{srv.url}/?session={session_id}&token={token}&viser={console.port}")
            page.wait_for_selector("#setup-error:not([hidden])", timeout=15_000)
            error = page.inner_text("#setup-error")
            assert "refused" in error and why in error, error
            time.sleep(1.5)  # nothing may follow the refusal
            assert page.get_attribute("#scene", "src") is None, "a refused page embeds no scene"
            assert [f.url for f in page.frames if f is not page.main_frame] in ([], ["about:blank"])
            assert page.is_hidden("#dashboard") and page.evaluate(VISIBLE_ACTIONS) == 0, "no dashboard, no action"
            assert scene_requests == [], scene_requests
            page.close()
        assert viewers == [], "no refused page reached the 3D console"
        # A bookmarked or copied address (the token stripped) in a new tab: a sign-in state, not a dashboard.
        page = browser.new_page()
        page.goto(f"{srv.url}/?session={s['id']}")
        page.wait_for_selector("#signin:not([hidden])", timeout=15_000)
        assert "carries no token" in page.inner_text("#signin") and page.is_hidden("#dashboard")
        assert page.evaluate(VISIBLE_ACTIONS) == 0 and page.get_attribute("#scene", "src") is None
        assert page.input_value("#signin-session") == s["id"]
        # Signing in there with the expert token opens the session (the scene through the service).
        page.fill("#signin-token", s["expert_token"])
        page.click("#signin-form button[type=submit]")
        page.wait_for_function("document.getElementById('scene').src !== ''", timeout=15_000)
        assert page.is_visible("#dashboard") and page.is_hidden("#signin") and s["expert_token"] not in page.url
        page.close()
        viewers.clear()
        deadline = time.monotonic() + 15
        while console.viser.get_clients():
            assert time.monotonic() < deadline, "the signed-in page's viewer did not leave"
            time.sleep(0.1)
        # The right token: the scene, through the service; only a ticket in its URL.
        page = browser.new_page()
        page.goto(f"{srv.url}/?session={s['id']}&token={s['expert_token']}")
        page.wait_for_function("document.getElementById('scene').src !== ''", timeout=15_000)
        src = page.get_attribute("#scene", "src")
        assert src.startswith(f"/api/sessions/{s['id']}/scene/client/?websocket=") and "ticket%3Dpipgscene_" in src
        assert s["expert_token"] not in src and page.is_hidden("#setup-error")
        frame = scene_frame(page, s["id"], 30)
        frame.wait_for_function(
            "window.__viserSceneTree && Object.keys(window.__viserSceneTree.getState()).length > 2", timeout=60_000
        )
        # viser runs its connect callbacks on its own thread after it has sent the scene: wait for them.
        deadline = time.monotonic() + 15
        while not (len(viewers) == 1 and len(console.viser.get_clients()) == 1):
            assert time.monotonic() < deadline, f"viewers {len(viewers)}, clients {len(console.viser.get_clients())}"
            page.wait_for_timeout(100)
        page.close()
    finally:
        if console is not None:
            console.stop()
        srv.stop()


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(
    PAGE_MISSING is not None and not REQUIRED, reason=f"{PAGE_MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)"
)
def test_the_page_says_when_the_headset_is_lost(tmp_path, browser):
    """A headset that dies (its loop frozen: no goodbye) reads "connection lost" on the page within seconds."""
    from backend.settings import Settings
    from tests.backend.support import FreezableHeadset, LiveServer

    srv = LiveServer(
        Settings(data_dir=tmp_path / "data", webrtc_loopback=True, heartbeat_interval_s=0.2, heartbeat_timeout_s=1.0)
    ).start()
    headset = None
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        headset = FreezableHeadset(srv.url, s)
        headset.connect()
        page = browser.new_page()
        offers: list[str] = []  # the page's WebRTC offers to the service, once it sees the headset
        page.on("request", lambda r: offers.append(r.post_data) if r.url.endswith("/webrtc/expert") else None)
        page.goto(f"{srv.url}/?session={s['id']}&token={s['expert_token']}")
        status = "document.getElementById('headset-status')"
        page.wait_for_function(f"{status}.textContent.startsWith('headset: connected')", timeout=15_000)
        headset.freeze()
        page.wait_for_function(f"{status}.textContent.includes('connection lost')", timeout=10_000)
        assert "approvals are queued" in page.inner_text("#headset-status")
        assert "pill-lost" in page.get_attribute("#headset-status", "class")
        page.wait_for_selector("#banner-headset:not([hidden])", timeout=5_000)
        assert "Headset lost" in page.inner_text("#banner-headset") and "queued" in page.inner_text("#banner-headset")
        deadline = time.monotonic() + 15
        while not offers:
            assert time.monotonic() < deadline, "the page sent no WebRTC offer for the headset's videos"
            page.wait_for_timeout(100)
        media = json.loads(offers[0])["sdp"].split("\r\nm=")[1:]
        directions = [
            re.search(r"a=(sendrecv|sendonly|recvonly|inactive)", m).group(1) for m in media if m.startswith("video")
        ]
        assert directions == ["recvonly", "recvonly"], "the page only receives the two videos, it sends none"
        page.close()
    finally:
        if headset is not None:
            # On a thread of its own: the module's playwright marks this one as running its event loop,
            # and the closing runs the frozen headset's loop.
            with concurrent.futures.ThreadPoolExecutor(1) as closer:
                closer.submit(headset.close).result(timeout=60)
        srv.stop()


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(
    PAGE_MISSING is not None and not REQUIRED, reason=f"{PAGE_MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)"
)
def test_the_page_titles_its_targets_from_the_services_spec(tmp_path, rng, browser):
    """The page holds no copy of the plane titles: it shows what ``GET /api/spec`` says.

    One title is changed on its way to the page (the service's real answer, edited in transit), so that
    a page with titles of its own would show the wrong one.
    """
    from playwright.sync_api import Route

    from pipeline.spec import PLANE_TITLES

    reg = start_registered(tmp_path, rng)
    srv, s, url, expert = reg.srv, reg.session, reg.url, reg.expert
    try:
        planes = [t["plane"] for t in httpx.get(f"{url}/targets", headers=expert).json()["targets"]]
        assert "plax" in planes and len(planes) > 1
        spec_requests: list[str] = []

        def edited_spec(route: Route) -> None:
            spec_requests.append(route.request.url)
            spec = route.fetch().json()
            for p in spec["planes"]:
                if p["plane"] == "plax":
                    p["title"] = "PLAX, as the service names it"
            route.fulfill(json=spec)

        page = browser.new_page()
        page.route("**/api/spec", edited_spec)
        page.goto(f"{srv.url}/?session={s['id']}&token={s['expert_token']}")
        page.wait_for_selector("#targets tr[data-plane=plax]", timeout=15_000)
        shown = {p: page.inner_text(f"#targets tr[data-plane={p}] .plane-title") for p in planes}
        page.close()
        assert spec_requests == [f"{srv.url}/api/spec"]
        assert shown == {p: "PLAX, as the service names it" if p == "plax" else PLANE_TITLES[p] for p in planes}
    finally:
        srv.stop()


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(
    PAGE_MISSING is not None and not REQUIRED, reason=f"{PAGE_MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)"
)
def test_the_page_and_its_scene_follow_each_others_selection_and_the_page_approves_the_adjustment(
    tmp_path, rng, demo, browser
):
    """One viewer, one page: a row selected on the page is selected and framed in that tab's scene (and in
    no other tab's); a target selected in the scene is selected on the page; the pose adjusted in the
    scene is what the page's Approve sends."""
    from console.client import BackendClient
    from console.server import ConsoleServer
    from tests.backend.support import poll_until
    from tests.console.browser_flow import open_decision, scene_frame
    from tests.console.viewers import ViserTab

    result = demo.console.client.download_result(demo.console.registration_id, tmp_path / "result")
    reg = start_registered(tmp_path, rng, result)
    srv, s, url, expert = reg.srv, reg.session, reg.url, reg.expert
    console = None
    try:
        console = ConsoleServer(BackendClient(srv.url, s["id"], s["expert_token"]), port=0, poll_interval=0.3).start()
        srv.app.state.scenes.register(s["id"], console.port)
        poll_until(lambda: bool(console.targets), 60, "the console's registration")

        def open_page():
            page = browser.new_page()
            page.set_viewport_size({"width": 1600, "height": 900})
            page.goto(f"{url.replace('/api/sessions/', '/?session=')}&token={s['expert_token']}")
            scene_frame(page, s["id"], 30)
            page.wait_for_function("window.pipg.viewer && window.pipg.viewer.id", timeout=60_000)
            viewer = console.viewer(page.evaluate("window.pipg.viewer.id"))
            assert viewer is not None, "the page's viewer id names one of the console's viewers"
            return page, viewer

        page, viewer = open_page()
        # A second expert's tab (its viewer over a real websocket: a second Chromium page costs half a minute
        # of software WebGL here; tests/console/test_demo.py checks two viewers in depth).
        other_tab = ViserTab(console)
        other = other_tab.viewer
        assert viewer is not other
        # The page selects: that tab's scene selects and frames it; the other tab's does not.
        page.click("#targets tr[data-plane=psax]")
        poll_until(lambda: viewer.scene.selected == "psax", 15, "the scene to follow the page")
        framed = viewer.scene.target_camera_pose("psax")
        poll_until(lambda: np.allclose(viewer.client.camera.look_at, framed.look_at, atol=1e-3), 15, "the framing")
        assert other.scene.selected is None
        # The scene selects (a click on a probe calls this): the page follows.
        viewer.gui.select("a4c")
        page.wait_for_selector("#targets tr.selected[data-plane=a4c]", timeout=15_000)
        assert page.inner_text("#target-title") == "Apical four-chamber"
        assert "(2:00)" in page.inner_text("#target-marker")
        # An adjustment in the scene: the page offers it, and approving sends that pose.
        viewer.gui.adjust.value = True
        g = viewer.gui.adjuster.T_world_skin.copy()
        g[:3, 3] += 0.015 * g[:3, 0]
        pose = viewer.gui.move_gizmo(g)
        page.wait_for_function("document.getElementById('approve').textContent === 'Approve adjusted pose…'")
        assert "moved 1.5 cm" in page.inner_text("#target-adjusted")
        dialog = open_decision(page, "approve", "a4c")
        assert "Approve the adjusted pose of a4c" in dialog and "adjusted in the 3D scene" in dialog
        page.click("#decision-confirm")
        poll_until(
            lambda: (
                next(t for t in httpx.get(f"{url}/targets", headers=expert).json()["targets"] if t["plane"] == "a4c")[
                    "state"
                ]
                == "approved"
            ),
            15,
            "a4c approved",
        )
        a4c = next(t for t in httpx.get(f"{url}/targets", headers=expert).json()["targets"] if t["plane"] == "a4c")
        assert a4c["approval"]["adjusted"] is True
        np.testing.assert_allclose(a4c["approval"]["T_world_probe"], pose, atol=1e-8)
        # Once approved, the same pose is not offered again.
        page.wait_for_function("document.getElementById('approve').disabled === true", timeout=15_000)
        page.screenshot(path=str(REPO / "artifacts" / "console-linked-selection.png"))
        page.close()
        other_tab.close()
    finally:
        if console is not None:
            console.stop()
        srv.stop()


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(
    PAGE_MISSING is not None and not REQUIRED, reason=f"{PAGE_MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)"
)
def test_the_page_says_a_newer_capture_is_waiting_and_registers_it(tmp_path, rng, browser):
    """After the headset uploads again, the targets shown are the previous capture's: the page says so
    and offers to register the new capture; once registered, the warning goes."""
    from tests.backend.support import capture_zip, poll_until

    reg = start_registered(tmp_path, rng)
    srv, s, url, expert, upload = reg.srv, reg.session, reg.url, reg.expert, reg.upload
    try:
        page = browser.new_page()
        page.set_viewport_size({"width": 1280, "height": 720})
        page.goto(f"{srv.url}/?session={s['id']}&token={s['expert_token']}")
        page.wait_for_selector("#targets tr[data-plane=plax]", timeout=15_000)
        assert page.is_hidden("#banner-newer")
        second = httpx.post(f"{url}/captures", content=capture_zip(tmp_path / "2", rng), headers=upload)
        second.raise_for_status()
        page.wait_for_selector("#banner-newer:not([hidden])", timeout=15_000)
        assert second.json()["capture_id"][:8] in page.inner_text("#banner-newer")
        assert "previous capture" in page.inner_text("#banner-newer")
        page.click("#register-newer")
        poll_until(
            lambda: any(
                r["capture_id"] == second.json()["capture_id"]
                for r in httpx.get(url, headers=expert).json()["registrations"]
            ),
            30,
            "the new capture's registration",
        )
        page.wait_for_selector("#banner-newer", state="hidden", timeout=15_000)
        page.close()
    finally:
        srv.stop()


#: The page's main boxes, as the expert sees them: (left, top, right, bottom) in CSS pixels.
BOXES = """Object.fromEntries(['scene', 'target-card'].concat(['fpv', 'ultrasound'].map(r => 'video-' + r))
    .map(id => { const b = document.getElementById(id).getBoundingClientRect();
                 return [id, [b.left, b.top, b.right, b.bottom]]; }))"""


def _overlap(a, b) -> bool:
    return min(a[2], b[2]) - max(a[0], b[0]) > 1 and min(a[3], b[3]) - max(a[1], b[1]) > 1


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(
    PAGE_MISSING is not None and not REQUIRED, reason=f"{PAGE_MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)"
)
def test_every_part_of_the_page_is_reachable_on_a_real_screen(tmp_path, rng, browser):
    """At 1600 x 1000, at a laptop's 1280 x 720, and below 1200 px where the columns stack: nothing lies over
    anything else, the scene keeps most of the width, every target and the History can be reached, and a
    video enlarges."""
    reg = start_registered(tmp_path, rng)
    srv, url, expert = reg.srv, reg.url, reg.expert
    try:
        planes = [t["plane"] for t in httpx.get(f"{url}/targets", headers=expert).json()["targets"]]
        for width, height in ((1600, 1000), (1280, 720), (1100, 720)):
            _check_the_page_at(browser, reg.page_url, planes, width, height, tmp_path)
    finally:
        srv.stop()


def _check_the_page_at(browser, page_url: str, planes: list[str], width: int, height: int, tmp_path: Path) -> None:
    page = browser.new_page()
    page.set_viewport_size({"width": width, "height": height})
    page.goto(page_url)
    page.wait_for_selector(f"#targets tr[data-plane={planes[-1]}]", timeout=15_000)
    boxes = page.evaluate(BOXES)
    names = list(boxes)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert not _overlap(boxes[a], boxes[b]), f"{a} lies over {b} at {width}x{height}: {boxes}"
    scene_width = boxes["scene"][2] - boxes["scene"][0]
    assert scene_width >= (0.5 if width >= 1200 else 0.9) * width, f"the scene is {scene_width:.0f} px wide"
    # Every target can be brought into view and selected; so can the History.
    for plane in planes:
        page.click(f"#targets tr[data-plane={plane}]")
        row = page.evaluate(
            f"(() => {{ const b = document.querySelector('#targets tr[data-plane={plane}]')"
            ".getBoundingClientRect(); return [b.top, b.bottom]; })()"
        )
        assert 0 <= row[0] and row[1] <= height + 0.5, f"{plane}'s row is out of view: {row}"
    assert page.evaluate("window.pipg.selected") == planes[-1]
    page.click("#tab-history")
    page.wait_for_selector("#audit li[data-action=registration_stored]", timeout=15_000)
    page.click("#tab-targets")
    # A video enlarges over the page, and Esc puts it back.
    video_height = "document.getElementById('video-ultrasound').getBoundingClientRect().height"
    before = page.evaluate(video_height)
    page.click("button.enlarge[data-video=ultrasound]")
    big = page.evaluate(video_height)
    assert big >= 0.75 * height and big > before, f"the enlarged video is {big:.0f} px high"
    page.keyboard.press("Escape")
    assert page.evaluate(video_height) == pytest.approx(before, abs=1), "Esc puts it back"
    page.screenshot(path=str(tmp_path / f"page-{width}x{height}.png"))
    page.close()
