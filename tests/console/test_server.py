"""The console server's start-up: viser checks no credential, so the console listens on loopback only and
the service proxies it (tests/backend/test_scene_proxy.py); it takes the service's limits from GET /api/spec."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from console.client import BackendClient
from console.server import ConsoleServer
from pipeline.netaddr import is_loopback


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost"])
def test_a_loopback_host_is_recognised(host):
    assert is_loopback(host)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "10.0.0.5", "fd00::2", "console.ward5.example"])
def test_a_console_refuses_to_listen_beyond_loopback(host):
    assert not is_loopback(host)
    client = BackendClient("http://127.0.0.1:9", "s1", "pipg_x")
    try:
        with pytest.raises(ValueError, match="loopback only") as refused:
            ConsoleServer(client, host=host, port=0)
        assert host in str(refused.value) and "proxies" in str(refused.value)
    finally:
        client.close()


def test_the_console_checks_adjustments_against_the_services_limit(tmp_path):
    """A service that allows 2 cm: the console learns it from GET /api/spec, so a 3 cm move is beyond it."""
    from backend.settings import Settings
    from console.adjust import displacement
    from pipeline.geometry import make_transform
    from tests.backend.support import LiveServer

    srv = LiveServer(Settings(data_dir=tmp_path / "data", max_adjustment_m=0.02)).start()
    console = None
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        console = ConsoleServer(BackendClient(srv.url, s["id"], s["expert_token"]), port=0, poll_interval=0.5).start()
        assert console.error is None and console.max_adjustment_m == 0.02
        moved = make_transform(np.eye(3), [0.03, 0.0, 0.0])
        assert not displacement(np.eye(4), moved, console.max_adjustment_m).within_limit
        assert displacement(np.eye(4), moved).within_limit, "the default (5 cm) would have let it through"
    finally:
        if console is not None:
            console.stop()
        srv.stop()
