"""Receiving a capture upload: stream to the staging area, limit its size, validate, store.

The body is either the capture .zip itself (``Content-Type: application/zip`` or
``application/octet-stream``) or a ``multipart/form-data`` form with the .zip in a
file field named ``capture``. The bytes go to a file under ``<data_dir>/tmp`` while
being counted and hashed; past ``max_upload_bytes`` the upload stops with 413. The
file is then validated with :func:`pipeline.capture.load_capture` (the capture
format's only reader, in a worker thread since it decodes every image); only a
valid capture is moved into the session, with its row, in one transaction. Every
failure path deletes the staging file, so nothing partial is ever kept.

Each upload holds a socket, a staging file and, while it is validated, a worker
thread, so uploads are bounded in number (:class:`UploadSlots`: 503 past the
limit) and in time between two chunks (408 for a stalled client). A client that
disconnects mid-upload is logged in one line: it is a network event, not a bug.
A full disk answers 507 (:class:`backend.storage.StorageFull`).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
from collections.abc import AsyncGenerator, Iterator
from pathlib import Path

from fastapi import HTTPException, Request
from starlette.concurrency import run_in_threadpool
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

from backend.storage import (
    CaptureRecord,
    Storage,
    StorageFull,
    fsync_file,
    is_disk_full,
)
from pipeline.capture import CaptureLimits, load_capture
from pipeline.errors import CaptureError

RAW_TYPES = ("application/zip", "application/x-zip-compressed", "application/octet-stream")
FORM_FIELD = "capture"
_CHUNK = 1 << 20
#: ``Retry-After`` (seconds) of a 503 for an upload over the concurrency limit.
RETRY_AFTER_S = 5

log = logging.getLogger(__name__)


class UploadTooLarge(Exception):
    pass


class UploadStalled(Exception):
    pass


def _too_large(limit: int) -> HTTPException:
    return HTTPException(413, f"the capture upload exceeds the limit of {limit} bytes")


class UploadSlots:
    """At most ``limit`` uploads at once (used on the event loop only, hence no lock).

    Why a count and not a queue: a waiting upload would still hold its socket, which is
    what the limit protects; the client is told to come back instead (503, ``Retry-After``).
    """

    def __init__(self, limit: int):
        self.limit = limit
        self.active = 0

    @contextlib.contextmanager
    def slot(self) -> Iterator[None]:
        """Hold one slot for the ``with`` block.

        Raises:
            HTTPException: 503 with ``Retry-After`` while all slots are taken.
        """
        if self.active >= self.limit:
            raise HTTPException(
                503,
                f"{self.limit} capture uploads are in progress, the most this server takes at "
                f"once; retry in {RETRY_AFTER_S} s",
                headers={"Retry-After": str(RETRY_AFTER_S), "Connection": "close"},
            )
        self.active += 1
        try:
            yield
        finally:
            self.active -= 1


class _UploadBody:
    """A request body read as an upload: at most ``limit`` bytes, none of its gaps over ``read_timeout_s``.

    ``received`` counts the bytes read so far (for the log line of a disconnect).
    """

    def __init__(self, request: Request, limit: int, read_timeout_s: float):
        self._request = request
        self.limit = limit
        self.read_timeout_s = read_timeout_s
        self.received = 0

    async def chunks(self) -> AsyncGenerator[bytes, None]:
        stream = self._request.stream()
        while True:
            try:
                async with asyncio.timeout(self.read_timeout_s):
                    chunk = await anext(stream)
            except StopAsyncIteration:
                return
            except TimeoutError:
                raise UploadStalled from None
            self.received += len(chunk)
            if self.received > self.limit:
                raise UploadTooLarge
            yield chunk


async def _stage_raw(body: _UploadBody, request: Request, dest: Path) -> str:
    h = hashlib.sha256()
    with open(dest, "wb") as f:
        async for chunk in body.chunks():
            h.update(chunk)
            f.write(chunk)
    return h.hexdigest()


async def _stage_form(body: _UploadBody, request: Request, dest: Path) -> str:
    parser = MultiPartParser(request.headers, body.chunks(), max_files=1, max_fields=16)
    try:
        form = await parser.parse()
    except MultiPartException as e:
        raise HTTPException(400, f"malformed multipart body: {e.message}") from None
    try:
        upload = form.get(FORM_FIELD)
        if upload is None or isinstance(upload, str):
            raise HTTPException(400, f"the multipart form needs a file field named {FORM_FIELD!r}")
        h = hashlib.sha256()
        with open(dest, "wb") as f:
            while chunk := await upload.read(_CHUNK):
                h.update(chunk)
                f.write(chunk)
        return h.hexdigest()
    finally:
        await form.close()


async def receive_capture(
    request: Request,
    storage: Storage,
    session_id: str,
    limit: int,
    limits: CaptureLimits = CaptureLimits(),
    *,
    read_timeout_s: float = 30.0,
    slots: UploadSlots | None = None,
) -> CaptureRecord:
    """Store the capture in ``request``'s body for ``session_id``, or raise an HTTPException.

    Args:
        read_timeout_s: The longest wait for the next chunk of the body.
        slots: The server's upload slots; None for no limit on concurrent uploads.

    Raises:
        HTTPException: 400 (empty or malformed body; the client disconnected), 408 (no data
            for ``read_timeout_s``), 413 (over ``limit`` bytes), 415 (unsupported content type),
            422 (not a valid capture, with the reason), 503 (all upload slots taken).
        StorageFull: the disk is full (507).
    """
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in RAW_TYPES and ctype != "multipart/form-data":
        raise HTTPException(
            415,
            f"send the capture .zip as application/zip (or multipart/form-data field {FORM_FIELD!r}), "
            f"not {ctype or 'no content type'}",
        )
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise _too_large(limit)
    with slots.slot() if slots is not None else contextlib.nullcontext():
        return await _receive(request, storage, session_id, ctype, _UploadBody(request, limit, read_timeout_s), limits)


async def _receive(
    request: Request, storage: Storage, session_id: str, ctype: str, body: _UploadBody, limits: CaptureLimits
) -> CaptureRecord:
    staged = storage.staging_path(".zip")
    try:
        try:
            digest = await (_stage_form if ctype == "multipart/form-data" else _stage_raw)(body, request, staged)
        except UploadTooLarge:
            raise _too_large(body.limit) from None
        except UploadStalled:
            log.info(
                "capture upload to session %s: no data for %g s after %d bytes; abandoned",
                session_id,
                body.read_timeout_s,
                body.received,
            )
            raise HTTPException(
                408,
                f"the upload stalled: no data for {body.read_timeout_s:g} s; send it again",
                headers={"Connection": "close"},
            ) from None
        except ClientDisconnect:
            log.info("capture upload to session %s: the client disconnected after %d bytes", session_id, body.received)
            raise HTTPException(400, "the client disconnected during the upload") from None
        if staged.stat().st_size == 0:
            raise HTTPException(400, "the request body is empty; send the capture .zip")
        try:
            capture = await run_in_threadpool(load_capture, staged, limits)
        except CaptureError as e:
            raise HTTPException(422, f"invalid capture: {e}".replace(str(staged), "upload")) from None
        await run_in_threadpool(fsync_file, staged)
        return await run_in_threadpool(
            lambda: storage.store_capture(
                session_id,
                staged,
                sha256=digest,
                n_views=len(capture.views),
                n_points=len(capture.pointcloud),
                n_priors=len(capture.priors),
                posture_hint=capture.posture_hint,
                simulation=capture.is_simulation,
            )
        )
    except OSError as e:  # staging on a full disk (a full disk in the store raises StorageFull itself)
        if is_disk_full(e):
            raise StorageFull("the upload was not stored") from e
        raise
    finally:
        staged.unlink(missing_ok=True)
