"""The new user's path in Debian's real Chromium: ``pipg demo``, open the URL, watch, approve.

The flow (browser_flow.py) runs with the demo inside a network namespace whose only
interface is ``lo``: there Chromium and the service's aiortc peer connect over
127.0.0.1, and no test traffic leaves the machine. The screenshot is saved to
``artifacts/console-screenshot.png``.

Without Chromium, playwright or network namespaces the test is skipped, unless
``PIPG_REQUIRE_BROWSER=1`` (CI, .ci/run): then it fails with the reason.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
SCREENSHOT = REPO / "artifacts" / "console-screenshot.png"


def _netns() -> list[str] | None:
    """The ``unshare`` prefix that gives a network namespace here, or None."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    for prefix in (["unshare", "-n"], ["unshare", "-rn"]):  # as root; else as a user with user namespaces
        if subprocess.run([*prefix, "true"], capture_output=True).returncode == 0:
            return prefix
    return None


NETNS = _netns()
MISSING = (
    f"{CHROMIUM} is missing (Debian: apt-get install chromium; scripts/setup.sh --test installs it)"
    if not os.access(CHROMIUM, os.X_OK)
    else "the playwright package is missing (pip install -e '.[test]')"
    if importlib.util.find_spec("playwright") is None
    else "`unshare` or `ip` is missing (Debian: util-linux, iproute2; scripts/setup.sh --test installs iproute2)"
    if shutil.which("unshare") is None or shutil.which("ip") is None
    else "network namespaces are not permitted here (unshare -n / -rn)"
    if NETNS is None
    else None
)
REQUIRED = os.environ.get("PIPG_REQUIRE_BROWSER", "") == "1"


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(MISSING is not None and not REQUIRED, reason=f"{MISSING} (PIPG_REQUIRE_BROWSER=1 fails instead)")
def test_a_new_user_opens_the_url_sees_the_scene_and_videos_and_approves_a_target():
    if MISSING is not None:
        pytest.fail(f"PIPG_REQUIRE_BROWSER=1, but the browser test cannot run: {MISSING}", pytrace=False)
    if SCREENSHOT.exists():
        SCREENSHOT.unlink()
    cmd = f"ip link set lo up && exec {sys.executable} {REPO / 'tests' / 'console' / 'browser_flow.py'} --screenshot {SCREENSHOT}"
    r = subprocess.run([*NETNS, "sh", "-c", cmd], cwd=REPO, capture_output=True, text=True, timeout=560,
                       env={**os.environ, "PYTHONPATH": str(REPO)})  # fmt: skip
    assert r.returncode == 0, (r.stderr[-4000:] or r.stdout[-4000:])
    out = json.loads(r.stdout.strip().splitlines()[-1])
    print(json.dumps(out, indent=1))  # the figures, for the log (-s)
    assert out["demo_exit"] == 0
    assert out["targets"] > 0 and out["scene_nodes"] > out["targets"] * 5
    assert min(out["video_frames_advanced"].values()) >= 10 and min(out["video_fps_steady"].values()) > 0.5
    assert all(w > 0 and h > 0 for w, h in out["video_size"].values())
    assert SCREENSHOT.is_file() and SCREENSHOT.stat().st_size > 50_000
