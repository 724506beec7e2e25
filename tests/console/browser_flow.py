"""The new user's path, driven in Debian's Chromium: ``pipg demo``, open the printed URL, approve.

Run by test_browser.py inside a network namespace whose only interface is ``lo``
(Chromium never offers loopback candidates otherwise, and test traffic must stay on
loopback). Steps:

1. start ``pipg demo --port 0 --viser-port 0 --exit-after-approvals 2`` and read its
   output until it prints the expert page's URL;
2. open the URL in Chromium (software WebGL): the page loads, both videos play (their
   decoded-frame counters advance), and the embedded viser client's scene state
   (``window.__viserSceneTree`` in the viser iframe, served by the service's scene proxy
   and connected with a single-use scene ticket) holds the body, the skeleton and one
   probe per target the service lists;
3. click *Approve* for ``plax`` on the page: the service marks it approved and the
   headset acknowledges it, the viser scene turns its probe green, and the demo's
   simulated headset prints ``APPROVED plax``;
4. save a screenshot, approve a second plane (the demo then exits by itself, status 0).

Prints one JSON line with what it measured; exits 1 with the reason on failure.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--autoplay-policy=no-user-gesture-required",
    "--allow-loopback-in-peer-connection",
]
#: Why camera and microphone: without media permission Chromium gathers ICE candidates only on
#: the default route's interface, and a namespace with only ``lo`` has no default route, so the
#: offer would carry no candidate. With it, Chromium enumerates every interface (``lo`` too,
#: given --allow-loopback-in-peer-connection). The page itself never opens a camera.
PERMISSIONS = ["camera", "microphone"]
URL_RE = re.compile(r"(http://\S+/\?session=\S+)")
#: Every scene node the expert must see (besides one probe per target).
REQUIRED_NODES = (
    "/body/mesh",
    "/skeleton/sternum",
    "/skeleton/ribs",
    "/skeleton/clavicles",
    "/skeleton/spine",
    "/landmarks/points",
    "/capture/pointcloud/points",
)
APPROVED_RGB = [46, 170, 85]  # console.palette.STATE_COLORS["approved"]


class Failure(Exception):
    pass


def demo_command(extra: list[str]) -> list[str]:
    """``pipg demo`` if the CLI has it, else the module (same code)."""
    from backend.cli import COMMANDS

    if "demo" in COMMANDS:
        return [sys.executable, "-m", "backend.cli", "demo", *extra]
    return [sys.executable, "-m", "backend.commands.demo", *extra]


class Demo:
    """The demo as a subprocess; its output lines are collected by a thread."""

    def __init__(self, args: list[str]):
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen(
            demo_command(args),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: list[str] = []
        self.q: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self.q.put(line.rstrip("\n"))
        self.q.put(None)

    def wait_line(self, pattern: re.Pattern | str, timeout: float) -> re.Match:
        pat = re.compile(pattern) if isinstance(pattern, str) else pattern
        for line in self.lines:
            if m := pat.search(line):
                return m
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                raise Failure(f"the demo exited ({self.proc.poll()}) before printing {pat.pattern!r}:\n" + self.tail())
            if m := pat.search(line):
                return m
        raise Failure(f"the demo did not print {pat.pattern!r} within {timeout:.0f} s:\n" + self.tail())

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.lines[-n:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def wait_for(page_or_frame, expression: str, timeout: float, what: str):
    try:
        page_or_frame.wait_for_function(expression, timeout=timeout * 1000)
    except Exception as e:
        raise Failure(f"timed out waiting for {what} ({type(e).__name__})") from None
    return page_or_frame.evaluate(expression)


def scene_frame(page, session: str, timeout: float):
    """The page's embedded viser client: the iframe the service's scene proxy serves for ``session``.

    Polled through ``page.wait_for_timeout``, which lets playwright take in the frame's navigation.
    """
    path = f"/api/sessions/{session}/scene/client/"
    deadline = time.monotonic() + timeout
    while (frame := next((f for f in page.frames if urlsplit(f.url).path == path), None)) is None:
        if time.monotonic() > deadline:
            raise Failure(
                f"no scene iframe served by the service within {timeout:.0f} s among {[f.url for f in page.frames]}"
            )
        page.wait_for_timeout(100)
    return frame


def frames(page) -> dict:
    return page.evaluate("({fpv: window.pipg.video.fpv.frames, ultrasound: window.pipg.video.ultrasound.frames})")


def open_decision(page, action: str, plane: str) -> str:
    """Select ``plane`` in the targets list and press the card's Approve or Reject: the decision dialog opens.

    Returns:
        The dialog's text (what the expert reads before confirming).
    """
    page.click(f"#targets tr[data-plane={plane}]")
    page.wait_for_selector(f"#{action}[data-plane={plane}]:not([disabled])", timeout=15_000)
    page.click(f"#{action}")
    page.wait_for_selector("#decision[open]", timeout=5_000)
    return page.inner_text("#decision")


def approve_on_page(page, plane: str) -> str:
    """Approve ``plane`` as an expert does: select it, Approve, read the dialog, confirm. Returns the dialog's text."""
    text = open_decision(page, "approve", plane)
    page.click("#decision-confirm")
    return text


def run(screenshot: Path) -> dict:
    from playwright.sync_api import sync_playwright

    out: dict = {}
    demo = Demo(["--port", "0", "--viser-port", "0", "--exit-after-approvals", "2", "--timeout", "420"])
    try:
        url = demo.wait_line(URL_RE, 300).group(1)
        out["url_printed_s"] = round(time.perf_counter() - demo.t0, 1)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            context = browser.new_context(viewport={"width": 1600, "height": 900}, permissions=PERMISSIONS)
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            t = time.perf_counter()
            page.goto(url)
            if "token=" in page.url:
                raise Failure("the page left the expert token in the address bar")
            # 1. The page and its service data.
            wait_for(page, "window.pipg && window.pipg.targets.length > 0", 120, "the targets table")
            planes = page.evaluate("window.pipg.targets.map(t => t.plane)")
            out["targets"] = len(planes)
            if "plax" not in planes:
                raise Failure(f"no plax target: {planes}")
            # 2. Both videos play: decoded frames advance.
            wait_for(
                page, "window.pipg.video.fpv.frames > 5 && window.pipg.video.ultrasound.frames > 5", 120, "video frames"
            )
            # Frames advance: each counter grows by 10 more (within a minute: a loaded machine may stall
            # the software-rendered page for seconds, and the player then catches up in a burst, so
            # the rate is measured later, once the scene is loaded).
            f0 = frames(page)
            grown = " && ".join(f"window.pipg.video.{k}.frames >= {f0[k] + 10}" for k in f0)
            wait_for(page, grown, 60, f"the videos to advance from {f0}")
            out["video_frames_advanced"] = {k: frames(page)[k] - f0[k] for k in f0}
            out["video_size"] = page.evaluate(
                "Object.fromEntries(['fpv','ultrasound'].map(r => { const v = document.getElementById('video-' + r);"
                " return [r, [v.videoWidth, v.videoHeight]]; }))"
            )
            # 3. The viser scene (in its iframe, through the service's proxy) holds body, skeleton and targets.
            session = parse_qs(urlsplit(url).query)["session"][0]
            viser = scene_frame(page, session, 30)
            scene_ws = parse_qs(urlsplit(viser.url).query)["websocket"][0]
            if urlsplit(scene_ws).netloc != urlsplit(url).netloc or "ticket=pipgscene_" not in scene_ws:
                raise Failure(f"the scene's websocket is not the service's, with a ticket: {scene_ws}")
            need = json.dumps([*REQUIRED_NODES, *(f"/targets/{p}/transducer" for p in planes)])
            wait_for(
                viser,
                f"window.__viserSceneTree && {need}.every(n => window.__viserSceneTree.getState()[n])",
                180,
                "the scene's nodes",
            )
            out["scene_ready_s"] = round(time.perf_counter() - t, 1)
            # Steady-state frame rates once the page is idle, and what the backend receives. Software WebGL
            # on a loaded 2-core machine can starve the player for seconds after the scene arrives: the best
            # of three 4 s windows is the steady rate (each window is reported).
            windows = []
            for _ in range(3):
                f0, t0 = frames(page), time.perf_counter()
                time.sleep(4)
                f1, t1 = frames(page), time.perf_counter()
                windows.append({k: round((f1[k] - f0[k]) / (t1 - t0), 1) for k in f0})
                if min(windows[-1].values()) > 5:
                    break
            out["video_fps_windows"] = windows
            out["video_fps_steady"] = max(windows, key=lambda w: min(w.values()))
            out["backend_fps"] = page.evaluate(
                "Object.fromEntries(Object.entries(window.pipg.session.video || {}).map(([k, v]) => [k, v.fps]))"
            )
            out["scene_nodes"] = viser.evaluate("Object.keys(window.__viserSceneTree.getState()).length")
            # Software WebGL draws a warning over the scene; a GPU browser never shows it.
            viser.evaluate("document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())")
            # 4. Approve plax on the page.
            dialog = open_decision(page, "approve", "plax")
            for words in ("Parasternal long axis", "left sternal border", "right shoulder (10:30)", "left ventricle"):
                if words not in dialog:
                    raise Failure(f"the approval dialog does not say {words!r}: {dialog!r}")
            t_click = time.perf_counter()
            page.click("#decision-confirm")
            demo.wait_line(r"headset \| APPROVED plax", 60)
            out["approve_to_headset_s"] = round(time.perf_counter() - t_click, 2)
            wait_for(
                page,
                "window.pipg.targets.some(t => t.plane === 'plax' && t.state === 'approved'"
                " && t.approval && t.approval.acked_at)",
                60,
                "plax approved and acknowledged on the page",
            )
            color = "JSON.stringify(window.__viserSceneTree.getState()['/targets/plax/transducer'].message.props.color)"
            wait_for(
                viser,
                f"{color} === '{json.dumps(APPROVED_RGB, separators=(',', ':'))}'",
                60,
                "a green plax probe in the scene",
            )
            wait_for(
                page, "document.querySelector('#audit li[data-action=approval_acked]') !== null", 30, "the audit entry"
            )
            time.sleep(2)  # let the software renderer draw the new colour
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(screenshot))
            out["screenshot"] = str(screenshot)
            # The second approval ends the demo (--exit-after-approvals 2).
            approve_on_page(page, "a4c")
            demo.wait_line(r"headset \| APPROVED a4c", 60)
            # 5. The demo now stops (service, console, headset): the page says so and offers no action.
            rc = demo.proc.wait(60)
            t_stop = time.perf_counter()
            wait_for(page, "!document.getElementById('banner-offline').hidden", 10, "the service-unreachable banner")
            wait_for(
                page,
                "['fpv', 'ultrasound'].every(r => !document.getElementById(r + '-lost').hidden)",
                10,
                "the video-lost overlays",
            )
            timing = page.evaluate(
                "Object.fromEntries(['fpv', 'ultrasound'].map(r => { const v = window.pipg.video[r]; "
                "return [r, [(v.lostAt - v.lastAdvance) / 1000, v.lostTickGap / 1000]]; }))"
            )
            out["video_lost_after_last_frame_s"] = {k: round(lag, 2) for k, (lag, _) in timing.items()}
            out["video_lost_tick_gap_s"] = {k: round(gap, 2) for k, (_, gap) in timing.items()}
            # Within 2 s of the last frame while the page's 250 ms timer runs on time. A page starved of its
            # main thread (software WebGL on the loaded 2-core machine: its tick came 0.75 s or more late) can
            # show it no sooner than that late tick; the figures say so.
            late = {k: (lag, gap) for k, (lag, gap) in timing.items() if lag > 2.0 and gap < 0.75}
            if late:
                raise Failure(f"the video-lost overlay came more than 2 s after the last frame: {late}")
            out["offline_banner_after_exit_s"] = round(time.perf_counter() - t_stop, 1)
            page.click("#targets tr[data-plane=psax]")
            if not (page.is_disabled("#approve") and page.is_disabled("#reject")):
                raise Failure("Approve / Reject stay enabled while the service is unreachable")
            if errors:
                raise Failure(f"page errors: {errors}")
            browser.close()
        out["demo_exit"] = rc
        if rc != 0:
            raise Failure(f"the demo exited with {rc}:\n{demo.tail()}")
        reg = next((ln for ln in demo.lines if "registration" in ln and "ready:" in ln and ln.startswith("[")), "")
        out["registration_line"] = reg
        return out
    finally:
        demo.stop()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--screenshot", default=str(REPO / "artifacts" / "console-screenshot.png"))
    args = ap.parse_args()
    try:
        out = run(Path(args.screenshot))
    except Failure as e:
        print(f"FAILED: {e}", file=sys.stderr)
        return 1
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
