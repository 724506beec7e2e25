"""What the console knows about a session, as plain frozen values (parsed from the backend's JSON).

The scene and the GUI draw these; :mod:`console.client` builds them from the
service's answers. Keeping them here (not in the client) keeps the scene free of
HTTP and the client free of viser.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.errors import PipgError
from pipeline.geometry import NotRigidError, check_rigid
from pipeline.spec import ACTIVE_JOB_STATES, TARGET_STATES

#: The warning the panel and the page show above a low-confidence registration (the same words).
LOW_CONFIDENCE_TITLE = "Low-confidence registration — check before approving"


class ConsoleError(PipgError):
    """The console cannot do what was asked (the message says why, e.g. the backend's refusal)."""


def _matrix(value: Any, what: str) -> np.ndarray:
    try:
        T = check_rigid(value, what)
    except NotRigidError as e:
        raise ConsoleError(str(e)) from None
    T.setflags(write=False)
    return T


@dataclass(frozen=True, eq=False)
class TargetState:
    """One plane's target as the expert sees it.

    Attributes:
        plane: Scan-plane name.
        state: ``proposed``, ``approved`` or ``rejected``.
        proposal: (4,4) the registration's proposed ``T_world_probe`` (P to W).
        approved_pose: (4,4) the active approval's pose (the proposal, or the expert's
            adjustment), None while not approved.
        adjusted: Whether the active approval carries an adjusted pose.
        acknowledged: Whether the headset has acknowledged the active approval.
        landmark: The landmark the rule starts from.
        rule: The rule in words.
        on_surface: False when the projection missed the skin.
        approval_id: Id of the active approval, if any.
    """

    plane: str
    state: str
    proposal: np.ndarray
    approved_pose: np.ndarray | None = None
    adjusted: bool = False
    acknowledged: bool = False
    landmark: str = ""
    rule: str = ""
    on_surface: bool = True
    approval_id: str | None = None

    @property
    def pose(self) -> np.ndarray:
        """(4,4) the pose to draw: the approved one when approved, else the proposal."""
        return self.approved_pose if self.approved_pose is not None else self.proposal

    @property
    def position(self) -> np.ndarray:
        """(3,) probe origin of :attr:`pose` in W."""
        return self.pose[:3, 3].copy()

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> TargetState:
        """One entry of ``GET /api/sessions/{id}/targets`` (docs/protocol.md).

        Accepts the approval either nested (``"approval": {"id", "T_world_probe",
        "adjusted", "acked_at"}``) or flat (``approval_id``, ``approved_T_world_probe``).

        Raises:
            ConsoleError: a malformed entry.
        """
        if not isinstance(d, Mapping) or "plane" not in d or "T_world_probe" not in d:
            raise ConsoleError(f"a target entry needs 'plane' and 'T_world_probe', got {d!r:.200}")
        plane = str(d["plane"])
        state = str(d.get("state", "proposed"))
        if state not in TARGET_STATES:
            raise ConsoleError(f"target {plane!r}: unknown state {state!r}")
        raw_details = d.get("details")
        details: Mapping[str, Any] = raw_details if isinstance(raw_details, Mapping) else {}
        approval = d.get("approval") if isinstance(d.get("approval"), Mapping) else None
        approved_pose = None
        approval_id = d.get("approval_id")
        adjusted = bool(d.get("adjusted", False))
        acked = d.get("acked_at") is not None or bool(d.get("acknowledged", False))
        if approval is not None:
            approval_id = approval.get("id", approval.get("approval_id", approval_id))
            if approval.get("T_world_probe") is not None:
                approved_pose = _matrix(approval["T_world_probe"], f"target {plane!r}: approval T_world_probe")
            adjusted = bool(approval.get("adjusted", adjusted))
            acked = approval.get("acked_at") is not None or bool(approval.get("acknowledged", acked))
        elif d.get("approved_T_world_probe") is not None:
            approved_pose = _matrix(d["approved_T_world_probe"], f"target {plane!r}: approved_T_world_probe")
        if state != "approved":
            approved_pose, approval_id, adjusted, acked = None, None, False, False
        return TargetState(
            plane=plane,
            state=state,
            proposal=_matrix(d["T_world_probe"], f"target {plane!r}: T_world_probe"),
            approved_pose=approved_pose,
            adjusted=adjusted,
            acknowledged=acked,
            landmark=str(d.get("landmark", details.get("landmark", ""))),
            rule=str(d.get("rule", details.get("rule", ""))),
            on_surface=bool(d.get("on_surface", details.get("on_surface", True))),
            approval_id=None if approval_id is None else str(approval_id),
        )


@dataclass(frozen=True)
class RegistrationQuality:
    """A registration's own quality check, as the service serves it (``quality`` in docs/protocol.md).

    Attributes:
        ok: The check passed (also true when there was none: see ``assessed``). False: the
            registration is *low-confidence*; its targets are approved only with an override.
        assessed: False for a result written before the quality check existed.
        reasons: Why the check failed, one sentence each.
        terms: The measured terms and thresholds (``free_space_violation``, ``support``...).
    """

    ok: bool = True
    assessed: bool = False
    reasons: tuple[str, ...] = ()
    terms: Mapping[str, Any] = field(default_factory=dict)

    @property
    def low_confidence(self) -> bool:
        return not self.ok

    @staticmethod
    def from_json(d: Any) -> RegistrationQuality:
        """``quality`` of a registration or target list; None (a service without the check): not assessed.

        A value that is not an object, or an ``ok`` that is not true/false, reads as low-confidence:
        a verdict the console cannot read must not pass for a good one.
        """
        if d is None:
            return RegistrationQuality()
        if not isinstance(d, Mapping):
            return RegistrationQuality(ok=False, assessed=True, reasons=(f"unreadable quality verdict {d!r:.80}",))
        ok = d.get("ok")
        reasons = tuple(str(r) for r in d.get("reasons") or ()) if isinstance(d.get("reasons"), (list, tuple)) else ()
        if not isinstance(ok, bool):
            ok, reasons = False, (*reasons, f"the quality verdict has no true/false 'ok' ({ok!r:.40})")
        terms = {k: v for k, v in d.items() if k not in ("ok", "assessed", "reasons")}
        return RegistrationQuality(ok=ok, assessed=bool(d.get("assessed", True)), reasons=reasons, terms=terms)


@dataclass(frozen=True)
class JobStatus:
    """A registration job's progress (``GET /api/jobs/{id}``)."""

    job_id: str
    state: str
    stage: str | None = None
    fraction: float = 0.0
    error: str | None = None
    registration_id: str | None = None

    @property
    def active(self) -> bool:
        return self.state in ACTIVE_JOB_STATES

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> JobStatus:
        raw_result = d.get("result")
        result: Mapping[str, Any] = raw_result if isinstance(raw_result, Mapping) else {}
        return JobStatus(
            job_id=str(d["job_id"]),
            state=str(d["state"]),
            stage=d.get("stage"),
            fraction=float(d.get("fraction") or 0.0),
            error=d.get("error"),
            registration_id=result.get("registration_id"),
        )


@dataclass(frozen=True)
class SessionStatus:
    """The parts of ``GET /api/sessions/{id}`` the console shows.

    Attributes:
        session_id: The session.
        label: Its label.
        headset_connected: Whether the headset's peer connection is up.
        headset_lost: Whether its heartbeat stopped (approvals wait for it to reconnect).
        video_fps: Role (``fpv``, ``ultrasound``) -> frames per second the backend receives.
        capture_ids: Captures, oldest first.
        simulation: Whether the latest capture is simulated.
        jobs: Registration jobs, oldest first.
        registration_ids: Stored registrations, oldest first.
        registration_summaries: Registration id -> its summary (posture, timings...).
        registration_captures: Registration id -> the capture it registered.
        registration_qualities: Registration id -> its quality check.
    """

    session_id: str
    label: str | None = None
    headset_connected: bool = False
    headset_lost: bool = False
    video_fps: Mapping[str, float] = field(default_factory=dict)
    capture_ids: Sequence[str] = ()
    simulation: bool = False
    jobs: Sequence[JobStatus] = ()
    registration_ids: Sequence[str] = ()
    registration_summaries: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    registration_captures: Mapping[str, str] = field(default_factory=dict)
    registration_qualities: Mapping[str, RegistrationQuality] = field(default_factory=dict)

    @property
    def latest_capture(self) -> str | None:
        return self.capture_ids[-1] if self.capture_ids else None

    @property
    def latest_registration(self) -> str | None:
        return self.registration_ids[-1] if self.registration_ids else None

    @property
    def latest_job(self) -> JobStatus | None:
        return self.jobs[-1] if self.jobs else None

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> SessionStatus:
        captures = list(d.get("captures") or [])
        registrations = list(d.get("registrations") or [])
        headset = d.get("headset") or {}
        video = d.get("video") or {}
        return SessionStatus(
            session_id=str(d["id"]),
            label=d.get("label"),
            headset_connected=bool(headset.get("connected", False)),
            headset_lost=not headset.get("connected", False) and headset.get("connection_state") == "lost",
            video_fps={str(k): float(v.get("fps") or 0.0) for k, v in video.items() if isinstance(v, Mapping)},
            capture_ids=tuple(str(c["id"]) for c in captures),
            simulation=bool(captures[-1].get("simulation", False)) if captures else False,
            jobs=tuple(
                JobStatus.from_json(j) for j in d.get("jobs") or [] if j.get("kind", "registration") == "registration"
            ),
            registration_ids=tuple(str(r["id"]) for r in registrations),
            registration_summaries={str(r["id"]): dict(r.get("summary") or {}) for r in registrations},
            registration_captures={str(r["id"]): str(r.get("capture_id")) for r in registrations},
            registration_qualities={
                str(r["id"]): RegistrationQuality.from_json(r.get("quality")) for r in registrations
            },
        )


@dataclass(frozen=True)
class AuditEntry:
    """One line of the session's audit history (``GET /api/sessions/{id}/audit``)."""

    time: float
    actor: str
    action: str
    plane: str | None = None
    details: Mapping[str, Any] = field(default_factory=dict)
    #: The person (a named token's name; the role for a session's own token) and the declared client program.
    actor_name: str = ""
    client: str | None = None

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> AuditEntry:
        return AuditEntry(
            time=float(d.get("time", 0.0)),
            actor=str(d.get("actor", "")),
            action=str(d.get("action", "")),
            plane=d.get("plane"),
            details=dict(d.get("details") or {}),
            actor_name=str(d.get("actor_name") or d.get("actor", "")),  # a service from before named tokens: the role
            client=d.get("client"),
        )


@dataclass(frozen=True)
class ViewerRequest:
    """The expert page's request for its viewer of the 3D scene (``GET .../scene/requests``).

    Attributes:
        seq: The service's number for it.
        viewer: The viewer's id (as its panel publishes it).
        plane: The target to select and frame; None clears the selection.
    """

    seq: int
    viewer: str
    plane: str | None

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> ViewerRequest:
        try:
            plane = d["plane"]
            if plane is not None and not isinstance(plane, str):
                raise TypeError("plane")
            return ViewerRequest(int(d["seq"]), str(d["viewer"]), plane)
        except (KeyError, TypeError, ValueError) as e:
            raise ConsoleError(f"malformed scene request from the service: {d!r} ({e})") from None
