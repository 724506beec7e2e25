"""The console server's start-up checks (no viser server needed): viser checks no credential, so the
console listens on loopback only and the service proxies it (tests/backend/test_scene_proxy.py)."""

from __future__ import annotations

import pytest

from console.client import BackendClient
from console.server import ConsoleServer, is_loopback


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
