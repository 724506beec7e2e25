"""One session's console: a viser server kept in step with the backend, one view per browser tab.

:class:`ConsoleServer` starts a viser server (on loopback only: viser checks no
credential, so the service proxies it behind the expert's, see :mod:`backend.scenes`;
the expert page embeds it through that proxy) and runs a poller thread that asks the
backend (:class:`~console.client.BackendClient`) for the session, its captures,
registrations and target decisions, and follows a running registration job's event
stream for the progress bar. Each browser tab that connects is a
:class:`~console.viewer.Viewer` with its own scene and panel; the console hands each the
session's state when it connects and every change after.

The console decides nothing: the page beside the scene approves, rejects and re-runs
(through the service). The page's selection reaches a viewer as a *scene request*, which
the console follows from the service's ``GET .../scene/requests`` stream; the viewer's
selection and adjusted pose reach the page through the viewer's panel (docs/console.md).
The backend stays the only source of truth, so the scene, the panel and the page agree
after the next poll (about a second).
"""

from __future__ import annotations

import contextlib
import io
import logging
import shutil
import tempfile
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from console.client import BackendClient, BackendError
from console.scene import CameraPose, first_view
from console.state import ConsoleError, JobStatus, RegistrationQuality, SessionStatus, TargetState
from console.viewer import Viewer
from pipeline.capture import Capture, load_capture
from pipeline.netaddr import is_loopback
from pipeline.registration import RegistrationResult, load_result
from pipeline.spec import MAX_ADJUSTMENT_M

if TYPE_CHECKING:  # imported when the console starts (start()), not with this module
    import viser

log = logging.getLogger(__name__)

# A tab that closes while a refresh draws into it: viser warns that the updates will never be delivered,
# which is true and harmless (its viewer is dropped as soon as viser reports the disconnect).
warnings.filterwarnings("ignore", message="Queued a .* on a closed connection", category=UserWarning)

CaptureLoader = Callable[[str], Capture]


class ConsoleServer:
    """A viser server showing one session, with the expert's controls.

    Args:
        client: The backend client (the session and its expert token).
        host: The loopback address viser listens on. viser asks for no credential and its panel
            acts with the session's expert token, so it must not be reachable from other
            machines: the service proxies it (``/api/sessions/{id}/scene/...``) behind the
            expert's credential.
        port: viser's port (0: any free one; a busy port moves to the next free one).
        poll_interval: Seconds between polls of the backend.
        capture_loader: ``capture_id -> Capture``; default downloads the capture's .zip
            from the service (``GET /api/sessions/{id}/captures/{capture_id}``). Without a
            capture the scene shows the registration only (no points, no cameras).

    Raises:
        ValueError: ``host`` is not a loopback address.

    Attributes:
        viewers: The connected viewers (browser tabs), by viser client id.
        capture: The capture shown, if any.
        result: The registration shown, if any.
        targets: Its targets' states, as the service last said.
        status: The last session status read.
        registration_id: The registration shown.
        quality: Its quality check.
        error: The last poll's error, if any (also shown in the panels).
        max_adjustment_m: The service's limit (m) on an adjusted pose's distance from its proposal,
            read from ``GET /api/spec`` at the first poll (until then the default of its setting).
    """

    def __init__(
        self,
        client: BackendClient,
        *,
        host: str = "127.0.0.1",
        port: int = 8081,
        poll_interval: float = 1.0,
        capture_loader: CaptureLoader | None = None,
    ):
        if not is_loopback(host):
            raise ValueError(
                f"the 3D console listens on loopback only, not on {host!r}: viser checks no credential "
                "and acts as the session's expert; the service proxies it behind the expert's "
                "credential (docs/console.md)"
            )
        self.client = client
        self.host, self._port = host, port
        self.poll_interval = poll_interval
        self.capture_loader = capture_loader
        self.viser: viser.ViserServer | None = None
        self.viewers: dict[int, Viewer] = {}
        self.capture: Capture | None = None
        self.result: RegistrationResult | None = None
        self.targets: list[TargetState] = []
        self.status: SessionStatus | None = None
        self.registration_id: str | None = None
        self.quality: RegistrationQuality | None = None
        self.capture_id: str | None = None
        self.error: str | None = None
        self.max_adjustment_m = MAX_ADJUSTMENT_M
        self._spec_read = False
        self._cache = Path(tempfile.mkdtemp(prefix="pipg-console-"))
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self._follower: threading.Thread | None = None
        self._requests: threading.Thread | None = None
        self._followed_job: str | None = None
        self._live_job: JobStatus | None = None
        self._capture_download_missing = False
        self._first_view: CameraPose | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> ConsoleServer:
        import viser

        with _quiet():  # viser prints a banner whatever `verbose` says; the console prints its own URL
            self.viser = viser.ViserServer(host=self.host, port=self._port, label="PIPG", verbose=False)
        self.viser.on_client_connect(self._on_client)
        self.viser.on_client_disconnect(self._on_client_gone)
        self.refresh_safely()
        self._poller = threading.Thread(target=self._poll, name="pipg-console-poll", daemon=True)
        self._poller.start()
        self._requests = threading.Thread(target=self._follow_requests, name="pipg-console-requests", daemon=True)
        self._requests.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in (self._poller, self._follower, self._requests):
            if t is not None and t.is_alive():
                t.join(timeout=5)
        if self.viser is not None:
            with _quiet():
                self.viser.stop()
            self.viser = None
        self.client.close()
        shutil.rmtree(self._cache, ignore_errors=True)

    @property
    def port(self) -> int:
        """The port viser actually listens on."""
        return int(self.viser.get_port()) if self.viser is not None else self._port

    def url(self, host: str | None = None) -> str:
        return f"http://{host or self.host}:{self.port}"

    def __enter__(self) -> ConsoleServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ polling

    def _poll(self) -> None:
        while not self._stop.wait(self.poll_interval):
            self.refresh_safely()

    def refresh_safely(self) -> None:
        """:meth:`refresh`, reporting failures in the panels instead of raising."""
        try:
            self.refresh()
            self.error = None
        except ConsoleError as e:
            self.error = str(e)
            log.warning("console: %s", e)
            for v in self._viewers():
                v.gui.status.content = f"**Service problem:** {e}"
        except Exception as e:  # keep polling whatever happens; log it for a bug report
            self.error = f"{type(e).__name__}: {e}"
            log.exception("console refresh failed")

    def _viewers(self) -> list[Viewer]:
        with self._lock:
            return list(self.viewers.values())

    def viewer(self, viewer_id: str) -> Viewer | None:
        """The connected viewer with this id (the one its panel publishes), if any."""
        with self._lock:
            return next((v for v in self.viewers.values() if v.id == viewer_id), None)

    def refresh(self) -> None:
        """One round: session status, new capture or registration, target decisions; every viewer shown them."""
        with self._lock:
            if self.viser is None:
                raise ConsoleError("the console has no viser server to refresh: start it first")
            if not self._spec_read:
                # Why from the service: the limit is its setting, so a panel that checked the default would
                # offer adjustments the service refuses (or refuse some it accepts).
                self.max_adjustment_m = float(self.client.spec()["max_adjustment_m"])
                self._spec_read = True
            status = self.client.session()
            self.status = status
            job = status.latest_job
            if job is not None and job.active:
                self._follow(job.job_id)
                job = self._live_job if self._live_job is not None and self._live_job.job_id == job.job_id else job
            rid = status.latest_registration
            cid = status.registration_captures.get(rid) if rid else status.latest_capture
            if cid and cid != self.capture_id:
                capture = self._load_capture(cid)
                if capture is not None:
                    self.capture, self.capture_id = capture, cid
                    for v in self.viewers.values():
                        v.show_capture(capture)
                    if self.result is None:
                        self._set_first_view(first_view(capture, None), move_viewers=False)
            if rid and rid != self.registration_id:
                t = time.perf_counter()
                result = load_result(self.client.download_result(rid, self._cache / f"registration-{rid}"))
                self.result, self.registration_id, self.targets = result, rid, []
                for v in self.viewers.values():
                    v.show_registration(result)
                log.info("console: showing registration %s (%.2f s to fetch and draw)", rid, time.perf_counter() - t)
                self._set_first_view(first_view(self.capture, result), move_viewers=True)
            if self.registration_id is not None:
                self.quality = status.registration_qualities.get(self.registration_id)
                reg, targets = self.client.targets(self.registration_id)
                if reg == self.registration_id:
                    self.targets = list(targets)
                    for v in self.viewers.values():
                        v.show_targets(self.registration_id, self.quality, self.targets)
            for v in self.viewers.values():
                v.show_status(status, job)

    def _set_first_view(self, pose: CameraPose | None, move_viewers: bool) -> None:
        """The camera a viewer starts with; ``move_viewers`` moves the connected ones there too (a new
        registration: the patient may have moved)."""
        if pose is None or self.viser is None:
            return
        self._first_view = pose
        cam = self.viser.initial_camera
        cam.position, cam.look_at, cam.up = pose.position, pose.look_at, pose.up
        if move_viewers:
            for v in self.viewers.values():
                v.look(pose)

    def _load_capture(self, capture_id: str) -> Capture | None:
        if self.capture_loader is not None:
            return self.capture_loader(capture_id)
        if self._capture_download_missing:
            return None
        path = self._cache / f"capture-{capture_id}.zip"
        try:
            self.client.download_capture(capture_id, path)
        except BackendError as e:
            # An older service without the download route answers the framework's bare 404/405.
            if e.status == 405 or (e.status == 404 and e.detail == "Not Found"):
                self._capture_download_missing = True
                log.warning("console: the service offers no capture download (%s); showing registrations only", e)
                return None
            raise
        return load_capture(path)

    # ------------------------------------------------------------------ viewers

    def _on_client(self, client: viser.ClientHandle) -> None:
        """A browser tab connected: its own scene and panel, shown everything the session holds now."""
        with self._lock:
            viewer = Viewer(client, lambda: self.max_adjustment_m)
            if self.capture is not None:
                viewer.show_capture(self.capture)
            if self.result is not None:
                viewer.show_registration(self.result)
                viewer.show_targets(self.registration_id, self.quality, self.targets)
            if self.status is not None:
                viewer.show_status(self.status, self._live_job or self.status.latest_job)
            viewer.look(self._first_view)
            self.viewers[client.client_id] = viewer
        log.info("console: viewer %s connected (%d viewing)", viewer.id, len(self.viewers))

    def _on_client_gone(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self.viewers.pop(client.client_id, None)

    def _follow_requests(self) -> None:
        """Follow the page's scene requests (a selection for one viewer) until the console stops.

        The stream breaks when the service restarts or the link drops: it is opened again a second later.
        """
        while not self._stop.is_set():
            try:
                for request in self.client.scene_requests(stop=self._stop):
                    self.apply_request(request.viewer, request.plane)
            except ConsoleError as e:
                log.info("console: scene requests: %s (again in 1 s)", e)
            self._stop.wait(1.0)

    def apply_request(self, viewer_id: str, plane: str | None) -> bool:
        """Select ``plane`` (None: nothing) for one viewer and frame it, as the page asked.

        Returns:
            Whether that viewer is connected here and has that target.
        """
        viewer = self.viewer(viewer_id)
        if viewer is None:
            log.info("console: a selection for viewer %s, which is not connected", viewer_id)
            return False
        try:
            viewer.gui.select(plane) if plane is not None else viewer.gui.clear_selection()
        except ConsoleError as e:  # a plane of another registration (the page was a poll behind)
            log.info("console: viewer %s: %s", viewer_id, e)
            return False
        return True

    def _follow(self, job_id: str) -> None:
        """Follow a job's event stream in a thread (progress faster than polling)."""
        if self._followed_job == job_id and self._follower is not None and self._follower.is_alive():
            return
        self._followed_job = job_id

        def run() -> None:
            try:
                for job in self.client.job_events(job_id):
                    self._live_job = job
                    if self._stop.is_set():
                        return
                    if self.status is not None:
                        for v in self._viewers():
                            v.show_status(self.status, job)
                    if not job.active:
                        break
            except ConsoleError as e:
                log.info("console: job stream of %s ended: %s", job_id, e)
            self.refresh_safely()

        self._follower = threading.Thread(target=run, name="pipg-console-job", daemon=True)
        self._follower.start()


@contextlib.contextmanager
def _quiet():
    """Swallow stdout (viser's rich banner and "Server stopped" line)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield
