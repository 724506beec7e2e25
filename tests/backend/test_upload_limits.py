"""Capture uploads against stalled and vanishing clients (issue 13, item 6): real sockets, a real server.

A stalled upload gets 408 after the read timeout and its connection is closed; uploads past the
concurrency cap get 503 with Retry-After at once; a client that disconnects costs one log line.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from urllib.parse import urlsplit

import httpx
import pytest

from tests.backend.support import LiveServer, bearer, capture_zip, poll_until

READ_TIMEOUT_S = 0.5


@pytest.fixture
def upload_server(settings):
    s = LiveServer(settings.with_(upload_read_timeout_s=READ_TIMEOUT_S, max_concurrent_uploads=2)).start()
    yield s
    s.stop()


@pytest.fixture
def session(upload_server):
    return httpx.post(f"{upload_server.url}/api/sessions").json()


def _start_upload(url: str, session: dict, declared: int = 100_000, first: bytes = b"PK\x03\x04") -> socket.socket:
    """An upload that sends its headers and ``first`` bytes of a ``declared``-byte body, then nothing."""
    u = urlsplit(url)
    sock = socket.create_connection((u.hostname, u.port), timeout=10)
    head = (
        f"POST /api/sessions/{session['id']}/captures HTTP/1.1\r\nHost: {u.netloc}\r\n"
        f"Authorization: Bearer {session['headset_token']}\r\nContent-Type: application/zip\r\n"
        f"Content-Length: {declared}\r\n\r\n"
    )
    sock.sendall(head.encode() + first)
    return sock


def _read_response(sock: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """The server's whole answer, read until it closes the connection (it must, after these errors)."""
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return int(lines[0].split()[1]), headers, body


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_a_stalled_upload_gets_408_and_its_connection_closed(upload_server, session):
    staging = upload_server.ctx.storage.tmp_dir
    fds = _open_fds()
    sock = _start_upload(upload_server.url, session)
    t0 = time.monotonic()
    status, headers, body = _read_response(sock)
    waited = time.monotonic() - t0
    sock.close()
    assert status == 408 and b"no data for 0.5 s" in body, body
    assert headers.get("connection") == "close"
    assert READ_TIMEOUT_S <= waited < READ_TIMEOUT_S + 5, waited
    poll_until(lambda: not any(staging.iterdir()), 5, "the staging file to be removed")
    poll_until(lambda: _open_fds() <= fds, 5, "the server to release the socket and the staging file")


def test_uploads_over_the_cap_get_503_at_once_and_the_slots_come_back(upload_server, session, tmp_path, rng):
    slots = upload_server.app.state.upload_slots
    held = [_start_upload(upload_server.url, session) for _ in range(2)]
    poll_until(lambda: slots.active == 2, 5, "both uploads to hold a slot")
    t0 = time.monotonic()
    extra = _start_upload(upload_server.url, session)
    status, headers, body = _read_response(extra)
    extra.close()
    assert status == 503 and headers["retry-after"].isdigit() and b"2 capture uploads are in progress" in body
    assert time.monotonic() - t0 < READ_TIMEOUT_S, "refused at once, not after waiting for a slot"
    for sock in held:
        assert _read_response(sock)[0] == 408
        sock.close()
    assert slots.active == 0
    r = httpx.post(
        f"{upload_server.url}/api/sessions/{session['id']}/captures",
        content=capture_zip(tmp_path, rng),
        headers={**bearer(session["headset_token"]), "content-type": "application/zip"},
    )
    assert r.status_code == 201, r.text


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_a_client_that_disconnects_mid_upload_logs_one_line(upload_server, session):
    records = _Records()
    loggers = [logging.getLogger(n) for n in ("uvicorn.error", "backend.captures")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.addHandler(records)
        lg.setLevel(logging.INFO)
    try:
        sock = _start_upload(upload_server.url, session, first=b"PK\x03\x04" + b"\0" * 1000)
        poll_until(lambda: upload_server.app.state.upload_slots.active == 1, 5, "the upload to start")
        sock.close()
        poll_until(lambda: [r for r in records.records if "disconnected" in r.getMessage()], 5, "the log line")
        time.sleep(0.2)  # anything else it would log comes with the same event
    finally:
        for lg, level in zip(loggers, levels):
            lg.removeHandler(records)
            lg.setLevel(level)
    lines = [r for r in records.records if r.levelno >= logging.INFO]
    assert len(lines) == 1 and lines[0].exc_info is None, [r.getMessage() for r in lines]
    assert "after 1004 bytes" in lines[0].getMessage()
    assert upload_server.app.state.upload_slots.active == 0
    assert not any(upload_server.ctx.storage.tmp_dir.iterdir())
