"""The reference headset (``pipg headset-sim``): the simulator playing a headset against the service.

It is the demo's headset and the protocol's executable documentation (docs/protocol.md):
everything a real headset does, in order, with aiortc and httpx:

1. simulate a patient and a capture (``pipeline.synthetic``; every image says SIMULATION, burnt in by
   ``pipeline.synthetic.render.burn_label``);
2. optionally create the session (``POST /api/sessions``) and print both tokens;
3. connect over WebRTC (:class:`backend.webrtc.client.HeadsetClient`): two send-only video
   tracks, first-person camera then ultrasound, and the ``pipg`` data channel; ``hello``;
4. upload the capture .zip (``POST .../captures``) and announce it (``capture_ready``);
5. request the registration (``POST .../registrations``) unless told not to;
6. stream first-person video rendered from the simulated scene along a slow path around
   the bed, a synthetic B-mode ultrasound video, and ``camera_pose`` messages along the path;
7. print ``job_progress``, ``registration_ready``, ``target_approved`` (plane, position in mm,
   orientation wxyz) and ``target_withdrawn`` messages, acknowledging each after printing
   (the backend's heartbeat ``ping`` is acknowledged by the channel itself);
8. exit after N distinct approvals, or when cancelled (Ctrl-C), closing the peer.

CPU use is kept modest (the demo runs the server and the registration on the same two
cores): 320x240 at 10 fps, first-person frames rendered once in a background thread
(~70 ms each) and then replayed back and forth along the path.

:func:`run_headset` is the in-process entry point (tests, the console's demo);
``backend/commands/headset_sim.py`` is the command line.
"""

from __future__ import annotations

import asyncio
import fractions
import logging
import math
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import av
import cv2
import httpx
import numpy as np
from aiortc.mediastreams import VIDEO_CLOCK_RATE, MediaStreamError, VideoStreamTrack
from scipy.spatial.transform import Rotation, Slerp

from backend.webrtc.client import HeadsetClient, SignallingError
from backend.webrtc.messages import (
    CameraPose,
    CaptureReady,
    JobProgress,
    Message,
    RegistrationReady,
    TargetApproved,
    TargetWithdrawn,
)
from pipeline.errors import PipgError
from pipeline.synthetic.render import burn_label

log = logging.getLogger(__name__)

CLIENT_NAME = "pipg-headset-sim"
TERMINAL_STATES = ("done", "failed", "cancelled")


def wxyz(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion, wxyz order (conventions.md), of a (3,3) rotation; w >= 0."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


# --------------------------------------------------------------------------- ultrasound


class UltrasoundSimulator:
    """A B-mode-looking sector image: speckle, a beating chamber with a moving valve, bright layers.

    Not a physical simulation (no wave propagation): an echogenicity map in (lateral,
    depth) coordinates times Rayleigh speckle, log-compressed, as a scanner displays it.
    It gives the expert's ultrasound pane something alive and recognisable to show.

    Args:
        width, height: Image size in pixels.
        heart_rate_bpm: Beat frequency of the chamber and valve.
        seed: Speckle pattern.
    """

    HALF_ANGLE = math.radians(40.0)
    N_SPECKLE = 6

    def __init__(self, width: int = 320, height: int = 240, heart_rate_bpm: float = 72.0, seed: int = 0):
        self.width, self.height = width, height
        self.beat_hz = heart_rate_bpm / 60.0
        apex_y, r0, r1 = 6.0, 0.06 * height, 0.97 * height
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
        dx, dy = xs - (width - 1) / 2, ys - apex_y
        r, theta = np.hypot(dx, dy), np.arctan2(dx, dy)
        #: (H,W) bool: pixels inside the imaging sector.
        self.inside = (np.abs(theta) <= self.HALF_ANGLE) & (r >= r0) & (r <= r1)
        self._u = (theta / self.HALF_ANGLE).astype(np.float32)  # lateral, -1..1
        self._d = ((r - r0) / (r1 - r0)).astype(np.float32)  # depth, 0..1
        rng = np.random.default_rng(seed)
        self._speckle = [self._speckle_field(rng) for _ in range(self.N_SPECKLE)]

    def _speckle_field(self, rng: np.random.Generator) -> np.ndarray:
        """Rayleigh speckle: the magnitude of band-limited complex Gaussian noise (wider laterally)."""
        shape = (self.height, self.width)
        re = cv2.GaussianBlur(rng.normal(size=shape).astype(np.float32), (0, 0), sigmaX=1.6, sigmaY=0.8)
        im = cv2.GaussianBlur(rng.normal(size=shape).astype(np.float32), (0, 0), sigmaX=1.6, sigmaY=0.8)
        mag = np.hypot(re, im)
        return mag / mag.mean()

    def chamber_scale(self, t: float) -> float:
        """Relative size of the chamber at time ``t`` (s): 1 ± 0.12 over a heartbeat."""
        return 1.0 + 0.12 * math.sin(2 * math.pi * self.beat_hz * t)

    def echogenicity(self, t: float) -> np.ndarray:
        """(H,W) float32 echo strength at time ``t`` before speckle (0 outside the sector)."""
        u, d = self._u, self._d
        s = self.chamber_scale(t)
        echo = np.full_like(u, 0.45)
        echo[d < 0.07] = 0.75  # skin and subcutaneous layers
        uc, dc = 0.05, 0.52
        q = np.hypot((u - uc) / (0.34 * s), (d - dc) / (0.22 * s))
        echo[(q >= 1.0) & (q < 1.35)] = 0.9  # myocardium
        echo[q < 1.0] = 0.05  # blood: anechoic
        # A valve leaflet hinged on the chamber wall, swinging with the beat.
        angle = math.radians(50 + 35 * math.sin(2 * math.pi * self.beat_hz * t))
        hinge = np.array([uc - 0.3 * s, dc - 0.05])
        tip = hinge + 0.25 * np.array([math.cos(angle), math.sin(angle)])
        seg = tip - hinge
        w = np.clip(((u - hinge[0]) * seg[0] + (d - hinge[1]) * seg[1]) / float(seg @ seg), 0, 1)
        dist = np.hypot(u - hinge[0] - w * seg[0], d - hinge[1] - w * seg[1])
        echo[dist < 0.012] = 1.1
        echo[np.abs(d - (0.86 + 0.01 * math.sin(2 * math.pi * self.beat_hz * t))) < 0.015] = 1.2  # pericardium
        echo *= np.exp(-0.7 * d)  # attenuation with depth (after the scanner's gain compensation)
        echo[~self.inside] = 0.0
        return echo

    def frame(self, t: float) -> np.ndarray:
        """(H,W,3) uint8 RGB B-mode image at time ``t`` (s), labelled SIMULATION."""
        k = int(t * 10) % self.N_SPECKLE  # speckle decorrelates slowly, as tissue moves
        intensity = self.echogenicity(t) * self._speckle[k]
        gray = np.log1p(6.0 * intensity) / math.log1p(6.0 * 1.6)
        gray = (np.clip(gray, 0, 1) * 255).astype(np.uint8)
        img = np.repeat(gray[:, :, None], 3, axis=2)
        for depth in np.linspace(0, 1, 6):  # depth ticks along the sector's right edge
            r = 0.06 * self.height + depth * 0.91 * self.height
            x = int((self.width - 1) / 2 + r * math.sin(self.HALF_ANGLE)) + 3
            y = int(6 + r * math.cos(self.HALF_ANGLE))
            cv2.line(img, (x, y), (x + 4, y), (200, 200, 200), 1)
        return burn_label(img)


# --------------------------------------------------------------------------- first-person video


class FirstPersonPath:
    """First-person frames along a slow path through the capture's camera poses, rendered in a thread.

    The path interpolates the simulated capture's true camera poses (positions linearly,
    orientations by slerp) and is played back and forth. Frames are rendered once, in
    order, by a background thread; until a frame is ready the latest rendered one is shown.

    Args:
        scene: The simulated scene (``SyntheticCase.scene``).
        poses: Key ``T_world_camera`` poses, (4,4) each, in path order.
        width, height: Frame size in pixels.
        n_frames: Rendered frames along the path (one way).
        seconds: Time to travel the path one way.
        hfov_deg: Horizontal field of view of the rendering camera.
    """

    def __init__(
        self,
        scene,
        poses: Sequence[np.ndarray],
        width: int = 320,
        height: int = 240,
        n_frames: int = 48,
        seconds: float = 12.0,
        hfov_deg: float = 65.0,
    ):
        from pipeline.synthetic.headset import Intrinsics

        if len(poses) < 2:
            raise PipgError("the first-person path needs at least two camera poses")
        self.scene = scene
        self.width, self.height, self.seconds = width, height, seconds
        self.K = Intrinsics(width, height, hfov_deg).K
        keys = np.arange(len(poses), dtype=float)
        at = np.linspace(0, len(poses) - 1, n_frames)
        P = np.array([np.asarray(T)[:3, 3] for T in poses])
        rot = Slerp(keys, Rotation.from_matrix(np.array([np.asarray(T)[:3, :3] for T in poses])))(at)
        #: (n_frames, 4, 4) T_world_camera along the path.
        self.poses = np.tile(np.eye(4), (n_frames, 1, 1))
        self.poses[:, :3, :3] = rot.as_matrix()
        self.poses[:, :3, 3] = np.stack([np.interp(at, keys, P[:, i]) for i in range(3)], axis=1)
        self._frames: list[np.ndarray] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        placeholder = np.full((height, width, 3), 40, np.uint8)
        cv2.putText(
            placeholder, "rendering...", (width // 3, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (200, 200, 200), 1
        )
        self._placeholder = burn_label(placeholder)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._render_all, name="pipg-sim-render", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    @property
    def rendered(self) -> int:
        return len(self._frames)

    def _render_all(self) -> None:
        from pipeline.synthetic.render import render_rgb

        for T in self.poses:
            if self._stop.is_set():
                return
            img = np.ascontiguousarray(render_rgb(self.scene, self.K, T, self.width, self.height))
            self._frames.append(burn_label(img))  # list.append is atomic: the reader sees whole frames

    def index(self, t: float) -> int:
        """Path frame shown at time ``t`` (s): back and forth along the path."""
        n = len(self.poses)
        if n == 1:
            return 0
        phase = (t / self.seconds) % 2.0
        pos = phase if phase <= 1.0 else 2.0 - phase
        return int(round(pos * (n - 1)))

    def pose(self, t: float) -> np.ndarray:
        """(4,4) T_world_camera of the frame shown at ``t``."""
        return self.poses[self.index(t)]

    def frame(self, t: float) -> np.ndarray:
        """(H,W,3) uint8 RGB frame at ``t``: the rendered path frame, or the latest one rendered so far."""
        i, done = self.index(t), len(self._frames)
        if done == 0:
            return self._placeholder
        return self._frames[min(i, done - 1)]


class SimVideoTrack(VideoStreamTrack):
    """A video track paced at ``fps`` whose frames come from ``source(t)`` ((H,W,3) uint8 RGB at ``t`` s).

    aiortc's own ``VideoStreamTrack`` paces at 30 fps; a third of that is plenty for the
    demo and keeps the encoders' CPU use low.
    """

    def __init__(self, source: Callable[[float], np.ndarray], fps: float = 10.0):
        super().__init__()
        self._source = source
        self.fps = fps
        # Not aiortc's ``_start``, which paces its own ``next_timestamp`` (not used here).
        self._started_at: float | None = None
        self.sent = 0

    async def recv(self) -> av.VideoFrame:
        if self.readyState != "live":
            raise MediaStreamError
        now = time.monotonic()
        if self._started_at is None:
            self._started_at = now
        else:
            wait = self._started_at + self.sent / self.fps - now
            if wait > 0:
                await asyncio.sleep(wait)
        t = self.sent / self.fps
        frame = av.VideoFrame.from_ndarray(self._source(t), format="rgb24")
        frame.pts = int(round(t * VIDEO_CLOCK_RATE))
        frame.time_base = fractions.Fraction(1, VIDEO_CLOCK_RATE)
        self.sent += 1
        return frame


# --------------------------------------------------------------------------- the simulator


@dataclass(frozen=True)
class HeadsetSimConfig:
    """What ``pipg headset-sim`` does.

    Attributes:
        server: Base URL of the service, e.g. ``http://127.0.0.1:8000``.
        session_id, token: The session and its headset token (unless ``create``).
        create: Create a session first (and print its id and both tokens).
        operator_token: Bearer token for creating a session on a server that requires one.
        posture, seed, preset: The simulated patient and capture (``pipg synth``'s options).
        loopback: Offer 127.0.0.1 ICE candidates (as ``pipg serve --webrtc-loopback``).
        exit_after_approvals: Stop after this many distinct approvals; None: run until cancelled.
        request_registration: Request the registration after the upload (else the expert does).
        fps: Frame rate of both video tracks.
        size: (width, height) of both video tracks.
        pose_interval_s: Time between ``camera_pose`` messages.
    """

    server: str
    session_id: str | None = None
    token: str | None = None
    create: bool = False
    operator_token: str | None = None
    posture: str = "supine"
    seed: int = 0
    preset: str = "default"
    loopback: bool = False
    exit_after_approvals: int | None = None
    request_registration: bool = True
    fps: float = 10.0
    size: tuple[int, int] = (320, 240)
    pose_interval_s: float = 0.2

    def __post_init__(self) -> None:
        if not self.create and not (self.session_id and self.token):
            raise PipgError("give --session and --token (the session's headset token), or --create")
        if self.exit_after_approvals is not None and self.exit_after_approvals < 1:
            raise PipgError("--exit-after-approvals must be at least 1")
        if not self.fps > 0:
            raise PipgError("the frame rate must be positive")


@dataclass(frozen=True)
class HeadsetSimReport:
    """What a run did (returned by :func:`run_headset` when it stops on its own).

    Attributes:
        session_id: The session.
        capture_id: The uploaded capture.
        job_id: The registration job it requested (None with ``request_registration=False``).
        registration_id: The last ``registration_ready``'s registration, if one arrived.
        approvals: Distinct ``target_approved`` messages, in arrival order.
        withdrawals: ``target_withdrawn`` messages, in arrival order.
        frames_sent: Frames sent per track role.
    """

    session_id: str
    capture_id: str
    job_id: str | None
    registration_id: str | None
    approvals: tuple[TargetApproved, ...]
    withdrawals: tuple[TargetWithdrawn, ...]
    frames_sent: dict[str, int] = field(default_factory=dict)


def describe_target(msg: TargetApproved) -> str:
    """One line for a person: plane, position in mm (W), orientation wxyz, approval id."""
    T = np.asarray(msg.T_world_probe)
    p = T[:3, 3] * 1000
    q = wxyz(T[:3, :3])
    return (
        f"{msg.plane}: position ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm, "
        f"wxyz ({q[0]:.4f}, {q[1]:.4f}, {q[2]:.4f}, {q[3]:.4f}), approval {msg.approval_id}"
        + (" (override of a low-confidence registration)" if msg.override else "")
    )


class _Printer:
    """The data-channel handler: prints what arrives (before the channel acks it) and counts approvals."""

    def __init__(self, out: Callable[[str], None], exit_after: int | None):
        self.out = out
        self.exit_after = exit_after
        self.approvals: dict[str, TargetApproved] = {}
        self.withdrawals: list[TargetWithdrawn] = []
        self.registration_id: str | None = None
        self.jobs: dict[str, JobProgress] = {}
        self._shown: dict[str, tuple[str, int, str]] = {}
        self.enough = asyncio.Event()
        self.job_changed = asyncio.Event()

    def __call__(self, seq: int, msg: Message) -> None:
        if isinstance(msg, JobProgress):
            self.jobs[msg.job_id] = msg
            self.job_changed.set()
            key = (msg.stage, int(msg.fraction * 10), msg.state)
            if self._shown.get(msg.job_id) != key:  # a line per stage, tenth and state
                self._shown[msg.job_id] = key
                self.out(f"job {msg.job_id[:8]}: {msg.state:<9} {msg.stage:<14} {msg.fraction * 100:3.0f}%")
        elif isinstance(msg, RegistrationReady):
            self.registration_id = msg.registration_id
            self.out(f"registration ready: {msg.registration_id} (the expert now approves or rejects its targets)")
        elif isinstance(msg, TargetApproved):
            again = msg.approval_id in self.approvals
            self.approvals[msg.approval_id] = msg
            self.out(f"{'approved (again)' if again else 'APPROVED'} {describe_target(msg)}")
            if self.exit_after is not None and len(self.approvals) >= self.exit_after:
                self.enough.set()
        elif isinstance(msg, TargetWithdrawn):
            self.withdrawals.append(msg)
            self.out(f"WITHDRAWN {msg.plane}: approval {msg.approval_id}")


def _detail(r: httpx.Response) -> str:
    try:
        return str(r.json().get("detail", r.text))
    except ValueError:
        return r.text


async def _post(http: httpx.AsyncClient, url: str, what: str, **kw) -> dict:
    try:
        r = await http.post(url, **kw)
    except httpx.HTTPError as e:
        raise PipgError(f"cannot reach the service to {what} ({type(e).__name__}: {e})") from None
    if r.status_code >= 400:
        raise PipgError(f"the service refused to {what}: HTTP {r.status_code}: {_detail(r)}")
    return r.json()


def simulate_case(config: HeadsetSimConfig):
    """The simulated patient and capture of ``config`` (``pipeline.synthetic``; a few seconds)."""
    from pipeline.synthetic.generate import preset, synthesize

    return synthesize(preset(config.preset, posture=config.posture, seed=config.seed))


async def run_headset(config: HeadsetSimConfig, *, case=None, out: Callable[[str], None] = print) -> HeadsetSimReport:
    """Play the headset (module docstring) until ``config.exit_after_approvals`` or cancellation.

    Args:
        config: Server, session, simulation and behaviour.
        case: A ready ``SyntheticCase`` (skips the simulation; tests share one).
        out: Where the human-readable lines go.

    Returns:
        The report, when it stops after the approvals it waited for.

    Raises:
        PipgError: the service refused something (the message says what and why), the
            registration it requested failed, or the link was lost.
        asyncio.CancelledError: when cancelled (Ctrl-C); the peer is closed first.
    """
    base = config.server.rstrip("/")
    async with httpx.AsyncClient(timeout=60.0, headers={"X-PIPG-Client": CLIENT_NAME}) as http:  # for the audit log
        session_id, token = config.session_id, config.token
        if config.create:
            headers = {"Authorization": f"Bearer {config.operator_token}"} if config.operator_token else {}
            s = await _post(
                http, f"{base}/api/sessions", "create a session", json={"label": "headset-sim"}, headers=headers
            )
            session_id, token = s["id"], s["headset_token"]
            out(f"session: {s['id']}")
            out(f"headset_token: {s['headset_token']}")
            out(f"expert_token: {s['expert_token']}")
        assert session_id and token
        auth = {"Authorization": f"Bearer {token}"}

        if case is None:
            out(f"simulating a {config.posture} patient (seed {config.seed}, preset {config.preset}) — SIMULATION")
            t0 = time.perf_counter()
            case = await asyncio.to_thread(simulate_case, config)
            out(
                f"simulated in {time.perf_counter() - t0:.1f} s: {len(case.capture.views)} views, "
                f"{len(case.capture.pointcloud)} points"
            )
        capture_zip = await asyncio.to_thread(_zip_capture, case.capture)

        width, height = config.size
        path = FirstPersonPath(case.scene, case.true_poses, width, height)
        ultrasound = UltrasoundSimulator(width, height, seed=config.seed)
        tracks = [SimVideoTrack(path.frame, config.fps), SimVideoTrack(ultrasound.frame, config.fps)]
        printer = _Printer(out, config.exit_after_approvals)
        client = HeadsetClient(base, session_id, token, tracks, loopback=config.loopback, client_name=CLIENT_NAME)
        client.channel.add_handler(printer)
        lost = asyncio.Event()
        closing = False

        def state_changed() -> None:
            if client.pc.connectionState in ("failed", "closed") and not closing:
                lost.set()

        client.pc.on("connectionstatechange", state_changed)
        path.start()
        poses: asyncio.Task | None = None
        try:
            try:
                await client.connect()
            except SignallingError as e:
                raise PipgError(f"the service refused the headset connection: {e}") from None
            out(f"connected: streaming first-person and ultrasound video ({width}x{height} at {config.fps:g} fps)")
            poses = asyncio.get_running_loop().create_task(_send_poses(client, path, tracks[0], config.pose_interval_s))

            up = await _post(
                http,
                f"{base}/api/sessions/{session_id}/captures",
                "upload the capture",
                content=capture_zip,
                headers={**auth, "content-type": "application/zip"},
            )
            capture_id = up["capture_id"]
            out(f"uploaded capture {capture_id} ({len(capture_zip) / 1e6:.1f} MB)")
            await client.channel.request(CaptureReady(capture_id))
            job_id = None
            if config.request_registration:
                job = await _post(
                    http,
                    f"{base}/api/sessions/{session_id}/registrations",
                    "start the registration",
                    json={"capture_id": capture_id},
                    headers=auth,
                )
                job_id = job["job_id"]
                out(f"registration requested: job {job_id}")
            else:
                out("waiting for the expert to start the registration")

            await _wait(printer, lost, job_id)
            await client.channel.drain()  # the last ack must reach the server before the peer closes
            return HeadsetSimReport(
                session_id=session_id,
                capture_id=capture_id,
                job_id=job_id,
                registration_id=printer.registration_id,
                approvals=tuple(printer.approvals.values()),
                withdrawals=tuple(printer.withdrawals),
                frames_sent={"fpv": tracks[0].sent, "ultrasound": tracks[1].sent},
            )
        finally:
            closing = True
            if poses is not None:
                poses.cancel()
                await asyncio.gather(poses, return_exceptions=True)
            await client.close()
            await asyncio.to_thread(path.stop)
            out("headset link closed")


async def _wait(printer: _Printer, lost: asyncio.Event, job_id: str | None) -> None:
    """Until enough approvals arrived; raises if the link is lost or the requested registration fails."""
    while not printer.enough.is_set():
        if lost.is_set():
            raise PipgError("lost the connection to the service")
        job = printer.jobs.get(job_id) if job_id else None
        if job is not None and job.state in ("failed", "cancelled"):
            raise PipgError(f"the registration {job.state} (job {job_id}; see GET /api/jobs/{job_id} for why)")
        printer.job_changed.clear()
        waiters = [asyncio.ensure_future(e.wait()) for e in (printer.enough, lost, printer.job_changed)]
        try:
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waiters:
                w.cancel()


async def _send_poses(client: HeadsetClient, path: FirstPersonPath, track: SimVideoTrack, interval: float) -> None:
    """``camera_pose`` of the first-person frame being sent, every ``interval`` seconds.

    ``t`` is the frame's time on the track's clock. Poses are a stream: never acknowledged.
    """
    while True:
        t = track.sent / track.fps
        if client.channel.is_open:
            client.channel.send(CameraPose(t, path.pose(t)))
        await asyncio.sleep(interval)


def _zip_capture(capture) -> bytes:
    """The capture as the .zip the upload endpoint takes (``pipeline.capture.save_capture``)."""
    from pipeline.capture import save_capture

    with tempfile.TemporaryDirectory(prefix="pipg-sim-") as d:
        return save_capture(capture, Path(d) / "capture.zip").read_bytes()


__all__ = [
    "FirstPersonPath",
    "HeadsetSimConfig",
    "HeadsetSimReport",
    "SimVideoTrack",
    "UltrasoundSimulator",
    "describe_target",
    "run_headset",
    "wxyz",
]
