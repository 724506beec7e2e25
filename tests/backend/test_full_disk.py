"""A full disk (issue 13, item 5), on a real full file system: a small tmpfs mounted for the test.

Writes answer 507 with a message and lose nothing already stored; DELETE still works, because
it is how space is freed (SQLite needs room in its write-ahead log even to delete).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import subprocess
from pathlib import Path

import httpx
import pytest

from backend.settings import MIB
from tests.backend.support import LiveServer, bearer, capture_zip


@pytest.fixture
def small_disk(tmp_path) -> Path:
    """A 16 MiB tmpfs; skipped where this process may not mount one (not root, or no CAP_SYS_ADMIN)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs (a disk that really fills up) needs root")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mnt)], capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(disk: Path) -> Path:
    """Write a file until the file system refuses another byte; returns it."""
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as f:
        for size in (1 << 20, 1 << 16, 1 << 12, 1):
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\xff" * size)
    with pytest.raises(OSError) as e, open(disk / "probe", "wb", buffering=0) as f:
        f.write(b"x" * 4096)
    assert e.value.errno == errno.ENOSPC
    return filler


def test_a_full_disk_answers_507_on_writes_and_still_deletes(small_disk, settings, tmp_path, rng, caplog):
    srv = LiveServer(settings.with_(data_dir=small_disk / "data", disk_reserve_bytes=MIB)).start()
    filler = None
    try:
        url = srv.url
        s = httpx.post(f"{url}/api/sessions", json={"label": "bed 3"}).json()
        upload = {**bearer(s["headset_token"]), "content-type": "application/zip"}
        assert (
            httpx.post(
                f"{url}/api/sessions/{s['id']}/captures", content=capture_zip(tmp_path, rng), headers=upload
            ).status_code
            == 201
        )
        filler = _fill(small_disk)

        created = httpx.post(f"{url}/api/sessions")
        assert created.status_code == 507 and "disk holding the PIPG data is full" in created.json()["detail"], (
            created.text
        )
        r = httpx.post(
            f"{url}/api/sessions/{s['id']}/captures", content=capture_zip(tmp_path, rng, "2.zip"), headers=upload
        )
        assert r.status_code == 507 and "the upload was not stored" in r.json()["detail"], r.text
        assert not any(srv.ctx.storage.tmp_dir.iterdir()), "no partial upload left"
        info = httpx.get(f"{url}/api/sessions/{s['id']}", headers=bearer(s["expert_token"])).json()
        assert len(info["captures"]) == 1 and info["label"] == "bed 3", "nothing stored before is lost"

        with caplog.at_level(logging.WARNING, logger="backend.storage"):
            deleted = httpx.delete(f"{url}/api/sessions/{s['id']}", headers=bearer(s["expert_token"]))
        assert deleted.status_code == 204, deleted.text
        assert any("the disk is full (attempt 1 of 3)" in m for m in caplog.messages), "the reserve was needed"
        assert httpx.get(f"{url}/api/sessions/{s['id']}", headers=bearer(s["expert_token"])).status_code == 401
        assert [a.action for a in srv.ctx.storage.list_audit(s["id"])][-1] == "session_deleted"
        assert not srv.ctx.storage.session_dir(s["id"]).exists()

        filler.unlink()
        filler = None
        assert httpx.post(f"{url}/api/sessions").status_code == 201, "writes work again once there is space"
        assert srv.ctx.storage.reserve_space(), "and the reserve is set aside again"
    finally:
        if filler is not None:
            filler.unlink()
        srv.stop()
