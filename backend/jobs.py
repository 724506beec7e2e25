"""Long-running jobs (registrations) off the event loop, with progress, cancellation and persistence.

A job is a plain callable ``fn(progress) -> result`` run in a worker thread of a
bounded pool (``max_workers`` at once; the rest wait in state ``queued``). It reports
``progress(stage, fraction)``; every change is persisted in SQLite and published on
the event loop to watchers (the SSE stream, the headset data channel).

Cancellation is cooperative, because Python cannot safely kill a thread: once
:meth:`JobRunner.cancel` is called, the job's next ``progress`` call raises
:class:`JobCancelled`. The registration pipeline calls ``progress`` often (at least
once per stage and per optimiser iteration block), so a cancelled registration stops
within a fraction of a second. A job that never calls ``progress`` again runs to the end.

A job that raises is stored as ``failed`` with its message; the exception never
leaves the worker, so a failing job cannot take the server down.

States: ``queued`` → ``running`` → ``done`` | ``failed`` | ``cancelled``
(``queued`` → ``cancelled`` directly when cancelled before it starts).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import json
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

from backend.storage import JobRecord, Storage, StorageError
from pipeline.errors import PipgError
from pipeline.spec import TERMINAL_JOB_STATES, JobStateName

log = logging.getLogger(__name__)

ProgressFn = Callable[[str, float], None]
JobFn = Callable[[ProgressFn], Any]
JobListener = Callable[[JobRecord], None]

#: Progress is published when the stage changes or the fraction moves by this much,
#: which bounds a job to about 100 updates per stage however often it calls ``progress``.
FRACTION_STEP = 0.01
#: Within a stage, progress is written to the database at most this often (every write is
#: an fsync; readers of a live job get its in-memory state, and a restart fails it anyway).
#: State changes and new stages are always written at once.
PERSIST_INTERVAL_S = 0.5


class JobCancelled(BaseException):
    """Raised inside a job by its ``progress`` callback once cancellation was requested.

    A BaseException, like :class:`asyncio.CancelledError`: a broad ``except Exception``
    in a pipeline stage must not swallow a cancellation.
    """


class JobNotFound(KeyError):
    pass


class Progress:
    """The ``progress(stage, fraction)`` callback handed to a job (also tells it its ``job_id``).

    ``fraction`` is clamped to [0, 1] (NaN counts as 0). Raises :class:`JobCancelled`
    once cancellation was requested: that is how a job stops.
    """

    def __init__(self, runner: JobRunner, job_id: str, cancel: threading.Event):
        self.job_id = job_id
        self._runner = runner
        self._cancel = cancel
        self._stage = "starting"
        self._fraction = 0.0
        self._persisted_at = time.monotonic()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def __call__(self, stage: str, fraction: float) -> None:
        if self._cancel.is_set():
            raise JobCancelled(self.job_id)
        f = float(fraction)
        f = 0.0 if math.isnan(f) else min(1.0, max(0.0, f))
        stage = str(stage)
        moved = abs(f - self._fraction) >= FRACTION_STEP or (f == 1.0 and self._fraction != 1.0)
        if stage != self._stage or moved:
            now = time.monotonic()
            persist = stage != self._stage or now - self._persisted_at >= PERSIST_INTERVAL_S
            self._stage, self._fraction = stage, f
            if persist:
                self._persisted_at = now
            self._runner._update(self.job_id, persist=persist, stage=stage, fraction=f)


@dataclass
class _Active:
    """A job this runner has not finished yet (mutable; guarded by ``JobRunner._lock``)."""

    record: JobRecord
    cancel: threading.Event = field(default_factory=threading.Event)
    future: concurrent.futures.Future | None = None
    version: int = 0


class JobRunner:
    """Runs jobs in a thread pool and keeps their state in :class:`~backend.storage.Storage`.

    Args:
        storage: Where job rows live.
        max_workers: Jobs running at once.

    Call :meth:`start` on the event loop before submitting and :meth:`shutdown` at the end.
    """

    def __init__(self, storage: Storage, max_workers: int = 2):
        self.storage = storage
        self.max_workers = max_workers
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="pipg-job")
        self._lock = threading.Lock()
        self._active: dict[str, _Active] = {}
        self._watchers: dict[str, set[asyncio.Queue]] = {}
        self._listeners: list[JobListener] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._shutting_down = False

    # ------------------------------------------------------------------ lifecycle

    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Bind to the event loop on which watchers and listeners are served."""
        self._loop = loop or asyncio.get_running_loop()

    async def shutdown(self, grace_s: float = 5.0) -> None:
        """Stop: queued jobs never start, running ones are asked to cancel and given ``grace_s``.

        Jobs interrupted this way keep their ``queued``/``running`` row, which the next
        start marks failed ("interrupted by a server restart"): the record then says
        the truth whether the server stopped cleanly or crashed.
        """
        with self._lock:
            self._shutting_down = True
            active = list(self._active.values())
        for a in active:
            a.cancel.set()
        self._pool.shutdown(wait=False, cancel_futures=True)
        futures = [a.future for a in active if a.future is not None]
        if futures:
            await asyncio.get_running_loop().run_in_executor(
                None, lambda: concurrent.futures.wait(futures, timeout=grace_s)
            )
        for qs in self._watchers.values():
            for q in qs:
                q.put_nowait(None)

    # ------------------------------------------------------------------ public API

    def add_listener(self, listener: JobListener) -> None:
        """Call ``listener(job)`` on the event loop after every published change of any job."""
        self._listeners.append(listener)

    def submit(self, session_id: str, kind: str, fn: JobFn, params: dict[str, Any] | None = None) -> JobRecord:
        """Persist a new ``queued`` job and schedule ``fn``. Returns the queued record."""
        if self._shutting_down:
            raise RuntimeError("the job runner is shutting down")
        rec = self.storage.create_job(session_id, kind, params)
        active = _Active(rec)
        with self._lock:
            self._active[rec.id] = active
            active.future = self._pool.submit(self._run, rec.id, fn)
        self._publish_threadsafe(rec.id)
        return rec

    def get(self, job_id: str) -> JobRecord | None:
        """The job's current state: live for jobs in progress, else as stored."""
        with self._lock:
            a = self._active.get(job_id)
            if a is not None:
                return a.record
        return self.storage.get_job(job_id)

    def cancel(self, job_id: str) -> JobRecord:
        """Request cancellation. A queued job is cancelled at once; a running one at its next
        ``progress`` call; a finished one is left as it is. Returns the state after the request.
        Idempotent."""
        with self._lock:
            a = self._active.get(job_id)
        if a is None:
            rec = self.storage.get_job(job_id)
            if rec is None:
                raise JobNotFound(job_id)
            return rec
        a.cancel.set()
        if a.future is not None and a.future.cancel():  # it had not started
            self._finish(job_id, state="cancelled", error="cancelled before it started")
        return self.get(job_id) or a.record

    def cancel_session(self, session_id: str) -> None:
        """Cancel every unfinished job of a session (it is being deleted)."""
        with self._lock:
            ids = [j for j, a in self._active.items() if a.record.session_id == session_id]
        for j in ids:
            self.cancel(j)

    def active_jobs(self) -> list[JobRecord]:
        with self._lock:
            return [a.record for a in self._active.values()]

    async def watch(self, job_id: str, heartbeat_s: float | None = None) -> AsyncIterator[JobRecord | None]:
        """Yield the job's current state, then every change, ending after a terminal state.

        Yields ``None`` after ``heartbeat_s`` without a change (for keep-alives), and
        stops early if the runner shuts down.
        """
        q: asyncio.Queue = asyncio.Queue()
        self._watchers.setdefault(job_id, set()).add(q)
        try:
            with self._lock:
                a = self._active.get(job_id)
                current = (a.version, a.record) if a else None
            if current is None:
                rec = self.storage.get_job(job_id)
                if rec is None:
                    raise JobNotFound(job_id)
                current = (0, rec)
            last_version, rec = current
            yield rec
            while not rec.terminal:
                try:
                    item = await asyncio.wait_for(q.get(), heartbeat_s) if heartbeat_s else await q.get()
                except TimeoutError:
                    yield None
                    continue
                if item is None:  # shutdown
                    return
                version, rec = item
                if version <= last_version:  # already reported in the initial state
                    continue
                last_version = version
                yield rec
        finally:
            qs = self._watchers.get(job_id)
            if qs is not None:
                qs.discard(q)
                if not qs:
                    self._watchers.pop(job_id, None)

    # ------------------------------------------------------------------ worker side

    def _run(self, job_id: str, fn: JobFn) -> None:
        with self._lock:
            a = self._active[job_id]
        try:
            self._update(job_id, state="running", started_at=time.time(), stage="starting", fraction=0.0)
            result = fn(Progress(self, job_id, a.cancel))
            try:
                json.dumps(result, allow_nan=False)
            except (TypeError, ValueError) as e:
                raise TypeError(f"the job's result is not JSON-serialisable ({e})") from None
        except JobCancelled:
            if self._shutting_down:
                log.info("job %s interrupted by shutdown", job_id)
                self._forget(job_id)
            else:
                self._finish(job_id, state="cancelled", error="cancelled")
        except Exception as e:  # a failing job is a result, never a server crash
            if not isinstance(e, PipgError):
                log.exception("job %s failed", job_id)
            msg = str(e) if isinstance(e, PipgError) else f"{type(e).__name__}: {e}"
            self._finish(job_id, state="failed", error=msg)
        else:
            self._finish(job_id, state="done", fraction=1.0, result=result)

    def _update(self, job_id: str, persist: bool = True, **fields: Any) -> None:
        """Publish (and, if ``persist``, store) a change of a live job."""
        with self._lock:
            a = self._active.get(job_id)
            if a is None:
                return
            a.record = dataclasses.replace(a.record, **fields, updated_at=time.time())
            a.version += 1
        try:
            if persist:
                self.storage.update_job(job_id, **fields)
        except StorageError:  # closed during shutdown: the restart will mark the job interrupted
            pass
        self._publish_threadsafe(job_id)

    def _finish(self, job_id: str, state: JobStateName, **fields: Any) -> None:
        """End a live job in ``state``, one of the terminal states."""
        if state not in TERMINAL_JOB_STATES:
            raise ValueError(f"a job ends done, failed or cancelled, not {state!r}")
        fields["state"] = state
        with self._lock:
            a = self._active.get(job_id)
            if a is not None:  # the last progress may not have been written yet
                fields.setdefault("stage", a.record.stage)
                fields.setdefault("fraction", a.record.fraction)
        self._update(job_id, finished_at=time.time(), **fields)
        self._forget(job_id)

    def _forget(self, job_id: str) -> None:
        with self._lock:
            self._active.pop(job_id, None)

    # ------------------------------------------------------------------ publishing (event loop)

    def _publish_threadsafe(self, job_id: str) -> None:
        with self._lock:
            a = self._active.get(job_id)
            if a is None:
                return
            item = (a.version, a.record)
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # loop closed between the check and the call
            loop.call_soon_threadsafe(self._publish, item)

    def _publish(self, item: tuple[int, JobRecord]) -> None:
        rec = item[1]
        for q in self._watchers.get(rec.id, ()):
            q.put_nowait(item)
        for listener in self._listeners:
            try:
                listener(rec)
            except Exception:
                log.exception("job listener failed on job %s", rec.id)
