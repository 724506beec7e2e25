"""The OpenAPI schema against the live service (issue 13, item 10): schemathesis, every check.

Every operation the schema lists is called with generated data against a real uvicorn
server, with real tokens (the operator's, the session's headset and expert tokens) and,
most of the time, real ids (a session with a capture and a registration), so that the calls
reach the handlers and not only the token check; the rest keep their generated ids and meet
the 404s (as do all schema-violating requests). Any undocumented status, body or header, any 5xx,
any valid request refused with a status the schema does not explain, is a failure.

Positive data may still get 400 or 422 where a rule is beyond JSON Schema: a capture .zip
that is not a valid capture, an SDP offer that is not an offer, a probe pose that is not
rigid or too far from the proposal, options that the capture cannot satisfy.

Depth: ``PIPG_FUZZ_DEPTH`` examples per operation and phase (default 10; e.g. 200 for a deep run);
``PIPG_FUZZ_COVERAGE=1`` adds Schemathesis's coverage phase (every boundary of every parameter: slow).
"""

from __future__ import annotations

import os
import zlib
from typing import Any

import httpx
import numpy as np
import pytest
import schemathesis
from schemathesis.config import SchemathesisConfig

from backend.app import create_app
from backend.settings import Settings
from pipeline.spec import RESULT_FILES
from tests.backend.support import (
    LiveServer,
    StoredResult,
    bearer,
    capture_zip,
    poll_until,
    write_result,
)

DEPTH = int(os.environ.get("PIPG_FUZZ_DEPTH", "10"))

# Captures are sent as application/zip: random bytes, like any binary body (then refused as no capture).
schemathesis.serializer.alias("application/zip", "application/octet-stream")
OPERATOR_TOKEN = "pipg_operator-token-for-the-fuzz-run"

#: Operations whose valid (schema-conforming) requests can still break a rule JSON Schema cannot state.
_SEMANTIC_REFUSALS = [
    ("POST", "/api/sessions/{session_id}/captures"),
    ("POST", "/api/sessions/{session_id}/registrations"),
    ("POST", "/api/sessions/{session_id}/targets/{plane}/approve"),
    ("POST", "/api/sessions/{session_id}/webrtc/headset"),
    ("POST", "/api/sessions/{session_id}/webrtc/expert"),
]


def _config() -> SchemathesisConfig:
    operations = "\n".join(
        f"""
[[operations]]
include-method = "{method}"
include-path = "{path}"
checks.positive_data_acceptance.expected-statuses = ["2xx", "400", "401", "403", "404", "409", "422"]
"""
        for method, path in _SEMANTIC_REFUSALS
    )
    return SchemathesisConfig.from_str(f"""
[generation]
max-examples = {DEPTH}
[phases.coverage]
enabled = {"true" if os.environ.get("PIPG_FUZZ_COVERAGE") else "false"}
{operations}
""")


class Live:
    """The server under test and the real things in it that generated requests may name."""

    def __init__(self, tmp_path_factory: pytest.TempPathFactory):
        base = tmp_path_factory.mktemp("fuzz")
        result = write_result(base / "result")
        settings = _settings(base / "data")
        self.server = LiveServer(settings, register=StoredResult(result)).start()
        self.url = self.server.url
        self.session = self.new_session()
        upload = {**bearer(self.session["headset_token"]), "content-type": "application/zip"}
        r = httpx.post(
            f"{self.url}/api/sessions/{self.session['id']}/captures",
            headers=upload,
            content=capture_zip(base, np.random.default_rng(7)),
        )
        assert r.status_code == 201, r.text
        self.capture_id = r.json()["capture_id"]
        job = httpx.post(
            f"{self.url}/api/sessions/{self.session['id']}/registrations", headers=bearer(self.session["expert_token"])
        ).json()
        self.job_id = job["job_id"]
        done = poll_until(
            lambda: (j := self.server.ctx.jobs.get(self.job_id)) and j.terminal and j, 30, "the registration"
        )
        assert done.state == "done", done
        self.registration_id = done.result["registration_id"]

    def new_session(self) -> dict[str, Any]:
        r = httpx.post(f"{self.url}/api/sessions", headers=bearer(OPERATOR_TOKEN), json={"label": "fuzz"})
        assert r.status_code == 201, r.text
        return r.json()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    state = Live(tmp_path_factory)
    yield state
    state.server.stop()


def _settings(data_dir) -> Settings:
    return Settings(data_dir=data_dir, webrtc_loopback=True, operator_token=OPERATOR_TOKEN)


#: The schema of an app with the settings of the live one, built without starting it: Schemathesis
#: generates its tests at collection (its fixture-based loader does not work with this pytest).
#: The live server must serve the same schema (checked below).
SPEC = create_app(_settings("unused")).openapi()
# The scene-request stream is the console's: it stays open as long as its follower does (no response ends
# it), so a generated call would only time out. tests/backend/test_scene_requests.py covers it.
schema = schemathesis.openapi.from_dict(SPEC, config=_config()).exclude(
    method="GET", path="/api/sessions/{session_id}/scene/requests"
)


def test_the_live_server_serves_the_schema_that_is_fuzzed(live):
    assert httpx.get(f"{live.url}/openapi.json").json() == SPEC


_FRAMING_HEADERS = frozenset({"content-length", "transfer-encoding", "host", "connection", "expect", "upgrade", "te"})


def _keep_generated(value: Any) -> bool:
    """One generated id in four is kept (deterministically, so that Hypothesis can shrink): the 404 paths."""
    return zlib.crc32(repr(value).encode()) % 4 == 0


def _real_ids(live: Live, session: dict[str, Any]) -> dict[str, Any]:
    return {
        "session_id": session["id"],
        "capture_id": live.capture_id,
        "registration_id": live.registration_id,
        "job_id": live.job_id,
        "plane": "plax",
    }


def _token(method: str, path: str, session: dict[str, Any]) -> str:
    if path in ("/api/sessions", "/api/sessions/{session_id}/tokens") or path.startswith("/api/deleted-sessions"):
        return OPERATOR_TOKEN
    if path.endswith(("/captures", "/webrtc/headset")) and method == "POST":
        return session["headset_token"]
    return session["expert_token"]


@schema.parametrize()
def test_every_operation_conforms_to_the_schema(case, live):
    method, path = case.operation.method.upper(), case.operation.path
    # DELETE ends its session: each one gets a session of its own.
    session = live.new_session() if method == "DELETE" else live.session
    ids = _real_ids(live, session)
    # Only valid requests get real ids: a schema-violating one must stay as generated, or the
    # swap could make it valid (and its acceptance look like a failure).
    positive = case.meta is None or case.meta.generation.mode.is_positive
    for key, value in (case.path_parameters or {}).items() if positive else ():
        if key == "name" and not _keep_generated(value):
            case.path_parameters[key] = RESULT_FILES[zlib.crc32(repr(value).encode()) % len(RESULT_FILES)]
        elif key in ids and not _keep_generated(value):
            case.path_parameters[key] = ids[key]
    for params in (case.query, case.body if isinstance(case.body, dict) else None) if positive else ():
        for key in ("capture_id", "registration_id"):
            if params and isinstance(params.get(key), str) and not _keep_generated(params[key]):
                params[key] = ids[key]
    # Generated extra headers may name the HTTP framing itself: a malformed one is refused by uvicorn
    # (400, text/plain) before the app sees the request, which is HTTP's business, not the API's.
    for name in [n for n in (case.headers or {}) if n.lower() in _FRAMING_HEADERS]:
        del case.headers[name]
    case.call_and_validate(
        base_url=live.url, headers={"Authorization": f"Bearer {_token(method, path, session)}"}, timeout=30
    )
