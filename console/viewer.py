"""One viewer of a session's 3D console: a browser tab, with its own scene, panel, camera and gizmo.

viser gives every websocket connection a client handle whose scene and GUI are that connection's
alone; a :class:`Viewer` draws the session on them, so that one expert's selection, layers and
adjustment never appear in another's tab. The console (:mod:`console.server`) keeps what the session
holds (capture, registration, target states) and hands it to each viewer: all of it when the viewer
connects, then every change.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from console.gui import SessionGui
from console.scene import CameraPose, SessionScene
from console.state import JobStatus, RegistrationQuality, SessionStatus, TargetState
from pipeline.capture import Capture
from pipeline.registration import RegistrationResult

if TYPE_CHECKING:  # imported when the console starts
    import viser


class Viewer:
    """One browser tab's view of the session.

    Args:
        client: viser's handle of the tab's connection.
        max_adjustment_m: The service's limit on an adjusted pose's distance (m), as read now.

    Attributes:
        id: Random id, published in the panel for the page (it addresses this viewer through the service).
        client: The viser client handle.
        scene: The viewer's scene (on ``client.scene``).
        gui: The viewer's panel (on ``client.gui``).
    """

    def __init__(self, client: viser.ClientHandle, max_adjustment_m: Callable[[], float]):
        self.id = secrets.token_urlsafe(12)
        self.client = client
        self.scene = SessionScene(client.scene)
        self.gui = SessionGui(client, self.scene, self.id, max_adjustment_m)

    def show_capture(self, capture: Capture) -> None:
        self.scene.show_capture(capture)
        self.gui.sync_layers()

    def show_registration(self, result: RegistrationResult) -> None:
        self.scene.show_registration(result)
        self.gui.sync_layers()

    def show_targets(
        self, registration_id: str | None, quality: RegistrationQuality | None, targets: Sequence[TargetState]
    ) -> None:
        # The quality first: the panel's warning belongs to the registration whose targets it shows.
        self.gui.set_quality(registration_id, quality)
        self.scene.set_targets(targets)
        self.gui.set_targets(targets)

    def show_status(self, status: SessionStatus, job: JobStatus | None) -> None:
        self.gui.set_status(status, job)

    def look(self, pose: CameraPose | None) -> None:
        """Move this viewer's camera (None: leave it)."""
        if pose is not None:
            cam = self.client.camera
            cam.position, cam.look_at, cam.up_direction = pose.position, pose.look_at, pose.up
