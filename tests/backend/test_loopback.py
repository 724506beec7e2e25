import asyncio
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import aioice.ice
import pytest

from backend.webrtc.loopback import LOOPBACK_ADDRESS, install, loopback_candidates

REPO = Path(__file__).resolve().parents[2]


async def test_loopback_is_added_only_inside_the_block():
    install()
    assert LOOPBACK_ADDRESS not in aioice.ice.get_host_addresses(True, False)
    with loopback_candidates():
        assert LOOPBACK_ADDRESS in aioice.ice.get_host_addresses(True, False)
        assert LOOPBACK_ADDRESS not in aioice.ice.get_host_addresses(False, True), "IPv4 only"
        # aiortc gathers in tasks created inside the block; they inherit the setting
        inside = await asyncio.create_task(_addresses())
        assert LOOPBACK_ADDRESS in inside
        with loopback_candidates(False):
            assert LOOPBACK_ADDRESS not in aioice.ice.get_host_addresses(True, False)
    assert LOOPBACK_ADDRESS not in aioice.ice.get_host_addresses(True, False)
    outside = await asyncio.create_task(_addresses())
    assert LOOPBACK_ADDRESS not in outside


async def _addresses():
    return aioice.ice.get_host_addresses(True, False)


def _netns_available() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    return subprocess.run(["unshare", "-rn", "true"], capture_output=True).returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(not _netns_available(), reason="needs unprivileged network namespaces (unshare -rn)")
def test_webrtc_works_where_loopback_is_the_only_interface():
    """In a network namespace with only ``lo``: no candidates without the option, full video with it."""
    cmd = f"ip link set lo up && exec {sys.executable} -m tests.backend.loopback_netns"
    r = subprocess.run(
        ["unshare", "-rn", "sh", "-c", cmd],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert r.returncode == 0, r.stderr[-3000:]
    without, with_ = json.loads(r.stdout.strip().splitlines()[-1])
    assert "no ICE candidates" in without["error"], "aioice alone gathers nothing on a loopback-only host"
    assert with_["candidates"] == [LOOPBACK_ADDRESS]
    assert min(with_["frames"].values()) >= 3 and min(with_["relayed"].values()) >= 3
    assert with_["selected"] == 1
