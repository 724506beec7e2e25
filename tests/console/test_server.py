"""The console server's start-up checks (no viser server needed)."""

from __future__ import annotations

import pytest

from console.server import exposure_warning


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost"])
def test_a_loopback_console_is_not_warned_about(host):
    assert exposure_warning(host, 8081) is None


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "10.0.0.5", "fd00::2", "console.ward5.example"])
def test_a_console_reachable_from_other_machines_is_warned_about(host):
    warning = exposure_warning(host, 8081)
    assert warning is not None and f"{host}:8081" in warning
    assert "needs no token" in warning and "as the session's expert" in warning and "127.0.0.1" in warning
