"""The viser console and a low-confidence registration (issue 12): every viewer's panel warns, and
approving needs an override with a reason, which the service records (the page asks for it:
tests/console/test_browser.py).

The registration is the demo patient's real result (downloaded from the shared demo) with a failed
quality check written into its result.json, as the pipeline writes one; a second service stores it
through a real registration job and a second console shows it.
"""

from __future__ import annotations

import html
import json

import httpx
import pytest

from backend.settings import Settings
from console.client import BackendClient, BackendError
from console.server import ConsoleServer
from console.state import LOW_CONFIDENCE_TITLE
from tests.backend.support import LOW_CONFIDENCE_QUALITY, LiveServer, StoredResult, bearer, capture_zip, poll_until
from tests.console.viewers import ViserTab

pytestmark = pytest.mark.slow


def wait(predicate, timeout: float = 30.0, what: str = "condition"):
    return poll_until(predicate, timeout, what)


@pytest.fixture(scope="module")
def low(demo, tmp_path_factory):
    """(service, session, console) showing a low-confidence registration."""
    import numpy as np

    tmp = tmp_path_factory.mktemp("low-confidence")
    result = demo.console.client.download_result(demo.console.registration_id, tmp / "result")
    doc = json.loads((result / "result.json").read_text())
    doc["quality"] = LOW_CONFIDENCE_QUALITY
    (result / "result.json").write_text(json.dumps(doc))
    srv = LiveServer(Settings(data_dir=tmp / "data"), register=StoredResult(result)).start()
    console = None
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        r = httpx.post(
            f"{srv.url}/api/sessions/{s['id']}/captures",
            content=capture_zip(tmp, np.random.default_rng(3)),
            headers={**bearer(s["headset_token"]), "content-type": "application/zip"},
        )
        assert r.status_code == 201, r.text
        assert (
            httpx.post(f"{srv.url}/api/sessions/{s['id']}/registrations", headers=bearer(s["expert_token"])).status_code
            == 202
        )
        console = ConsoleServer(BackendClient(srv.url, s["id"], s["expert_token"]), port=0, poll_interval=0.3).start()
        wait(
            lambda: (
                console.registration_id is not None and console.quality is not None and console.quality.low_confidence
            ),
            120,
            "the registration",
        )
        yield srv, s, console
    finally:
        if console is not None:
            console.stop()
        srv.stop()


def _state(console: ConsoleServer, plane: str) -> str:
    _, targets = console.client.targets()
    return next(t.state for t in targets if t.plane == plane)


def test_every_viewers_panel_warns_of_a_low_confidence_registration(low):
    _, _, console = low
    with ViserTab(console) as a, ViserTab(console) as b:
        for gui in (a.viewer.gui, b.viewer.gui):
            assert gui.quality.low_confidence
            assert gui.quality_banner.visible and LOW_CONFIDENCE_TITLE in gui.quality_banner.content
            assert all(html.escape(r) in gui.quality_banner.content for r in LOW_CONFIDENCE_QUALITY["reasons"])
            assert "LOW CONFIDENCE" in gui.registration_info.content


def test_the_demos_registration_shows_no_warning(demo):
    """The demo's synthetic patient is a good capture: its fit must pass, or every demo approval is an override."""
    with ViserTab(demo.console) as tab:
        gui = tab.viewer.gui
        assert gui.quality.ok, f"the demo patient's registration failed its quality check: {gui.quality.reasons}"
        assert not gui.quality_banner.visible


def test_approving_without_a_reason_is_refused_by_the_service(low):
    _, _, console = low
    with pytest.raises(BackendError) as e:
        console.client.approve("plax", registration_id=console.registration_id)
    assert (
        e.value.status == 409
        and "override" in e.value.detail
        and LOW_CONFIDENCE_QUALITY["reasons"][0] in e.value.detail
    )
    assert _state(console, "plax") == "proposed"


def test_approving_with_a_reason_overrides_and_the_audit_log_says_why(low):
    _, _, console = low
    console.client.approve(
        "psax", registration_id=console.registration_id, override_reason="landmarks checked by palpation"
    )
    wait(lambda: _state(console, "psax") == "approved", what="psax approved")
    entry = next(e for e in console.client.audit() if e.action == "approve" and e.plane == "psax")
    assert entry.details["override"] is True and entry.details["override_reason"] == "landmarks checked by palpation"
    assert entry.details["quality_reasons"] == LOW_CONFIDENCE_QUALITY["reasons"]
