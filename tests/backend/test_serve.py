"""``pipg serve`` (backend/commands/serve.py) in a subprocess: it serves, and restarts on the same data."""

import argparse
import re
import signal
import subprocess
import sys

import httpx
import pytest

from backend import exposure
from backend.commands import serve
from pipeline.errors import PipgError
from tests.backend.subprocesses import REPO, command_env, free_port, launcher, start_serve

LAUNCH = launcher("serve")


def test_arguments():
    p = argparse.ArgumentParser()
    serve.register(p.add_subparsers())
    a = p.parse_args(
        ["serve", "--port", "9000", "--data-dir", "/tmp/x", "--webrtc-loopback", "--ice-server", "stun:s:3478"]
    )
    expected = ("127.0.0.1", 9000, "/tmp/x", True, ["stun:s:3478"])
    assert (a.host, a.port, a.data_dir, a.webrtc_loopback, a.ice_server) == expected
    assert p.parse_args(["serve"]).webrtc_loopback is None, "unset: the environment decides"


def _start(data_dir, port, *options: str):
    return start_serve(LAUNCH, data_dir, port, *options)


def _stop(proc):
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err[-2000:]
    return out


@pytest.mark.slow
def test_serve_runs_and_a_restart_keeps_the_session(tmp_path):
    port = free_port()
    proc = _start(tmp_path / "data", port)
    try:
        s = httpx.post(f"http://127.0.0.1:{port}/api/sessions").json()
    finally:
        out = _stop(proc)
    assert f"http://127.0.0.1:{port}" in out
    assert (tmp_path / "data" / "pipg.sqlite3").exists()
    proc = _start(tmp_path / "data", port)
    try:
        r = httpx.get(
            f"http://127.0.0.1:{port}/api/sessions/{s['id']}", headers={"Authorization": f"Bearer {s['expert_token']}"}
        )
        assert r.status_code == 200 and r.json()["id"] == s["id"]
    finally:
        _stop(proc)


# --------------------------------------------------------------------------- exposure (issue 13, item 12)


@pytest.mark.parametrize(
    "host, token, insecure, refused",
    [
        ("127.0.0.1", None, False, False),
        ("::1", None, False, False),
        ("localhost", None, False, False),
        ("0.0.0.0", "op", False, False),
        ("0.0.0.0", None, True, False),
        ("0.0.0.0", None, False, True),
        ("::", None, False, True),
        ("192.168.1.20", None, False, True),
        ("bedside.local", None, False, True),
    ],
)
def test_open_session_creation_is_allowed_only_on_loopback(host, token, insecure, refused):
    if refused:
        with pytest.raises(PipgError, match=f"refusing to serve {re.escape(host)} without an operator token"):
            exposure.check_exposure(host, token, insecure)
    else:
        exposure.check_exposure(host, token, insecure)


@pytest.mark.slow  # a subprocess: pipg's own start-up takes seconds
def test_serve_on_a_non_loopback_address_without_a_token_refuses_to_start(tmp_path):
    # The real command line. A server that started would serve until the timeout; this one must exit by itself
    # (its time is mostly ``pipg``'s start-up: the check runs before the service is even imported).
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "backend.cli",
            "serve",
            "--host",
            "0.0.0.0",
            "--port",
            str(free_port()),
            "--data-dir",
            str(tmp_path / "data"),
        ],
        check=False,
        cwd=REPO,
        env=command_env(),
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert (
        "error: refusing to serve 0.0.0.0 without an operator token" in r.stderr
        and "--insecure-open-sessions" in r.stderr
    )
    assert "Traceback" not in r.stderr and not (tmp_path / "data").exists(), "it stopped before touching anything"


@pytest.mark.slow  # a subprocess: pipg's own start-up takes seconds
def test_serve_with_insecure_open_sessions_starts_and_warns(tmp_path):
    port = free_port()
    proc = _start(tmp_path / "data", port, "--host", "0.0.0.0", "--insecure-open-sessions")
    try:
        assert httpx.post(f"http://127.0.0.1:{port}/api/sessions").status_code == 201, "open, as asked"
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    assert "--insecure-open-sessions: anyone who can reach 0.0.0.0 can create sessions" in err
