"""One viewer's panel in the session's 3D console: status, the selected target, fine adjustment on the
skin, layers.

Every browser tab that shows the scene is a viewer with a panel of its own (viser's per-client GUI):
its selection, layers, camera and adjustment gizmo are its own, so that one expert's clicks never
change what another sees.

The panel decides nothing. The page beside the scene holds the one set of actions (Approve, Reject,
Re-run), with their confirmations; the panel and the page are linked per viewer:

- the panel publishes this viewer's id, selection and adjusted pose in a small tag at its top
  (:data:`VIEWER_TAG`, ``data-pipg-*`` attributes), which the page (same origin as the embedded
  scene) reads: selecting here selects on the page, and the page offers *Approve adjusted pose*;
- the page's selection reaches this viewer through the service (``POST .../scene/viewers/{id}/select``,
  relayed to the console as a scene request), and :meth:`SessionGui.select` frames it.

A low-confidence registration (its quality check failed) shows a red banner with the reasons and a
red notification; the page asks for the override's reason when the expert approves.

:class:`SessionGui` owns the panel and the adjustment gizmo and draws with its viewer's
:class:`~console.scene.SessionScene`. It never talks HTTP. Viser runs GUI callbacks in a thread pool;
the panel's own state is guarded by one lock.
"""

from __future__ import annotations

import html
import json
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, TypeAlias

import numpy as np

from console import palette
from console.adjust import SkinAdjuster, displacement
from console.scene import LAYERS, ScreenCamera, SessionScene
from console.state import (
    LOW_CONFIDENCE_TITLE,
    ConsoleError,
    JobStatus,
    RegistrationQuality,
    SessionStatus,
    TargetState,
)
from pipeline.geometry import invert_transform, make_transform, matrix_to_wxyz, wxyz_to_matrix
from pipeline.guidance import RULES, marker_description
from pipeline.spec import PLANE_TITLES

if TYPE_CHECKING:  # viser is imported by the console's server only, when it starts
    import viser

# The ``type: ignore[misc]`` on assignments to a GUI input's ``value``: viser defines that property's setter
# apart from its getter (another method in between), which mypy reads as a read-only property.

#: What viser passes to a button's ``on_click`` callback.
ButtonEvent: TypeAlias = "viser.GuiEvent[viser.GuiButtonHandle]"

#: The panel's width (px): narrow, so that the scene keeps most of a laptop screen (the page holds the details).
PANEL_WIDTH = 240
#: The attribute that marks the panel's link tag; the page finds it with ``[data-pipg-viewer]``.
VIEWER_TAG = "data-pipg-viewer"

LAYER_LABELS = {
    "pointcloud": "Body points",
    "background": "Bed & room points",
    "cameras": "Capture cameras",
    "priors": "Per-view priors",
    "body": "Fitted body",
    "skeleton": "Thoracic skeleton",
    "skin_lines": "Reference lines & ICS points",
    "landmarks": "Landmarks",
    "targets": "Probe targets",
}


def plane_title(plane: str) -> str:
    return PLANE_TITLES.get(plane, plane)


class SessionGui:
    """The panel of one viewer of a session's 3D console.

    Args:
        client: The viewer's viser client handle (its GUI and camera are this panel's).
        scene: The viewer's scene (drawn on ``client.scene``).
        viewer_id: This viewer's id, published for the page (random: the page uses it to address this
            viewer through the service).
        max_adjustment_m: The service's limit (m) on an adjusted pose's distance from its proposal, as
            read now (the console reads it from ``GET /api/spec``).
    """

    def __init__(
        self,
        client: viser.ClientHandle,
        scene: SessionScene,
        viewer_id: str,
        max_adjustment_m: Callable[[], float],
    ):
        from viser import Icon  # imported already: ``client`` is viser's

        self.client, self.scene, self.viewer_id = client, scene, viewer_id
        self._max_adjustment_m = max_adjustment_m
        self._lock = threading.RLock()
        self._targets: dict[str, TargetState] = {}
        self._adjuster: SkinAdjuster | None = None
        self._adjusted: np.ndarray | None = None
        self._gizmo: viser.TransformControlsHandle | None = None
        self._quality = RegistrationQuality()
        self._quality_rid: str | None = None
        gui = client.gui
        gui.configure_theme(control_width="small", show_share_button=False, brand_color=(36, 99, 160))
        gui.main_panel.dock_right()  # beside the scene, not over it
        gui.main_panel.set_width(PANEL_WIDTH)
        self.header = gui.add_html(self._header_html("", False))
        self.link = gui.add_html(self._link_html())
        self.quality_banner = gui.add_html("", visible=False)
        self.status = gui.add_markdown("Waiting for the service…")
        self.progress = gui.add_progress_bar(0.0, visible=False, animated=True, color="blue")

        with gui.add_folder("Target"):
            self.plane = gui.add_dropdown("Plane", ("—",), initial_value="—", disabled=True)
            self.details = gui.add_markdown("")
            self.focus_btn = gui.add_button(
                "Look at target", icon=Icon.FOCUS_2, disabled=True, hint="view its imaging sector from the side"
            )
        with gui.add_folder("All planes", expand_by_default=False):
            self.table = gui.add_html("<em>No registration yet.</em>")
        with gui.add_folder("Fine adjustment", expand_by_default=False):
            self.adjust = gui.add_checkbox(
                "Adjust on the skin",
                False,
                disabled=True,
                hint="drag the gizmo to slide on the skin; its ring turns about the normal",
            )
            self.adjust_info = gui.add_markdown("Select a target, then tick *Adjust on the skin*.")
            self.reset_adjust_btn = gui.add_button("Reset to proposal", icon=Icon.ARROW_BACK_UP, disabled=True)
        with gui.add_folder("Registration", expand_by_default=False):
            self.registration_info = gui.add_markdown("—")
        with gui.add_folder("Layers", expand_by_default=False):
            self.layer_boxes: dict[str, viser.GuiCheckboxHandle] = {}
            for layer in LAYERS:
                box = gui.add_checkbox(LAYER_LABELS.get(layer, layer), scene.layer_visible(layer))

                def toggle(_e: object, layer: str = layer, box: viser.GuiCheckboxHandle = box) -> None:
                    if box.value != scene.layer_visible(layer):  # the viewer's choice, not sync_layers' echo
                        scene.set_layer_visible(layer, box.value)

                box.on_update(toggle)
                self.layer_boxes[layer] = box
            self.colors = gui.add_dropdown("Point colours", ("body part", "sensor RGB"), initial_value="body part")
            self.colors.on_update(
                lambda _e: scene.set_point_colors("part" if self.colors.value == "body part" else "rgb")
            )

        self.plane.on_update(lambda _e: self._on_select(self.plane.value))
        self.focus_btn.on_click(lambda _e: self.frame_selected())
        self.adjust.on_update(lambda _e: self._on_adjust_toggle())
        self.reset_adjust_btn.on_click(lambda _e: self._reset_adjustment())
        scene.on_target_click(self.select)
        self._relayout_timer: threading.Timer | None = None
        client.camera.on_update(lambda _camera: self._camera_moved())

    def _camera_moved(self) -> None:
        """Lay the labels out again for this viewer's new view, once the camera has rested for 0.25 s (viser
        reports every frame of a drag)."""
        with self._lock:
            if self._relayout_timer is not None:
                self._relayout_timer.cancel()
            self._relayout_timer = threading.Timer(0.25, self._relayout_labels)
            self._relayout_timer.daemon = True
            self._relayout_timer.start()

    def _relayout_labels(self) -> None:
        camera = self.client.camera
        if camera.image_width > 0 and camera.image_height > 0:
            self.scene.set_camera(ScreenCamera.of(camera))

    # ------------------------------------------------------------------ the page's link

    def _link_html(self) -> str:
        """The tag the page reads: this viewer's id, its selection and its adjusted pose (JSON)."""
        attrs = {VIEWER_TAG: self.viewer_id, "data-pipg-selected": self.scene.selected or ""}
        draft = self.adjustment_draft()
        if draft is not None:
            attrs["data-pipg-adjusted"] = json.dumps(draft, separators=(",", ":"))
        text = "Select a target here or on the page: both follow. Approve and reject on the page."
        joined = " ".join(f'{k}="{html.escape(v, quote=True)}"' for k, v in attrs.items())
        return f'<div {joined} style="color:#555;font-size:0.8em;margin:2px 0 4px">{text}</div>'

    def _publish(self) -> None:
        content = self._link_html()
        if self.link.content != content:
            self.link.content = content

    def adjustment_draft(self) -> dict | None:
        """This viewer's adjusted pose, as the page gets it: None unless the gizmo moved the probe.

        Keys: ``plane``, ``T_world_probe`` (4×4 nested lists, P to W, metres), ``distance_m`` and
        ``angle_deg`` from the proposal, ``within_limit`` and ``limit_m`` (the service's limit).
        """
        with self._lock:
            if self._adjuster is None or self._adjusted is None or self.scene.selected is None:
                return None
            d = displacement(self._adjuster.proposal, self._adjusted, self._max_adjustment_m())
            if d.distance <= 1e-4 and d.angle <= 1e-3:
                return None
            return {
                "plane": self.scene.selected,
                "T_world_probe": np.round(self._adjusted, 9).tolist(),
                "distance_m": round(float(d.distance), 5),
                "angle_deg": round(float(np.degrees(d.angle)), 2),
                "within_limit": bool(d.within_limit),
                "limit_m": float(d.limit_m),
            }

    # ------------------------------------------------------------------ updates from the console

    @staticmethod
    def _header_html(session_id: str, simulation: bool) -> str:
        sim = (
            '<div style="background:#b3261e;color:#fff;font-weight:700;padding:4px 8px;border-radius:4px;'
            'margin-bottom:6px;text-align:center">SIMULATION — synthetic patient</div>'
            if simulation
            else ""
        )
        sid = (
            f'<div style="color:#666;font-size:0.85em">session {html.escape(session_id[:12])}</div>'
            if session_id
            else ""
        )
        return f'{sim}<div style="font-weight:700;font-size:1.1em">PIPG remote expert</div>{sid}'

    def sync_layers(self) -> None:
        """Tick the layer boxes as the scene shows the layers (its defaults change with a registration)."""
        with self._lock:
            for layer, box in self.layer_boxes.items():
                if box.value != self.scene.layer_visible(layer):
                    box.value = self.scene.layer_visible(layer)  # type: ignore[misc]

    def set_status(self, status: SessionStatus, job: JobStatus | None = None) -> None:
        """Show the session's state: headset link, videos, the latest registration job."""
        with self._lock:
            header = self._header_html(status.session_id, status.simulation)
            if self.header.content != header:
                self.header.content = header
            head = (
                "connected"
                if status.headset_connected
                else "connection lost — approvals are queued"
                if status.headset_lost
                else "not connected"
            )
            fps = ", ".join(f"{k} {v:.0f} fps" for k, v in sorted(status.video_fps.items()))
            lines = [f"**Headset:** {head}" + (f" ({fps})" if fps and status.headset_connected else "")]
            job = job or status.latest_job
            if job is None:
                lines.append(
                    "**Registration:** waiting for a capture"
                    if not status.capture_ids
                    else "**Registration:** not started"
                )
            elif job.active:
                stage = (job.stage or job.state).replace("_", " ")
                lines.append(f"**Registration:** {job.state} — {stage} ({100 * job.fraction:.0f} %)")
            elif job.state == "done":
                lines.append("**Registration:** done")
            else:
                lines.append(f"**Registration:** {job.state}" + (f" — {job.error}" if job.error else ""))
            self.status.content = "  \n".join(lines)
            self.progress.visible = bool(job is not None and job.active)
            if job is not None:
                self.progress.value = float(np.clip(100.0 * job.fraction, 0.0, 100.0))  # type: ignore[misc]
            rid = status.latest_registration
            summary = status.registration_summaries.get(rid, {}) if rid else {}
            if rid and summary:
                total = summary.get("total_s")
                q = status.registration_qualities.get(rid, RegistrationQuality())
                verdict = "**LOW CONFIDENCE**" if q.low_confidence else "passed" if q.assessed else "not assessed"
                self.registration_info.content = "  \n".join(
                    x
                    for x in (
                        f"**Quality check:** {verdict}",
                        f"**Posture:** {str(summary.get('posture', '?')).replace('_', ' ')}",
                        f"**Body model:** {summary.get('body_model', '?')}",
                        f"**Time:** {total:.1f} s" if isinstance(total, (int, float)) else "",
                        f"**Planes:** {len(summary.get('planes', []))}" if summary.get("planes") else "",
                    )
                    if x
                )

    @staticmethod
    def _quality_html(quality: RegistrationQuality) -> str:
        items = "".join(f"<li>{html.escape(r)}</li>" for r in quality.reasons)
        return (
            '<div style="background:#b3261e;color:#fff;padding:6px 8px;border-radius:4px;margin-bottom:6px">'
            f'<div style="font-weight:700">{html.escape(LOW_CONFIDENCE_TITLE)}</div>'
            f'<ul style="margin:4px 0 0 0;padding-left:18px;font-size:0.85em">{items}</ul>'
            '<div style="font-size:0.8em;margin-top:4px">'
            "Approving a target asks for the reason of the override (on the page).</div>"
            "</div>"
        )

    @property
    def quality(self) -> RegistrationQuality:
        """The quality check of the registration whose targets the panel shows."""
        return self._quality

    def set_quality(self, registration_id: str | None, quality: RegistrationQuality | None) -> None:
        """Show the quality check of the registration whose targets the panel shows.

        A low-confidence registration gets the red banner and, once per registration, a red
        notification to this viewer.
        """
        quality = quality or RegistrationQuality()
        with self._lock:
            new = registration_id != self._quality_rid
            if not new and quality == self._quality:
                return  # polled again: nothing to redraw
            self._quality, self._quality_rid = quality, registration_id
            low = quality.low_confidence
            self.quality_banner.content = self._quality_html(quality) if low else ""
            self.quality_banner.visible = low
        if new and low:
            self.notify_quality()

    def notify_quality(self) -> None:
        """Tell this viewer that the shown registration is low-confidence (nothing if it is not)."""
        q = self._quality
        if q.low_confidence:
            self.client.add_notification(
                LOW_CONFIDENCE_TITLE, "; ".join(q.reasons), color="red", with_close_button=True, auto_close_seconds=None
            )

    def set_targets(self, targets: Sequence[TargetState]) -> None:
        """Show the plane list and the selected plane's details."""
        with self._lock:
            self._targets = {t.plane: t for t in targets}
            planes = [t.plane for t in targets]
            self.table.content = self._table_html(targets) if targets else "<em>No registration yet.</em>"
            if planes:
                if tuple(self.plane.options) != tuple(planes):
                    selected = self.scene.selected if self.scene.selected in planes else None
                    self.plane.options = ["—", *planes]
                    self.plane.value = selected or "—"  # type: ignore[misc]
                self.plane.disabled = False
            else:
                self.plane.options = ("—",)
                self.plane.disabled = True
            if self.scene.selected is not None and self.scene.selected not in self._targets:
                self._stop_adjustment()
                self.scene.select(None)
            self._refresh_selected()

    def _table_html(self, targets: Sequence[TargetState]) -> str:
        rows = []
        for t in targets:
            color = palette.hex_color(palette.state_color(t.state))
            sel = self.scene.selected == t.plane
            extra = " · adjusted" if t.adjusted else ""
            ack = " · ✓ headset" if t.state == "approved" and t.acknowledged else ""
            rows.append(
                f'<tr style="{"background:#eef4fb;" if sel else ""}"><td style="padding:1px 6px">'
                f'<span style="color:{color};font-size:1.1em">●</span> <b>{html.escape(t.plane)}</b></td>'
                f'<td style="padding:1px 6px;color:#444">{t.state}{extra}{ack}</td></tr>'
            )
        return f'<table style="width:100%;font-size:0.85em;border-collapse:collapse">{"".join(rows)}</table>'

    # ------------------------------------------------------------------ selection

    def select(self, plane: str) -> None:
        """Select ``plane`` and frame it (from the dropdown, a click on its probe, or the page)."""
        with self._lock:
            if plane not in self._targets:
                raise ConsoleError(f"no target {plane!r} in this registration; targets: {', '.join(self._targets)}")
            if self.plane.value != plane:
                self.plane.value = plane  # type: ignore[misc]  # fires _on_select
            else:
                self._on_select(plane)

    def clear_selection(self) -> None:
        """Select no target (the adjustment, if any, ends)."""
        with self._lock:
            if self.plane.value != "—":
                self.plane.value = "—"  # type: ignore[misc]  # fires _on_select
            else:
                self._on_select("—")

    def _on_select(self, plane: str) -> None:
        with self._lock:
            if plane not in self._targets:  # "—": no target selected
                if self.scene.selected is not None:
                    self._stop_adjustment()
                    self.scene.select(None)
                    self.table.content = self._table_html(list(self._targets.values()))
                self._refresh_selected()
                return
            if self.scene.selected != plane:
                self.scene.select(plane)
                if self.adjust.value:
                    self._start_adjustment()
                self.table.content = self._table_html(list(self._targets.values()))
            self._refresh_selected()
            self.frame_selected()

    def frame_selected(self) -> None:
        """Move this viewer's camera to the selected target's side view (its sector seen face-on)."""
        plane = self.scene.selected
        if plane is None or plane not in self.scene.targets:
            return
        pose = self.scene.target_camera_pose(plane)
        cam = self.client.camera
        cam.position, cam.look_at, cam.up_direction = pose.position, pose.look_at, pose.up

    def _refresh_selected(self) -> None:
        plane = self.scene.selected
        t = self._targets.get(plane) if plane is not None else None
        self.focus_btn.disabled = t is None
        self.adjust.disabled = t is None or self.scene.result is None
        if t is None:
            self.details.content = "Select a target here, on its probe, or on the page."
        else:
            # Short: the page's card beside the scene gives the rule and the expected view.
            skin = "" if t.on_surface else "  \n⚠ *projection missed the skin: nearest surface point used*"
            marker = f"  \n**Marker:** {marker_description(t.plane)}" if t.plane in RULES else ""
            self.details.content = (
                f"**{plane_title(t.plane)}** — *{t.state}*{' (adjusted)' if t.adjusted else ''}{marker}{skin}"
            )
        self._publish()

    # ------------------------------------------------------------------ fine adjustment

    def _on_adjust_toggle(self) -> None:
        with self._lock:
            if self.adjust.value:
                self._start_adjustment()
            else:
                self._stop_adjustment()

    def _start_adjustment(self) -> None:
        plane = self.scene.selected
        t = self._targets.get(plane) if plane is not None else None
        result = self.scene.result
        if t is None or result is None:
            return
        self._stop_adjustment()
        self._adjuster = SkinAdjuster(result.body, t.proposal)
        # Start from the approved pose when there is one (it may be an earlier adjustment).
        start = self._adjuster.T_world_skin
        if t.approved_pose is not None:
            start = self._adjuster.snap(t.approved_pose @ invert_transform(self._adjuster.T_skin_probe))[1]
        self._gizmo = self.scene.add_gizmo(start)
        self._gizmo.on_update(self._on_gizmo)
        self._adjusted = None
        self._show_adjustment(self._adjuster.snap(start)[0])
        self.reset_adjust_btn.disabled = False

    def _stop_adjustment(self) -> None:
        self.scene.remove_adjustment()
        self._adjuster = self._gizmo = self._adjusted = None
        self.reset_adjust_btn.disabled = True
        self.adjust_info.content = "Select a target, then tick *Adjust on the skin*."
        self._publish()

    def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        with self._lock:
            g = self._gizmo
            if self._adjuster is None or g is None:
                return
            T = make_transform(wxyz_to_matrix(np.asarray(g.wxyz, float)), np.asarray(g.position, float))
            self.move_gizmo(T, release=getattr(event, "phase", "end") == "end")

    @property
    def adjuster(self) -> SkinAdjuster | None:
        """The adjustment in progress (its proposal and skin frame), if any."""
        return self._adjuster

    @property
    def adjusted_pose(self) -> np.ndarray | None:
        """(4,4) the adjusted ``T_world_probe`` the gizmo gives now (None when not adjusting)."""
        with self._lock:
            return None if self._adjusted is None else self._adjusted.copy()

    def move_gizmo(self, T_world_gizmo: np.ndarray, release: bool = True) -> np.ndarray:
        """Put the adjustment gizmo at a pose, as a drag does, and return the snapped probe pose.

        Args:
            T_world_gizmo: (4,4) gizmo pose in W.
            release: As at the end of a drag: the gizmo itself moves back onto the skin.

        Raises:
            ConsoleError: when no adjustment is in progress.
        """
        with self._lock:
            if self._adjuster is None or self._gizmo is None:
                raise ConsoleError("no adjustment in progress: select a target and tick 'Adjust on the skin'")
            probe, skin = self._adjuster.snap(T_world_gizmo)
            self._show_adjustment(probe)
            if release:
                # Back onto the skin, so the next drag starts from where the probe really is.
                self._gizmo.position, self._gizmo.wxyz = skin[:3, 3], matrix_to_wxyz(skin[:3, :3])
            return probe

    def _show_adjustment(self, probe: np.ndarray) -> None:
        if self._adjuster is None:
            raise ConsoleError("no adjustment in progress: select a target and tick 'Adjust on the skin'")
        d = displacement(self._adjuster.proposal, probe, self._max_adjustment_m())
        self._adjusted = probe
        self.scene.show_adjustment(probe, d.within_limit, d.limit_m)
        moved = d.distance > 1e-4 or d.angle > 1e-3
        limit = "" if d.within_limit else f" — **beyond the {100 * d.limit_m:g} cm limit**: the page cannot approve it"
        self.adjust_info.content = (
            f"Moved **{100 * d.distance:.1f} cm**, turned **{np.degrees(d.angle):.0f}°** from the proposal{limit}. "
            "Approve it on the page (*Selected target*)."
            if moved
            else "Drag the gizmo: arrows and square slide on the skin, the ring turns about the normal."
        )
        self._publish()

    def _reset_adjustment(self) -> None:
        with self._lock:
            if self._adjuster is None or self._gizmo is None:
                return
            T = self._adjuster.T_world_skin
            self._gizmo.position, self._gizmo.wxyz = T[:3, 3], matrix_to_wxyz(T[:3, :3])
            self._show_adjustment(self._adjuster.proposal)
