"""Test support: ``pipg`` commands run in subprocesses, driven the way backend/cli.py drives them."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[2]


def launcher(*commands: str) -> str:
    """Python code (for ``python -c``) running the named ``backend.commands`` modules as ``pipg`` does."""
    return (
        f"import argparse, sys; from backend.commands import {', '.join(commands)}; "
        "p = argparse.ArgumentParser(prog='pipg'); p.add_argument('-v', '--verbose', action='store_true'); "
        "sub = p.add_subparsers(dest='command', required=True); "
        + "".join(f"{c}.register(sub); " for c in commands)
        + "a = p.parse_args(sys.argv[1:]); sys.exit(a.func(a))"
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def command_env() -> dict[str, str]:
    """The environment of a command under test: this checkout first, no operator token inherited."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("PIPG_OPERATOR_TOKEN", None)
    return env


def start(launch: str, *args: str) -> subprocess.Popen[str]:
    """``launch`` (see :func:`launcher`) started with ``args``, its output piped as text."""
    return subprocess.Popen(
        [sys.executable, "-c", launch, *args],
        cwd=REPO,
        env=command_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def start_serve(launch: str, data_dir: Path, port: int, *options: str, timeout: float = 30.0) -> subprocess.Popen[str]:
    """``pipg serve`` on ``port`` (WebRTC on loopback), once its health check answers; killed if it does not."""
    proc = start(launch, "serve", "--port", str(port), "--data-dir", str(data_dir), "--webrtc-loopback", *options)
    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"pipg serve did not come up: {proc.communicate()[1][-2000:]}")
        time.sleep(0.1)
