"""The viser GUI panel of a session: status, registration progress, the plane list, approve/reject,
fine adjustment on the skin, re-run registration, layer toggles.

A low-confidence registration (its quality check failed) shows a red banner with the
reasons under the header, a red notification to every viewer, and an *Override reason*
field: Approve then sends an override with that reason (the service refuses one without),
so that nobody approves such a target without having read the warning and said why.

:class:`SessionGui` owns the panel and the adjustment gizmo; it draws with
:class:`~console.scene.SessionScene` and acts through :class:`ConsoleActions`
(implemented by :mod:`console.server` with the backend client). It never talks
HTTP itself. Viser runs GUI callbacks in a thread pool; the panel's own state is
guarded by one lock.
"""

from __future__ import annotations

import html
import logging
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol, TypeAlias

import numpy as np

from console import palette
from console.adjust import SkinAdjuster, displacement
from console.scene import LAYERS, SessionScene
from console.state import (
    LOW_CONFIDENCE_TITLE,
    ConsoleError,
    JobStatus,
    RegistrationQuality,
    SessionStatus,
    TargetState,
)
from pipeline.geometry import (
    invert_transform,
    make_transform,
    matrix_to_wxyz,
    wxyz_to_matrix,
)
from pipeline.spec import PLANE_TITLES

if TYPE_CHECKING:  # viser is imported by the console's server only, when it starts
    import viser

# The ``type: ignore[misc]`` on assignments to a GUI input's ``value``: viser defines that property's setter
# apart from its getter (another method in between), which mypy reads as a read-only property.

#: What viser passes to a button's ``on_click`` callback.
ButtonEvent: TypeAlias = "viser.GuiEvent[viser.GuiButtonHandle]"

log = logging.getLogger(__name__)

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


class ConsoleActions(Protocol):
    """What the panel asks its owner to do; each returns a short message for the expert.

    Raising :class:`~console.state.ConsoleError` reports a refusal (shown as a red notification).

    Attributes:
        max_adjustment_m: The service's limit (m) on an adjusted pose's distance from its proposal
            (``GET /api/spec``): the panel offers no approval beyond it.
    """

    max_adjustment_m: float

    def approve(
        self, plane: str, T_world_probe: np.ndarray | None = None, override_reason: str | None = None
    ) -> str: ...

    def reject(self, plane: str) -> str: ...

    def rerun_registration(self) -> str: ...


def plane_title(plane: str) -> str:
    return PLANE_TITLES.get(plane, plane)


class SessionGui:
    """The control panel of one session's viser server.

    Args:
        server: The ``viser.ViserServer``.
        scene: The session's scene.
        actions: What the buttons do.
    """

    def __init__(self, server: viser.ViserServer, scene: SessionScene, actions: ConsoleActions):
        from viser import Icon  # imported already: ``server`` is viser's

        self.server, self.scene, self.actions = server, scene, actions
        self._lock = threading.RLock()
        self._targets: dict[str, TargetState] = {}
        self._adjuster: SkinAdjuster | None = None
        self._adjusted: np.ndarray | None = None
        self._gizmo: viser.TransformControlsHandle | None = None
        self._quality = RegistrationQuality()
        self._quality_rid: str | None = None
        gui = server.gui
        gui.configure_theme(control_width="small", show_share_button=False, brand_color=(36, 99, 160))
        gui.main_panel.dock_right()  # beside the scene, not over it
        self.header = gui.add_html(self._header_html("", False))
        self.quality_banner = gui.add_html("", visible=False)
        self.status = gui.add_markdown("Waiting for the service…")
        self.progress = gui.add_progress_bar(0.0, visible=False, animated=True, color="blue")

        with gui.add_folder("Target"):
            self.plane = gui.add_dropdown("Plane", ("—",), initial_value="—", disabled=True)
            self.details = gui.add_markdown("")
            self.override_reason = gui.add_text(
                "Override reason",
                "",
                visible=False,
                hint="this registration is low-confidence: say why you approve anyway (recorded in the audit log)",
            )
            self.approve_btn = gui.add_button(
                "Approve", color="green", icon=Icon.CHECK, disabled=True, hint="send this pose to the headset"
            )
            self.reject_btn = gui.add_button(
                "Reject", color="red", icon=Icon.X, disabled=True, hint="do not show this target to the operator"
            )
            self.focus_btn = gui.add_button("Look at target", icon=Icon.FOCUS_2, disabled=True)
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
            self.approve_adjusted_btn = gui.add_button(
                "Approve adjusted pose", color="green", icon=Icon.CHECK, disabled=True
            )
            self.reset_adjust_btn = gui.add_button("Reset to proposal", icon=Icon.ARROW_BACK_UP, disabled=True)
        with gui.add_folder("Registration", expand_by_default=False):
            self.registration_info = gui.add_markdown("—")
            self.rerun_btn = gui.add_button("Re-run registration", icon=Icon.REFRESH, disabled=True)
        with gui.add_folder("Layers", expand_by_default=False):
            self.layer_boxes = {}
            for layer in LAYERS:
                box = gui.add_checkbox(LAYER_LABELS.get(layer, layer), scene.layer_visible(layer))

                def toggle(_e: object, layer: str = layer, box: viser.GuiCheckboxHandle = box) -> None:
                    scene.set_layer_visible(layer, box.value)

                box.on_update(toggle)
                self.layer_boxes[layer] = box
            self.colors = gui.add_dropdown("Point colours", ("body part", "sensor RGB"), initial_value="body part")
            self.colors.on_update(
                lambda _e: scene.set_point_colors("part" if self.colors.value == "body part" else "rgb")
            )

        self.plane.on_update(lambda _e: self._on_select(self.plane.value))
        self.approve_btn.on_click(lambda e: self._act(e, lambda p: self.actions.approve(p, None, self._override())))
        self.reject_btn.on_click(lambda e: self._act(e, self.actions.reject))
        self.focus_btn.on_click(self._on_focus)
        self.adjust.on_update(lambda _e: self._on_adjust_toggle())
        self.approve_adjusted_btn.on_click(self._on_approve_adjusted)
        self.reset_adjust_btn.on_click(lambda _e: self._reset_adjustment())
        self.rerun_btn.on_click(lambda e: self._act(e, lambda _p: self.actions.rerun_registration(), need_plane=False))
        scene.on_target_click(self.select)

    # ------------------------------------------------------------------ updates from the owner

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

    def set_status(self, status: SessionStatus, job: JobStatus | None = None) -> None:
        """Show the session's state: headset link, videos, the latest registration job."""
        with self._lock:
            self.header.content = self._header_html(status.session_id, status.simulation)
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
            self.rerun_btn.disabled = not status.capture_ids or bool(job is not None and job.active)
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
            "Approving a target needs an <b>Override reason</b> (Target).</div>"
            "</div>"
        )

    @property
    def quality(self) -> RegistrationQuality:
        """The quality check of the registration whose targets the panel shows."""
        return self._quality

    def set_quality(self, registration_id: str | None, quality: RegistrationQuality | None) -> None:
        """Show the quality check of the registration whose targets the panel shows.

        A low-confidence registration gets the red banner, the override field and the
        "(override)" buttons; every viewer connected now gets a red notification once per
        registration (later viewers get it on connecting, :meth:`notify_quality`).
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
            self.override_reason.visible = low
            if new:
                # A reason answers one registration's warning, not the next one's.
                self.override_reason.value = ""  # type: ignore[misc]
            self.approve_btn.label = "Approve (override)" if low else "Approve"
            self.approve_adjusted_btn.label = "Approve adjusted pose (override)" if low else "Approve adjusted pose"
            for button in (self.approve_btn, self.approve_adjusted_btn):
                button.color = "orange" if low else "green"  # not the colour of an ordinary approval
        if new and low:
            for client in self.server.get_clients().values():
                self.notify_quality(client)

    def notify_quality(self, client: viser.ClientHandle) -> None:
        """Tell one viewer that the shown registration is low-confidence (nothing if it is not)."""
        q = self._quality
        if q.low_confidence:
            client.add_notification(
                LOW_CONFIDENCE_TITLE, "; ".join(q.reasons), color="red", with_close_button=True, auto_close_seconds=None
            )

    def _override(self) -> str | None:
        """The override reason an approval must send now: None for a registration whose check passed.

        Raises:
            ConsoleError: the registration is low-confidence and no reason was typed.
        """
        if not self._quality.low_confidence:
            return None
        reason = str(self.override_reason.value or "").strip()
        if not reason:
            raise ConsoleError(
                "this registration is low-confidence (" + "; ".join(self._quality.reasons) + "): check the "
                "targets, then type why you approve anyway in 'Override reason' (it is recorded in the "
                "audit log), or re-run the registration"
            )
        return reason

    def set_targets(self, targets: Sequence[TargetState]) -> None:
        """Show the plane list and enable the buttons for the selected plane."""
        with self._lock:
            self._targets = {t.plane: t for t in targets}
            planes = [t.plane for t in targets]
            self.table.content = self._table_html(targets) if targets else "<em>No registration yet.</em>"
            if planes:
                if tuple(self.plane.options) != tuple(planes):
                    current = self.plane.value if self.plane.value in planes else planes[0]
                    self.plane.options = planes
                    self.plane.value = current  # type: ignore[misc]
                self.plane.disabled = False
            else:
                self.plane.options = ("—",)
                self.plane.disabled = True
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
        """Select ``plane`` (from the dropdown or a click on its probe)."""
        with self._lock:
            if plane in self._targets and self.plane.value != plane:
                self.plane.value = plane  # type: ignore[misc]  # fires _on_select
            else:
                self._on_select(plane)

    def _on_select(self, plane: str) -> None:
        with self._lock:
            if plane not in self._targets:
                return
            if self.scene.selected != plane:
                self.scene.select(plane)
                if self.adjust.value:
                    self._start_adjustment()
            self.table.content = self._table_html(list(self._targets.values()))
            self._refresh_selected()

    def _refresh_selected(self) -> None:
        plane = self.plane.value
        t = self._targets.get(plane)
        has = t is not None
        if has and self.scene.selected != plane:
            self.scene.select(plane)
        for b in (self.approve_btn, self.reject_btn, self.focus_btn):
            b.disabled = not has
        self.adjust.disabled = not has or self.scene.result is None
        if t is None:
            self.details.content = ""
            return
        skin = "" if t.on_surface else "  \n⚠ *projection missed the skin: nearest surface point used*"
        self.details.content = (
            f"**{plane_title(plane)}** — *{t.state}*{' (adjusted)' if t.adjusted else ''}  \n"
            f"{html.escape(t.rule)}{skin}"
        )
        self.approve_btn.disabled = t.state == "approved" and not t.adjusted

    def _on_focus(self, event: ButtonEvent) -> None:
        plane = self.plane.value
        if plane not in self.scene.targets or event.client is None:
            return
        pose = self.scene.target_camera_pose(plane)
        cam = event.client.camera
        cam.position, cam.look_at, cam.up_direction = pose.position, pose.look_at, pose.up

    # ------------------------------------------------------------------ actions

    def _act(self, event: ButtonEvent, fn: Callable[[str], str], need_plane: bool = True) -> None:
        plane = self.plane.value
        if need_plane and plane not in self._targets:
            return
        try:
            message = fn(plane)
        except ConsoleError as e:
            _notify(event, "Refused", str(e), "red")
            return
        except Exception as e:  # a bug or a broken link: say so rather than fail silently
            log.exception("console action failed")
            _notify(event, "Error", f"{type(e).__name__}: {e}", "red")
            return
        if message:
            _notify(event, "Done", message, "green")

    # ------------------------------------------------------------------ fine adjustment

    def _on_adjust_toggle(self) -> None:
        with self._lock:
            if self.adjust.value:
                self._start_adjustment()
            else:
                self._stop_adjustment()

    def _start_adjustment(self) -> None:
        plane = self.plane.value
        t = self._targets.get(plane)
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
        self.approve_adjusted_btn.disabled = True
        self.reset_adjust_btn.disabled = True
        self.adjust_info.content = "Select a target, then tick *Adjust on the skin*."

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
        d = displacement(self._adjuster.proposal, probe, self.actions.max_adjustment_m)
        self._adjusted = probe
        self.scene.show_adjustment(probe, d.within_limit, d.limit_m)
        moved = d.distance > 1e-4 or d.angle > 1e-3
        self.approve_adjusted_btn.disabled = not (moved and d.within_limit)
        limit = "" if d.within_limit else f" — **beyond the {100 * d.limit_m:g} cm limit**"
        self.adjust_info.content = (
            f"Moved **{100 * d.distance:.1f} cm**, turned **{np.degrees(d.angle):.0f}°** from the proposal{limit}."
            if moved
            else "Drag the gizmo: arrows and square slide on the skin, the ring turns about the normal."
        )

    def _reset_adjustment(self) -> None:
        with self._lock:
            if self._adjuster is None or self._gizmo is None:
                return
            T = self._adjuster.T_world_skin
            self._gizmo.position, self._gizmo.wxyz = T[:3, 3], matrix_to_wxyz(T[:3, :3])
            self._show_adjustment(self._adjuster.proposal)

    def _on_approve_adjusted(self, event: ButtonEvent) -> None:
        with self._lock:
            pose = None if self._adjusted is None else self._adjusted.copy()
        if pose is None:
            return
        self._act(event, lambda p: self.actions.approve(p, pose, self._override()))


def _notify(event: ButtonEvent, title: str, body: str, color: str) -> None:
    client = getattr(event, "client", None)
    if client is not None:
        client.add_notification(title, body, auto_close_seconds=6.0 if color == "green" else 12.0, color=color)
