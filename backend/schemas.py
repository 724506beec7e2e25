"""Request and response bodies of the HTTP API (pydantic), i.e. the OpenAPI schema.

Field names follow docs/conventions.md. Times are Unix seconds; transforms are
4x4 row-major nested lists in the world frame W (right-handed, metres, +z up).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator, model_validator

from backend.quality import MAX_OVERRIDE_REASON
from backend.storage import (
    ApprovalRecord,
    AuditRecord,
    CaptureRecord,
    DeletedSessionRecord,
    JobRecord,
    RegistrationRecord,
)
from backend.webrtc.messages import ProtocolError, rigid_transform
from pipeline.spec import (
    PLANES,
    JobStateName,
    Mode,
    Posture,
    Preset,
    PriorsName,
    ResultFile,
    SessionRole,
    TargetStateName,
)

Matrix4 = list[list[float]]


class ErrorResponse(BaseModel):
    """Every error answer: a human-readable reason."""

    detail: str = Field(examples=["this endpoint needs the expert token, not the headset token"])


class ValidationIssue(BaseModel):
    """One problem the framework found in a request (its validation error, without the offending input)."""

    loc: list[str | int] = Field(description='where: e.g. ["body", "T_world_probe", 3, 0]')
    msg: str
    type: str = Field(examples=["missing", "literal_error", "json_invalid"])
    ctx: dict[str, Any] | None = Field(default=None, description='the rule that failed, e.g. {"max_length": 200}')


class UnprocessableResponse(BaseModel):
    """A 422: the framework's list of validation issues, or the service's own reason (a string)."""

    detail: str | list[ValidationIssue]


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str
    time: float = Field(description="server time, Unix seconds")


class PlaneSpec(BaseModel):
    plane: str = Field(description="scan-plane name (docs/conventions.md)")
    title: str = Field(description="the view's name as the console and the page show it")
    marker: str = Field(
        description="where the probe's orientation marker points, in words and as a clock position on the chest "
        "(12:00 cephalad, 3:00 the patient's left), e.g. \"toward the patient's right shoulder (10:30)\""
    )
    expected_view: str = Field(description="what the ultrasound image shows when the probe is right")


class Spec(BaseModel):
    """The closed sets and limits this service uses (``pipeline.spec``), for clients that show or check them."""

    modes: list[Mode] = Field(description="registration modes (the `mode` of a registration request)")
    priors: list[PriorsName] = Field(description="prior providers (the `priors` of a registration request)")
    presets: list[Preset] = Field(description="guidance availability presets (the `preset` of a registration request)")
    default_preset: Preset
    postures: list[Posture] = Field(description="every posture, e.g. a capture's posture hint")
    planes: list[PlaneSpec] = Field(description="every scan plane with its title, in the conventions' order")
    job_states: list[JobStateName]
    target_states: list[TargetStateName]
    result_files: list[ResultFile] = Field(description="the files of a registration result")
    max_adjustment_m: float = Field(
        description="largest distance (m) between an approved adjusted probe position and the proposed one, as "
        "this service enforces it (setting max_adjustment_m)"
    )


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    label: str | None = Field(default=None, max_length=200, description="free-form label shown in the console")


class SessionCreated(BaseModel):
    """The two tokens are returned only here; the server stores their SHA-256 digests."""

    id: str
    headset_token: str = Field(description="give to the headset; authorises headset endpoints of this session")
    expert_token: str = Field(description="give to the remote expert; authorises expert endpoints of this session")
    created_at: float


#: Names a person may not be given: the audit log records these for the session's own tokens,
#: the operator token and the service itself, so a person so named could pass for one of them.
RESERVED_NAMES = frozenset({"headset", "expert", "operator", "system"})


class TokenIssue(BaseModel):
    """A token for one person: the audit log records this name with everything the token does."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(
        min_length=1,
        max_length=100,
        examples=["Dr. Ada Lovelace"],
        description="the person, as the audit log shows them",
    )
    role: SessionRole = Field(default="expert", description="what the token authorises, as a session's own token")

    @field_validator("name")
    @classmethod
    def _a_name(cls, v: str) -> str:
        v = v.strip()
        if not v or not v.isprintable():
            raise ValueError("name must be printable text (no control characters), not blank")
        if v.lower() in RESERVED_NAMES:
            raise ValueError(
                f"{v!r} is reserved: the audit log uses it for a session's own tokens, the operator "
                "and the service; give the person's name"
            )
        return v


class TokenIssued(BaseModel):
    """A named token, returned only here; the server stores its SHA-256 digest."""

    id: str = Field(description="the token's id (not a secret), as the token_issued audit entry names it")
    session_id: str
    name: str
    role: SessionRole
    token: str = Field(description="give to that person; authorises the role's endpoints of this session")
    created_at: float


class CaptureInfo(BaseModel):
    id: str
    created_at: float
    size_bytes: int
    sha256: str
    n_views: int
    n_points: int
    n_priors: int
    posture_hint: str | None
    simulation: bool = Field(description="true for a simulator capture (synthetic patient)")

    @classmethod
    def of(cls, c: CaptureRecord) -> CaptureInfo:
        return cls(
            id=c.id,
            created_at=c.created_at,
            size_bytes=c.size_bytes,
            sha256=c.sha256,
            n_views=c.n_views,
            n_points=c.n_points,
            n_priors=c.n_priors,
            posture_hint=c.posture_hint,
            simulation=c.simulation,
        )


class CaptureCreated(BaseModel):
    capture_id: str
    capture: CaptureInfo


class JobInfo(BaseModel):
    job_id: str
    session_id: str
    kind: str = Field(examples=["registration"])
    state: JobStateName
    stage: str | None = Field(default=None, description="current stage name, as reported by the job")
    fraction: float = Field(ge=0, le=1, description="progress in [0, 1]")
    error: str | None = Field(default=None, description="why it failed or was cancelled")
    result: Any = Field(
        default=None,
        description="the job's JSON result once done (a registration: {registration_id, targets, quality})",
    )
    params: dict[str, Any] = {}
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None

    @classmethod
    def of(cls, j: JobRecord) -> JobInfo:
        return cls(
            job_id=j.id,
            session_id=j.session_id,
            kind=j.kind,
            state=j.state,
            stage=j.stage,
            fraction=j.fraction,
            error=j.error,
            result=j.result,
            params=dict(j.params),
            created_at=j.created_at,
            started_at=j.started_at,
            finished_at=j.finished_at,
        )


class RegistrationRequest(BaseModel):
    """Options of a registration (all optional). Values mirror ``pipg register``."""

    # The combination refused below, in the schema too (so that clients and fuzzers know it).
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "not": {
                "required": ["mode", "priors"],
                "properties": {"mode": {"const": "rgb_only"}, "priors": {"const": "pointcloud"}},
            }
        },
    )
    capture_id: str | None = Field(
        default=None, description="capture to register; default: the session's latest capture"
    )
    mode: Mode = Field(
        default="full",
        description="the paper's configurations: full pipeline, ICP without part matching, RGB priors only",
    )
    priors: PriorsName = Field(
        default="auto",
        description="human-mesh priors: the capture's (auto when it has some) or placed from the point cloud",
    )
    preset: Preset = Field(
        default="paper", description="which scan planes each posture offers (paper: the paper's pilot)"
    )

    @model_validator(mode="after")
    def _rgb_only_needs_rgb_priors(self):
        # The pipeline's own rule (pipeline.registration.pipeline.register_body): refused here, when it
        # is asked for, rather than as a job that fails a moment later.
        if self.mode == "rgb_only" and self.priors == "pointcloud":
            raise ValueError(
                "mode rgb_only fits the RGB mesh-recovery priors alone, so it cannot use priors "
                "'pointcloud'; use priors auto or capture, or mode full or icp_only"
            )
        return self


class QualityInfo(BaseModel):
    """The registration's own quality check (result.json's ``quality``, normalised by the service).

    ``ok`` false means *low-confidence*: show ``reasons`` prominently; its targets are approved
    only with an override. Beside the three fields below come the pipeline's measured terms,
    passed on as it writes them (``pipeline.registration.quality.Quality``: e.g.
    ``visible_distance_mm``, ``free_space_violation``, ``explained_fraction``, ``part_coverage``,
    ``left_right_consistent``, ``support``, ``support_plausible``, ``posture``,
    ``posture_margin_mm``, ``thresholds``); none for a result from before the check.
    Why passed on rather than listed: the service judges nothing but ``ok``, and a term the
    pipeline adds or renames reaches the expert without a service change.
    """

    model_config = ConfigDict(extra="allow")
    ok: bool = Field(description="the check passed (true also when there was no check: see assessed)")
    assessed: bool = Field(description="false for a result written without a quality check (then ok is true)")
    reasons: list[str] = Field(default=[], description="why the check failed, one sentence each; empty when ok")


class RegistrationInfo(BaseModel):
    id: str
    capture_id: str
    job_id: str | None
    created_at: float
    summary: dict[str, Any]
    quality: QualityInfo = Field(description="the registration's quality check; ok false: low-confidence")

    @classmethod
    def of(cls, r: RegistrationRecord, quality: dict[str, Any]) -> RegistrationInfo:
        return cls(
            id=r.id,
            capture_id=r.capture_id,
            job_id=r.job_id,
            created_at=r.created_at,
            summary=dict(r.summary),
            quality=QualityInfo(**quality),
        )


class VideoTrackInfo(BaseModel):
    frames: int = Field(description="frames received since the track started")
    fps: float = Field(description="frames per second over the last 2 s")
    width: int | None
    height: int | None
    last_frame_age_s: float | None
    live: bool


class PoseInfo(BaseModel):
    t: float = Field(description="the headset's timestamp of the pose, seconds")
    T: Matrix4 = Field(description="4x4 transform into W")


class HeadsetInfo(BaseModel):
    connected: bool = Field(description="a headset peer connection is established")
    connection_state: str | None = Field(
        default=None,
        description="new, connecting, connected, failed or closed; `lost`: the headset stopped answering the data "
        "channel's heartbeat and its link was closed (it must reconnect); null: no headset link",
    )
    lost_at: float | None = Field(default=None, description="when the headset was declared lost (Unix s), while `lost`")
    data_channel_open: bool = False
    tracks: list[str] = Field(default=[], description="roles of the received video tracks, in m-line order")
    camera_pose: PoseInfo | None = Field(default=None, description="latest camera_pose (T_world_camera)")
    probe_pose: PoseInfo | None = Field(default=None, description="latest probe_pose (T_world_probe)")
    client: str | None = Field(default=None, description="client name from the headset's hello")
    experts: int = Field(default=0, description="expert viewers connected")


class SessionInfo(BaseModel):
    id: str
    created_at: float
    label: str | None
    role: SessionRole = Field(description="the role of the token that made this request")
    captures: list[CaptureInfo]
    jobs: list[JobInfo]
    registrations: list[RegistrationInfo]
    headset: HeadsetInfo
    video: dict[str, VideoTrackInfo] = Field(description="per role (fpv, ultrasound): what the backend receives")


class SdpOffer(BaseModel):
    sdp: str = Field(description="the complete offer SDP, ICE gathering finished (non-trickle)")
    type: str = Field(default="offer", examples=["offer"])


class SdpAnswer(BaseModel):
    sdp: str = Field(description="the complete answer SDP (all candidates included)")
    type: Literal["answer"] = "answer"
    tracks: list[str | None] = Field(
        description="role of each video m-line, in order: for the headset what the backend will treat each "
        "track as; for an expert what it will receive on each (null: inactive)"
    )


#: A viewer's id as the 3D console publishes it (``secrets.token_urlsafe``).
VIEWER_ID_PATTERN = r"^[A-Za-z0-9_-]{8,64}$"


class SceneSelect(BaseModel):
    """The expert page's selection, for its own viewer of the 3D scene."""

    model_config = ConfigDict(extra="forbid")
    plane: str | None = Field(
        max_length=40, description="the scan plane to select and frame (docs/conventions.md); null clears it"
    )

    @field_validator("plane")
    @classmethod
    def _known_plane(cls, value: str | None) -> str | None:
        if value is not None and value not in PLANES:
            raise ValueError(f"unknown scan plane {value!r}; planes: {', '.join(PLANES)}")
        return value


class SceneSelectResult(BaseModel):
    delivered: bool = Field(description="a 3D console follows this session's requests and was sent this one")


class SceneTicket(BaseModel):
    """A short-lived, single-use credential for one websocket to the session's 3D scene."""

    ticket: str = Field(description="goes in the websocket URL's `ticket` query parameter; opens one connection")
    expires_in_s: float = Field(description="seconds left to open the websocket")
    client: str = Field(description="path of viser's client page, to embed (it needs no token)")
    websocket: str = Field(description="path and query of the scene's websocket, ticket included")


# --------------------------------------------------------------------------- targets and approvals


class ApprovalInfo(BaseModel):
    """An expert's approval of one plane's target (the pose the headset shows)."""

    approval_id: str
    registration_id: str
    plane: str
    T_world_probe: Matrix4 = Field(description="the approved probe pose, 4x4 P→W (the proposed one unless adjusted)")
    adjusted: bool = Field(description="the expert changed the proposed pose")
    decided_by: str = Field(description="the role that approved it")
    decided_at: float
    acked_at: float | None = Field(
        default=None, description="when the headset acknowledged target_approved (null: not yet)"
    )
    active: bool = Field(description="false once withdrawn (rejected) or superseded (approved again)")
    withdrawn_at: float | None = None
    superseded_by: str | None = Field(default=None, description="the approval that replaced this one")
    withdrawal_acked_at: float | None = Field(
        default=None, description="when the headset acknowledged its target_withdrawn"
    )
    override: bool = Field(default=False, description="approved although the registration's quality check failed")
    override_reason: str | None = Field(default=None, description="the expert's reason for the override")

    @classmethod
    def of(cls, a: ApprovalRecord) -> ApprovalInfo:
        return cls(
            approval_id=a.id,
            registration_id=a.registration_id,
            plane=a.plane,
            T_world_probe=a.T_world_probe,
            adjusted=a.adjusted,
            decided_by=a.decided_by,
            decided_at=a.decided_at,
            acked_at=a.acked_at,
            active=a.active,
            withdrawn_at=a.withdrawn_at,
            superseded_by=a.superseded_by,
            withdrawal_acked_at=a.withdrawal_acked_at,
            override=a.override,
            override_reason=a.override_reason,
        )


class TargetInfo(BaseModel):
    """One plane's proposed target and the expert's decision on it.

    For the headset token the proposed pose fields (``T_world_probe``, ``position``,
    ``wxyz``) are null: the headset only ever gets approved poses (``approval``).
    """

    plane: str = Field(examples=["plax"])
    state: TargetStateName
    T_world_probe: Matrix4 | None = Field(default=None, description="the proposed probe pose, 4x4 P→W")
    position: list[float] | None = Field(default=None, description="proposed probe position in W, metres")
    wxyz: list[float] | None = Field(default=None, description="proposed probe orientation, quaternion wxyz")
    landmark: str | None = Field(default=None, description="the anatomical landmark the rule places the probe at")
    rule: str | None = Field(default=None, description="the placement rule, in words")
    on_surface: bool | None = Field(default=None, description="the pose lies on the fitted skin surface")
    approval: ApprovalInfo | None = Field(
        default=None, description="the active approval (state approved): the pose sent to the headset"
    )
    reason: str | None = Field(default=None, description="the expert's reason, for a rejected target")
    updated_at: float


class TargetList(BaseModel):
    registration_id: str | None = Field(description="the registration the targets belong to (null: none yet)")
    capture_id: str | None = None
    created_at: float | None = None
    quality: QualityInfo | None = Field(
        default=None, description="the registration's quality check (null: no registration)"
    )
    targets: list[TargetInfo]


class ApproveRequest(BaseModel):
    """Optional body of an approval: an adjusted pose, which registration is meant, an override.

    A target of a low-confidence registration (its quality check failed) is approved only with
    ``override: true`` and the expert's ``override_reason``.
    """

    model_config = ConfigDict(extra="forbid")
    T_world_probe: Matrix4 | None = Field(
        default=None,
        description="adjusted probe pose, 4x4 P→W, rigid (proper rotation, last row 0 0 0 1); its position may be "
        "at most max_adjustment_m (default 5 cm) from the proposed one. Omit to approve the proposed pose.",
    )
    registration_id: str | None = Field(default=None, description="default: the session's latest registration")
    # Strict: "yes" or 1 is not a deliberate override.
    override: StrictBool = Field(default=False, description="approve although the registration's quality check failed")
    override_reason: str | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_OVERRIDE_REASON,
        description="why the expert overrides the failed check (required with override; for the audit log)",
    )

    @field_validator("T_world_probe")
    @classmethod
    def _rigid(cls, v):
        if v is None:
            return v
        try:
            return rigid_transform("T_world_probe", v).tolist()
        except ProtocolError as e:
            raise ValueError(str(e)) from None

    @field_validator("override_reason")
    @classmethod
    def _meaningful(cls, v):
        if v is not None and not v.strip():
            raise ValueError("override_reason must say why (it is blank)")
        return None if v is None else v.strip()

    @model_validator(mode="after")
    def _override_with_reason(self):
        # An override without a reason, or a reason without an override, is a client mistake: say so
        # rather than approve without the record the override exists for.
        if self.override and self.override_reason is None:
            raise ValueError("override: true needs an override_reason (why the failed quality check is overridden)")
        if self.override_reason is not None and not self.override:
            raise ValueError("override_reason is only meaningful with override: true")
        return self


class RejectRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reason: str | None = Field(default=None, max_length=2000, description="why, for the audit log")
    registration_id: str | None = Field(default=None, description="default: the session's latest registration")


class ApproveResult(BaseModel):
    created: bool = Field(description="false when this pose was already approved: nothing changed, nothing was sent")
    approval: ApprovalInfo
    superseded: ApprovalInfo | None = Field(
        default=None, description="the approval this one replaced (withdrawn from the headset)"
    )
    sent: int = Field(
        description="data-channel messages sent now (0 while no headset is connected: it gets them on connecting)"
    )


class RejectResult(BaseModel):
    changed: bool = Field(description="false when the target was already rejected")
    target: TargetInfo
    withdrawn: ApprovalInfo | None = Field(
        default=None, description="the approval this rejection withdrew from the headset"
    )
    sent: int


class AuditEntry(BaseModel):
    """One audited event: who (role and person) did what, when, to which plane of which registration."""

    id: int
    time: float
    actor: str = Field(description="role: operator, headset, expert, or system")
    actor_name: str = Field(
        description="the person: a named token's name; the role for a session's own tokens, "
        "the operator token and the system"
    )
    client: str | None = Field(default=None, description="the program the request declared (X-PIPG-Client), if any")
    action: str = Field(
        examples=["approve"],
        description="session_created, capture_uploaded, registration_stored, approve, reject, approval_acked, "
        "withdrawal_acked, session_deleted",
    )
    plane: str | None
    registration_id: str | None
    details: dict[str, Any] = Field(
        description="approve: approval_id, adjusted, T_world_probe, proposed_T_world_probe, supersedes, override "
        "(and with an override: override_reason, quality_reasons); reject: reason, T_world_probe, withdrawn_approval_id"
    )

    @classmethod
    def of(cls, a: AuditRecord) -> AuditEntry:
        return cls(
            id=a.id,
            time=a.time,
            actor=a.actor,
            actor_name=a.actor_name,
            client=a.client,
            action=a.action,
            plane=a.plane,
            registration_id=a.registration_id,
            details=dict(a.details),
        )


class AuditLog(BaseModel):
    session_id: str
    entries: list[AuditEntry]


# --------------------------------------------------------------------------- retention (deleted sessions)


class PersonInfo(BaseModel):
    """Who did something: role, person and declared client (as in an audit entry)."""

    role: str
    name: str
    client: str | None = None


class DeletedSessionInfo(BaseModel):
    """The tombstone of a deleted session: its data is gone, its record stays."""

    id: str
    label: str | None
    created_at: float
    deleted_at: float
    deleted_by: PersonInfo

    @classmethod
    def of(cls, d: DeletedSessionRecord) -> DeletedSessionInfo:
        return cls(
            id=d.id,
            label=d.label,
            created_at=d.created_at,
            deleted_at=d.deleted_at,
            deleted_by=PersonInfo(role=d.deleted_by.role, name=d.deleted_by.name, client=d.deleted_by.client),
        )


class DeletedSessionList(BaseModel):
    sessions: list[DeletedSessionInfo] = Field(description="oldest deletion first")


class SessionRecordExport(BaseModel):
    """A deleted session's full record: its tombstone and every audit entry, oldest first."""

    format: Literal["pipg-session-record"] = "pipg-session-record"
    version: Literal[1] = 1
    session: DeletedSessionInfo
    entries: list[AuditEntry]
