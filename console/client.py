"""The console's HTTP client of the PIPG service (docs/protocol.md), with the expert token.

Synchronous (httpx): the console calls it from its poller thread and from viser's
GUI callbacks, which run in a thread pool. Every refusal of the service becomes a
:class:`~console.state.ConsoleError` carrying the service's ``detail`` and HTTP
status, so the GUI can show the expert exactly why.
"""

from __future__ import annotations

import json
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from console.state import (
    AuditEntry,
    ConsoleError,
    JobStatus,
    SessionStatus,
    TargetState,
    ViewerRequest,
)
from pipeline.spec import RESULT_FILES

#: Sent as ``X-PIPG-Client``: the audit log then says the decision came from the 3D console.
CLIENT_NAME = "viser-console"


class BackendError(ConsoleError):
    """The service refused a request: ``status`` is the HTTP status, ``detail`` its reason."""

    def __init__(self, method: str, path: str, status: int, detail: str):
        super().__init__(f"{method} {path}: HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


def _detail(r: httpx.Response) -> str:
    try:
        d = r.json().get("detail", r.text)
    except (ValueError, AttributeError):
        return r.text[:500]
    if isinstance(d, list):  # a validation error: [{"loc", "msg"}, ...]
        return "; ".join(str(e.get("msg", e)) if isinstance(e, dict) else str(e) for e in d)
    return str(d)


class BackendClient:
    """One session of the service, seen by its expert.

    Args:
        base_url: ``http://host:port`` of the service.
        session_id: The session.
        token: The session's expert token.
        timeout: Seconds per request (downloads and the event stream get longer).
        client_name: The ``X-PIPG-Client`` header of every request (the audit log records it).
    """

    def __init__(
        self, base_url: str, session_id: str, token: str, timeout: float = 10.0, client_name: str = CLIENT_NAME
    ):
        self.base_url = base_url.rstrip("/")
        self.session_id = session_id
        headers = {"Authorization": f"Bearer {token}", "X-PIPG-Client": client_name}
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)
        self._token = token

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> BackendClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ plumbing

    @property
    def _s(self) -> str:
        return f"/api/sessions/{self.session_id}"

    def _request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        try:
            r = self._http.request(method, path, **kw)
        except httpx.HTTPError as e:
            raise ConsoleError(
                f"{method} {path}: the service at {self.base_url} is unreachable ({type(e).__name__}: {e})"
            ) from None
        if r.status_code >= 400:
            raise BackendError(method, path, r.status_code, _detail(r))
        return r

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        return self._request(method, path, **kw).json()

    def spec(self) -> dict[str, Any]:
        """``GET /api/spec``: the closed sets and limits the service uses (docs/protocol.md)."""
        return self._json("GET", "/api/spec")

    # ------------------------------------------------------------------ session

    def session(self) -> SessionStatus:
        """``GET /api/sessions/{id}``."""
        return SessionStatus.from_json(self._json("GET", self._s))

    def session_json(self) -> dict[str, Any]:
        """The raw session document (headset pose, video statistics...)."""
        return self._json("GET", self._s)

    def issue_token(self, name: str, role: str = "expert") -> dict[str, Any]:
        """``POST .../tokens``: a token of ``role`` for the person ``name``, issued with this client's token.

        Only the session's own expert token issues (on a server without an operator token); the
        audit log then records everything the new token does under ``name``.

        Returns:
            ``{"id", "session_id", "name", "role", "token", "created_at"}``; the token is shown only here.
        """
        return self._json("POST", f"{self._s}/tokens", json={"name": name, "role": role})

    # ------------------------------------------------------------------ targets and decisions

    def targets(self, registration_id: str | None = None) -> tuple[str | None, list[TargetState]]:
        """``GET .../targets``: the registration they belong to (None: no registration yet) and its targets."""
        params = {"registration_id": registration_id} if registration_id else None
        doc = self._json("GET", f"{self._s}/targets", params=params)
        return doc.get("registration_id"), [TargetState.from_json(t) for t in doc.get("targets", [])]

    def approve(
        self,
        plane: str,
        T_world_probe: np.ndarray | None = None,
        registration_id: str | None = None,
        override_reason: str | None = None,
    ) -> dict[str, Any]:
        """``POST .../targets/{plane}/approve``, with an adjusted (4,4) pose if given.

        ``override_reason`` sends ``override: true`` with it: needed for a target of a
        low-confidence registration (its quality check failed), and recorded in the audit log.

        Raises:
            BackendError: e.g. 409 for a low-confidence registration without an override, 422 for a
                pose farther than the service allows from the proposal or a missing/too long reason.
        """
        body: dict[str, Any] = {}
        if T_world_probe is not None:
            body["T_world_probe"] = np.asarray(T_world_probe, dtype=np.float64).tolist()
        if registration_id is not None:
            body["registration_id"] = registration_id
        if override_reason is not None:
            body["override"] = True
            body["override_reason"] = override_reason
        return self._json("POST", f"{self._s}/targets/{plane}/approve", json=body or None)

    def reject(self, plane: str, reason: str | None = None, registration_id: str | None = None) -> dict[str, Any]:
        """``POST .../targets/{plane}/reject`` (withdraws an approval the headset holds)."""
        body: dict[str, Any] = {}
        if reason:
            body["reason"] = reason
        if registration_id is not None:
            body["registration_id"] = registration_id
        return self._json("POST", f"{self._s}/targets/{plane}/reject", json=body or None)

    def audit(self) -> list[AuditEntry]:
        """``GET .../audit``: every decision and delivery, oldest first."""
        doc = self._json("GET", f"{self._s}/audit")
        entries = doc.get("entries", []) if isinstance(doc, dict) else doc
        return [AuditEntry.from_json(e) for e in entries]

    # ------------------------------------------------------------------ registrations and jobs

    def start_registration(self, capture_id: str | None = None, **options: str) -> JobStatus:
        """``POST .../registrations`` (options: ``mode``, ``priors``, ``preset``); the queued job."""
        body = {k: v for k, v in {"capture_id": capture_id, **options}.items() if v is not None}
        return JobStatus.from_json(self._json("POST", f"{self._s}/registrations", json=body or None))

    def job(self, job_id: str) -> JobStatus:
        return JobStatus.from_json(self._json("GET", f"/api/jobs/{job_id}"))

    def job_events(self, job_id: str, timeout: float = 60.0) -> Iterator[JobStatus]:
        """Follow ``GET /api/jobs/{id}/events`` (server-sent events) until the job ends.

        Yields the job's state now and after every change. ``timeout`` bounds the wait
        for each line (the service sends keep-alives every 15 s).
        """
        for data in self._events(f"/api/jobs/{job_id}/events", timeout):
            yield JobStatus.from_json(data)

    def scene_requests(self, stop: threading.Event | None = None, timeout: float = 30.0) -> Iterator[ViewerRequest]:
        """Follow ``GET .../scene/requests`` (server-sent events): the page's selections for its viewers.

        Yields each request as it comes; returns when ``stop`` is set (checked at every line: the
        service sends a keep-alive every 2 s) or the service ends the stream.

        Raises:
            BackendError: the service refused (401, 403...).
            ConsoleError: the stream broke (the service stopped, the link dropped).
        """
        for data in self._events(f"{self._s}/scene/requests", timeout, stop):
            yield ViewerRequest.from_json(data)

    def _events(self, path: str, timeout: float, stop: threading.Event | None = None) -> Iterator[Any]:
        """The JSON ``data`` of each server-sent event of ``GET path``, until the stream ends or ``stop`` is set.

        httpx reads the lines; the event framing (``data:`` lines, a blank line ending an event) is a few
        lines here rather than a dependency.
        """
        try:
            with self._http.stream(
                "GET", path, headers={"Accept": "text/event-stream"}, timeout=httpx.Timeout(10.0, read=timeout)
            ) as r:
                if r.status_code >= 400:
                    r.read()
                    raise BackendError("GET", path, r.status_code, _detail(r))
                data: list[str] = []
                for line in r.iter_lines():
                    if stop is not None and stop.is_set():
                        return
                    if line.startswith("data:"):
                        data.append(line[5:].strip())
                    elif line == "" and data:
                        yield json.loads("\n".join(data))
                        data = []
        except httpx.HTTPError as e:
            raise ConsoleError(f"GET {path}: the event stream broke ({type(e).__name__}: {e})") from None

    def download_result(self, registration_id: str, dest: str | Path | None = None) -> Path:
        """Fetch a registration's result files into ``dest`` (default a new temporary directory).

        The directory then reads with :func:`pipeline.registration.load_result`.
        """
        out = Path(dest) if dest is not None else Path(tempfile.mkdtemp(prefix=f"pipg-result-{registration_id[:8]}-"))
        out.mkdir(parents=True, exist_ok=True)
        for name in RESULT_FILES:
            r = self._request("GET", f"{self._s}/registrations/{registration_id}/files/{name}", timeout=60.0)
            (out / name).write_bytes(r.content)
        return out

    def download_capture(self, capture_id: str, dest: str | Path) -> Path:
        """Fetch a capture's .zip (``GET .../captures/{capture_id}``) to the file ``dest``.

        Raises:
            BackendError: 404/405 where the service offers no capture download.
        """
        r = self._request(
            "GET", f"{self._s}/captures/{capture_id}", timeout=120.0, headers={"Accept": "application/zip"}
        )
        if not r.headers.get("content-type", "").startswith(("application/zip", "application/octet-stream")):
            raise BackendError(
                "GET",
                f"{self._s}/captures/{capture_id}",
                r.status_code,
                f"expected the capture .zip, got {r.headers.get('content-type')!r}",
            )
        path = Path(dest)
        path.write_bytes(r.content)
        return path
