"""One session's console: a viser server kept in step with the backend.

:class:`ConsoleServer` starts a viser server (on loopback only: viser checks no
credential, so the service proxies it behind the expert's, see :mod:`backend.scenes`;
the expert page embeds it through that proxy), builds the :class:`~console.scene.SessionScene` and the
:class:`~console.gui.SessionGui`, and runs a poller thread that asks the backend
(:class:`~console.client.BackendClient`) for the session, its captures,
registrations and target decisions, and follows a running registration job's
event stream for the progress bar. The expert's clicks become backend calls
(approve, reject, re-run); the backend stays the only source of truth, so the
scene, the GUI and the web page agree after the next poll (about a second).
"""

from __future__ import annotations

import contextlib
import io
import logging
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from console.client import BackendClient, BackendError
from console.gui import SessionGui
from console.scene import CameraPose, SessionScene
from console.state import ConsoleError, JobStatus, SessionStatus
from pipeline.capture import Capture, load_capture
from pipeline.netaddr import is_loopback
from pipeline.registration import load_result
from pipeline.spec import MAX_ADJUSTMENT_M

if TYPE_CHECKING:  # imported when the console starts (start()), not with this module
    import viser

log = logging.getLogger(__name__)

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
        scene: The session's scene.
        gui: Its control panel (None until :meth:`start`).
        status: The last session status read.
        registration_id: The registration shown.
        errors: The last poll's error, if any (also shown in the panel).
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
        self.scene: SessionScene | None = None
        self.gui: SessionGui | None = None
        self.status: SessionStatus | None = None
        self.registration_id: str | None = None
        self.capture_id: str | None = None
        self.error: str | None = None
        self.max_adjustment_m = MAX_ADJUSTMENT_M
        self._spec_read = False
        self._cache = Path(tempfile.mkdtemp(prefix="pipg-console-"))
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self._follower: threading.Thread | None = None
        self._followed_job: str | None = None
        self._live_job: JobStatus | None = None
        self._capture_download_missing = False
        self._camera_set = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> ConsoleServer:
        import viser

        with _quiet():  # viser prints a banner whatever `verbose` says; the console prints its own URL
            self.viser = viser.ViserServer(host=self.host, port=self._port, label="PIPG", verbose=False)
        self.scene = SessionScene(self.viser.scene)
        self.gui = SessionGui(self.viser, self.scene, self)
        self.viser.on_client_connect(self._on_client)
        self.refresh_safely()
        self._poller = threading.Thread(target=self._poll, name="pipg-console-poll", daemon=True)
        self._poller.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in (self._poller, self._follower):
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
        """:meth:`refresh`, reporting failures in the panel instead of raising."""
        try:
            self.refresh()
            self.error = None
        except ConsoleError as e:
            self.error = str(e)
            log.warning("console: %s", e)
            if self.gui is not None:
                self.gui.status.content = f"**Service problem:** {e}"
        except Exception as e:  # keep polling whatever happens; log it for a bug report
            self.error = f"{type(e).__name__}: {e}"
            log.exception("console refresh failed")

    def refresh(self) -> None:
        """One round: session status, new capture or registration, target decisions."""
        with self._lock:
            if self.scene is None or self.gui is None:
                raise ConsoleError("the console has no scene to refresh: start it first")
            if not self._spec_read:
                # Why from the service: the limit is its setting, so a panel that checked the default would
                # offer approvals the service refuses (or refuse some it accepts).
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
                    self.scene.show_capture(capture)
                    self.capture_id = cid
                    if not self._camera_set and rid is None:
                        self._set_camera(self.scene.camera_pose(), initial_only=True)
            if rid and rid != self.registration_id:
                t = time.perf_counter()
                result = load_result(self.client.download_result(rid, self._cache / f"registration-{rid}"))
                self.scene.show_registration(result)
                self.registration_id = rid
                log.info("console: showing registration %s (%.2f s to fetch and draw)", rid, time.perf_counter() - t)
                self._set_camera(self.scene.camera_pose(), initial_only=self._camera_set)
                self._camera_set = True
            if self.registration_id is not None:
                # Before the targets: the approve buttons follow the verdict of the registration they act on.
                self.gui.set_quality(self.registration_id, status.registration_qualities.get(self.registration_id))
                reg, targets = self.client.targets(self.registration_id)
                if reg == self.registration_id:
                    self.scene.set_targets(targets)
                    self.gui.set_targets(targets)
            self.gui.set_status(status, job)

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

    def _set_camera(self, pose: CameraPose | None, initial_only: bool) -> None:
        if pose is None or self.viser is None:
            return
        cam = self.viser.initial_camera
        cam.position, cam.look_at, cam.up = pose.position, pose.look_at, pose.up
        if not initial_only:
            for client in self.viser.get_clients().values():
                client.camera.position, client.camera.look_at, client.camera.up_direction = (
                    pose.position,
                    pose.look_at,
                    pose.up,
                )

    def _on_client(self, client: viser.ClientHandle) -> None:
        pose = self.scene.camera_pose() if self.scene is not None else None
        if pose is not None:
            client.camera.position, client.camera.look_at, client.camera.up_direction = (
                pose.position,
                pose.look_at,
                pose.up,
            )
        if self.gui is not None:
            self.gui.notify_quality(client)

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
                    if self.gui is not None and self.status is not None:
                        self.gui.set_status(self.status, job)
                    if not job.active:
                        break
            except ConsoleError as e:
                log.info("console: job stream of %s ended: %s", job_id, e)
            self.refresh_safely()

        self._follower = threading.Thread(target=run, name="pipg-console-job", daemon=True)
        self._follower.start()

    # ------------------------------------------------------------------ actions (ConsoleActions)

    def approve(self, plane: str, T_world_probe: np.ndarray | None = None, override_reason: str | None = None) -> str:
        """Approve ``plane`` of the shown registration; ``override_reason`` overrides its failed quality check.

        Raises:
            BackendError: the service's refusal (409: low-confidence and no override; 422...).
        """
        out = self.client.approve(
            plane, T_world_probe, registration_id=self.registration_id, override_reason=override_reason
        )
        self.refresh_safely()
        what = "adjusted pose" if T_world_probe is not None else "proposed pose"
        if not out.get("created", True):
            return f"{plane}: this pose was already approved"
        sent = "sent to the headset" if out.get("sent") else "the headset gets it when it connects"
        overridden = " (override recorded in the audit log)" if (out.get("approval") or {}).get("override") else ""
        return f"{plane}: {what} approved{overridden}, {sent}"

    def reject(self, plane: str) -> str:
        out = self.client.reject(plane, registration_id=self.registration_id)
        self.refresh_safely()
        if not out.get("changed", True):
            return f"{plane}: already rejected"
        return f"{plane}: rejected" + (" (withdrawn from the headset)" if out.get("withdrawn") else "")

    def rerun_registration(self) -> str:
        capture = (
            self.status.registration_captures.get(self.registration_id)
            if self.status and self.registration_id
            else None
        )
        job = self.client.start_registration(capture)
        self.refresh_safely()
        return f"registration queued (job {job.job_id[:8]})"


@contextlib.contextmanager
def _quiet():
    """Swallow stdout (viser's rich banner and "Server stopped" line)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield
