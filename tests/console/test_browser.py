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
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
SCREENSHOT = REPO / "artifacts" / "console-screenshot.png"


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
    from tests.backend.support import (
        LOW_CONFIDENCE_QUALITY,
        LiveServer,
        StoredResult,
        bearer,
        capture_zip,
        write_result,
    )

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
        approve = "button[data-action=approve][data-plane=plax]"
        assert page.inner_text(approve) == "Approve…"
        # Cancelling the prompt approves nothing.
        prompts: list[str] = []
        page.once("dialog", lambda d: (prompts.append(d.message), d.dismiss()))
        page.click(approve)
        page.wait_for_function(
            "document.querySelector('button[data-action=approve][data-plane=plax]').disabled === false"
        )
        assert prompts and LOW_CONFIDENCE_QUALITY["reasons"][0] in prompts[0] and "Say why" in prompts[0]
        assert f"at most {MAX_OVERRIDE_REASON} characters" in prompts[0]
        time.sleep(1.0)
        assert plax()["state"] == "proposed"
        # A reason longer than the service takes is refused on the page, with the limit.
        page.once("dialog", lambda d: d.accept("x" * (MAX_OVERRIDE_REASON + 1)))
        page.click(approve)
        page.wait_for_selector(".toast.error", timeout=15_000)
        assert f"at most {MAX_OVERRIDE_REASON}" in page.inner_text(".toast.error")
        assert plax()["state"] == "proposed"
        # A reason approves it as an override, shown in the page's history.
        page.once("dialog", lambda d: d.accept("landmarks checked by palpation"))
        page.click(approve)
        page.wait_for_function(
            "window.pipg.targets.some(t => t.plane === 'plax' && t.state === 'approved' "
            "&& t.approval && t.approval.override)",
            timeout=15_000,
        )
        page.wait_for_selector("#audit li[data-action=approve]", timeout=15_000)
        assert "OVERRIDE" in page.inner_text("#audit li[data-action=approve]")
        # Each state's dot in the targets table has the 3D scene's colour for that state.
        page.click("button[data-action=reject][data-plane=a4c]")
        page.wait_for_selector("#targets tr[data-plane=a4c][data-state=rejected]", timeout=15_000)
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
            assert page.query_selector_all("button[data-action=approve], button[data-action=reject]") == []
            assert scene_requests == [], scene_requests
            page.close()
        assert viewers == [], "no refused page reached the 3D console"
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

    from backend.settings import Settings
    from pipeline.spec import PLANE_TITLES
    from tests.backend.support import LiveServer, StoredResult, bearer, capture_zip, poll_until, write_result

    srv = LiveServer(Settings(data_dir=tmp_path / "data"), register=StoredResult(write_result(tmp_path / "r"))).start()
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        expert = bearer(s["expert_token"])
        upload = {**bearer(s["headset_token"]), "content-type": "application/zip"}
        url = f"{srv.url}/api/sessions/{s['id']}"
        httpx.post(f"{url}/captures", content=capture_zip(tmp_path, rng), headers=upload).raise_for_status()
        job = httpx.post(f"{url}/registrations", headers=expert).json()
        job_url = f"{srv.url}/api/jobs/{job['job_id']}"
        poll_until(lambda: httpx.get(job_url, headers=expert).json()["state"] == "done", what="the registration job")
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
