"""``pipg demo`` on an address other hosts reach: its service has no operator token, so it is refused."""

from __future__ import annotations

import pytest

from backend.cli import main


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "bedside.local"])
def test_the_demo_refuses_a_reachable_address_before_it_starts_anything(host, capsys):
    assert main(["demo", "--host", host, "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert f"refusing to serve {host} without an operator token" in err and "--insecure-open-sessions" in err
