"""The expert page's files: what the service serves at ``/``, and the names it shares with the pipeline."""

from __future__ import annotations

import json
import re
from pathlib import Path

from backend.quality import MAX_OVERRIDE_REASON
from console import palette
from console.state import LOW_CONFIDENCE_TITLE
from pipeline.guidance import RULES

STATIC = Path(__file__).resolve().parents[2] / "static"


def _app_js() -> str:
    return (STATIC / "app.js").read_text()


def test_the_page_loads_its_script_and_styles_and_has_every_panel():
    html = (STATIC / "index.html").read_text()
    assert 'src="app.js"' in html and 'href="style.css"' in html
    for element in ('id="scene"', 'id="video-fpv"', 'id="video-ultrasound"', 'id="targets"', 'id="audit"',
                    'id="registration-bar"', 'id="sim-banner"', 'id="rerun"'):  # fmt: skip
        assert element in html, element
    for video in re.findall(r"<video[^>]*>", html):
        assert "autoplay" in video and "muted" in video and "playsinline" in video


def test_plane_titles_in_the_page_are_the_pipelines():
    block = re.search(r"const PLANE_TITLES = (\{.*?\});", _app_js(), re.DOTALL).group(1)
    titles = json.loads(re.sub(r"(\w+):", r'"\1":', block).replace(",\n}", "\n}"))
    assert titles == {p: r.title for p, r in RULES.items()}


def test_state_colours_in_the_page_are_the_scenes():
    css = (STATIC / "style.css").read_text()
    for state, rgb in palette.STATE_COLORS.items():
        assert re.search(rf"--{state}:\s*{palette.hex_color(rgb)}", css), state


def test_video_captions_leave_the_burnt_in_simulation_label_visible():
    """Simulated frames carry SIMULATION in their top-left corner: a caption must not lie over the video."""
    css = (STATIC / "style.css").read_text()
    rules = {sel.strip(): body for sel, body in re.findall(r"([^{}]+)\{([^}]*)\}", re.sub(r"/\*.*?\*/", "", css, flags=re.DOTALL))}
    panel, caption = rules[".video-panel"], rules[".video-panel figcaption"]
    assert "position: absolute" not in caption and "position: relative" not in panel
    assert "flex-direction: column" in panel and "order: 1" in caption, "the caption is a bar below the video"
    html = (STATIC / "index.html").read_text()
    assert len(re.findall(r"<figcaption>.*?</figcaption>\s*<video", html)) == 2, "the rule's order moves each caption"


def test_the_page_uses_only_documented_endpoints_and_sends_the_token_as_a_bearer():
    js = _app_js()
    assert "Authorization: `Bearer ${cfg.token}`" in js
    api = re.search(r"async function api\(.*?\n\}", js, re.DOTALL).group(0)
    assert '"X-PIPG-Client": "expert-page"' in api, "every request names the page for the audit log"
    used = set(re.findall(r"`\$\{sessionPath\(\)\}(/[a-z/]*)", js))
    assert used <= {"/targets", "/targets/", "/audit", "/registrations", "/webrtc/expert", "/scene/tickets"}, used
    assert 'addTransceiver("video", { direction: "recvonly" })' in js
    assert "history.replaceState" in js, "the token leaves the address bar"


def test_the_low_confidence_warning_is_the_consoles_and_the_override_limit_the_services():
    """The page and the viser panel warn in the same words; the page refuses what the service would."""
    html = (STATIC / "index.html").read_text()
    banner = re.search(r'<div id="quality-banner"[^>]*>(.*?)</div>\s*\n\s*\n', html, re.DOTALL)
    assert banner and 'role="alert"' in html and f'<strong id="quality-title">{LOW_CONFIDENCE_TITLE}</strong>' in banner.group(1)
    js = _app_js()
    assert f"const MAX_OVERRIDE_REASON = {MAX_OVERRIDE_REASON};" in js
    assert "override: true, override_reason: reason" in js, "an approval of a low-confidence target is an override"
