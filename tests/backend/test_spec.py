"""``GET /api/spec`` on a real server: the closed sets and limits the service's own modules use."""

from __future__ import annotations

import httpx

from backend.settings import Settings
from pipeline import spec
from pipeline.guidance import RULES, marker_description
from tests.backend.support import LiveServer


def test_the_spec_is_open_and_names_what_the_service_uses(server):
    r = httpx.get(f"{server.url}/api/spec")  # no token
    assert r.status_code == 200
    doc = r.json()
    assert doc == {
        "modes": list(spec.MODES),
        "priors": list(spec.PRIORS),
        "presets": list(spec.PRESETS),
        "default_preset": spec.DEFAULT_PRESET,
        "postures": list(spec.POSTURES),
        "planes": [
            {"plane": p, "title": t, "marker": marker_description(p), "expected_view": RULES[p].expected_view}
            for p, t in spec.PLANE_TITLES.items()
        ],
        "job_states": list(spec.JOB_STATES),
        "target_states": list(spec.TARGET_STATES),
        "result_files": list(spec.RESULT_FILES),
        "max_adjustment_m": spec.MAX_ADJUSTMENT_M,
    }
    # The request schema takes its choices from the same spec.
    schemas = httpx.get(f"{server.url}/openapi.json").json()["components"]["schemas"]
    body = schemas["RegistrationRequest"]["properties"]
    choices = (body["mode"]["enum"], body["priors"]["enum"], body["preset"]["enum"])
    assert choices == (doc["modes"], doc["priors"], doc["presets"])
    assert schemas["JobInfo"]["properties"]["state"]["enum"] == doc["job_states"]


def test_the_spec_reports_the_adjustment_limit_in_force(tmp_path):
    """The limit is the service's setting (default the spec's): clients read the one the service enforces."""
    srv = LiveServer(Settings(data_dir=tmp_path / "data", max_adjustment_m=0.02)).start()
    try:
        assert httpx.get(f"{srv.url}/api/spec").json()["max_adjustment_m"] == 0.02
    finally:
        srv.stop()
    assert Settings(data_dir=tmp_path / "d").max_adjustment_m == spec.MAX_ADJUSTMENT_M
