"""Registration jobs: the seam between the service and ``pipeline.registration``.

:meth:`Registrations.start` queues a job that loads a stored capture, calls the
registration function, saves its result into the staging area and moves it into
the session with its proposed targets (one transaction, see
:meth:`backend.storage.Storage.store_registration`).

The registration function has the pipeline's signature
``register(capture, config=None, progress=None) -> result``, where ``config`` is a
``pipeline.registration.RegistrationConfig`` built from the request's
:class:`RegistrationOptions`, ``progress(stage, fraction)`` is the job's progress
callback (raising :class:`~backend.jobs.JobCancelled` once the job is cancelled,
which aborts the run), and ``result.save(out_dir)`` writes result.json, mesh.ply,
labels.npz, skeleton.json and targets.json (formats in docs/conventions.md) into
``out_dir``, an empty directory that already exists. By default it is
``pipeline.registration.register``, imported in a worker thread when the service starts
(importing torch takes seconds, which must not block the event loop);
:func:`backend.app.create_app` accepts another.

The registration runs in the job runner's worker threads (two at once by default); they
share the pipeline's process-wide Anny body model (``pipeline.body.shared_anny``), as the
pipeline intends, so only the first registration in a process pays for loading it.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

from backend.jobs import JobRunner, ProgressFn
from backend.quality import quality_of
from backend.storage import Actor, CaptureRecord, JobRecord, Storage
from pipeline.capture import CaptureLimits
from pipeline.errors import PipgError
from pipeline.spec import MODES, PRESETS, PRIORS, Mode, Preset, PriorsName

REGISTRATION_JOB = "registration"

# The values RegistrationOptions accepts (MODES, PRIORS, PRESETS) come from the light spec, which the
# pipeline uses too: the HTTP schema needs no torch import.

#: result.json keys copied into a registration's summary (session listings).
SUMMARY_KEYS = ("body_model", "posture", "simulation", "total_s", "timings_s", "residuals_m", "warnings", "planes")


class SavableResult(Protocol):
    def save(self, out_dir: str | Path) -> Any: ...


RegisterFn = Callable[..., SavableResult]


class RegistrationUnavailable(PipgError):
    """The registration pipeline is not installed in this build (HTTP 503)."""


class RegistrationRequestError(PipgError):
    """The request names no usable capture (HTTP 404/409 depending on ``status``)."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class RegistrationOptions:
    """What a registration request may choose (validated by the HTTP schema).

    Attributes:
        mode: ``full``, ``icp_only`` or ``rgb_only``: the paper's ablation configurations.
        priors: ``auto`` (the capture's priors if it has some, else the point cloud),
            ``capture`` or ``pointcloud``.
        preset: Which scan planes each posture offers: ``paper``, ``reachable`` or ``all``.
    """

    mode: Mode = "full"
    priors: PriorsName = "auto"
    preset: Preset = "paper"

    def __post_init__(self) -> None:
        for name, allowed in (("mode", MODES), ("priors", PRIORS), ("preset", PRESETS)):
            if getattr(self, name) not in allowed:
                raise PipgError(
                    f"unknown registration {name} {getattr(self, name)!r}; choose one of {', '.join(allowed)}"
                )

    def to_config(self):
        """The ``pipeline.registration.RegistrationConfig`` of these options."""
        from pipeline.registration import RegistrationConfig

        return RegistrationConfig(mode=self.mode, priors=self.priors, guidance_preset=self.preset)

    def to_json(self) -> dict[str, str]:
        return asdict(self)


def default_register() -> RegisterFn:
    """``pipeline.registration.register``, or :class:`RegistrationUnavailable`."""
    try:
        from pipeline.registration import register
    except ImportError as e:
        raise RegistrationUnavailable(f"the registration pipeline is not available in this build ({e})") from None
    return register


def summary_of(result_dir: Path) -> dict[str, Any]:
    """The result.json fields a session listing shows (:data:`SUMMARY_KEYS` that are present)."""
    try:
        result = json.loads((result_dir / "result.json").read_text())
    except (OSError, ValueError):
        return {}
    return {k: result[k] for k in SUMMARY_KEYS if k in result}


def _targets(result_dir: Path) -> list[dict[str, Any]]:
    path = result_dir / "targets.json"
    try:
        targets = json.loads(path.read_text())["targets"]
        if not isinstance(targets, list):
            raise TypeError(f"'targets' is a {type(targets).__name__}, not a list")
        for t in targets:
            if not isinstance(t["plane"], str) or len(t["T_world_probe"]) != 4:
                raise ValueError(f"target {t['plane']!r} needs a plane name and a 4x4 T_world_probe")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise PipgError(f"the registration result has no valid targets.json ({type(e).__name__}: {e})") from None
    return targets


def _forward_only(progress: ProgressFn) -> ProgressFn:
    """``progress`` with a fraction that never goes back.

    Why: a client draws one progress bar per job, and the pipeline's overall fraction can
    step back between stages (its stage shares are not all in running order).
    """
    best = 0.0

    def report(stage: str, fraction: float) -> None:
        nonlocal best
        best = max(best, float(fraction))  # a NaN fraction loses the comparison: the last value stays
        progress(stage, best)

    return report


def _check_priors(options: RegistrationOptions, capture: CaptureRecord) -> None:
    """Refuse, when asked, the options that the pipeline would refuse for this capture a moment later.

    Its rules (``pipeline.registration.providers.get_provider``, ``register_body``): priors
    ``capture`` need a capture with priors; ``rgb_only`` fits RGB priors alone, so with
    ``auto`` it too needs them (``auto`` falls back to the point cloud).
    """
    if capture.n_priors > 0:
        return
    if options.priors == "capture":
        raise RegistrationRequestError(
            f"priors 'capture' need a capture with priors, and capture {capture.id} has "
            "none; use priors auto or pointcloud",
            422,
        )
    if options.mode == "rgb_only":
        raise RegistrationRequestError(
            f"mode rgb_only fits the capture's RGB priors alone, and capture {capture.id} "
            "has none; use mode full or icp_only",
            422,
        )


class Registrations:
    """Starts registration jobs and stores their results.

    Args:
        storage: The store.
        runner: The job runner.
        register: The registration function; None resolves :func:`default_register` per request.
        capture_limits: The limits uploads were checked with; a job loads its capture with
            the same ones, so that what was accepted is never refused later.
    """

    def __init__(
        self,
        storage: Storage,
        runner: JobRunner,
        register: RegisterFn | None = None,
        capture_limits: CaptureLimits | None = None,
    ):
        self.storage = storage
        self.runner = runner
        self._register = register
        self.capture_limits = capture_limits or CaptureLimits()

    def resolve(self) -> RegisterFn:
        """The registration function; the first call imports the pipeline (torch: seconds), so
        call it from a worker thread, never on the event loop (:meth:`warm_up`, the route)."""
        if self._register is None:
            self._register = default_register()
        return self._register

    def warm_up(self) -> None:
        """Import the pipeline ahead of the first request (run in a thread at start-up).

        An unavailable pipeline is reported by the first request (503), not here.
        """
        with contextlib.suppress(RegistrationUnavailable):
            self.resolve()

    def start(
        self,
        session_id: str,
        capture_id: str | None = None,
        options: RegistrationOptions = RegistrationOptions(),
        *,
        requested_by: str | Actor | None = None,
        client: str | None = None,
    ) -> JobRecord:
        """Queue a registration of ``capture_id`` (default: the session's latest capture).

        The job's params are ``{"capture_id", "mode", "priors", "preset"}``; its result
        ``{"registration_id", "targets", "quality"}`` (the number of proposed targets, the
        registration's normalised quality check, :mod:`backend.quality`). ``requested_by``
        (a role or the person) and ``client`` (``X-PIPG-Client``) go into the ``registration_stored`` audit entry.

        Raises:
            RegistrationRequestError: no such capture in this session (404), none uploaded (409), or
                options that this capture cannot satisfy (422: it has no priors to use).
            RegistrationUnavailable: no registration pipeline.
        """
        capture: CaptureRecord | None
        if capture_id is None:
            captures = self.storage.list_captures(session_id)
            if not captures:
                raise RegistrationRequestError("this session has no capture yet; upload one first", 409)
            capture = captures[-1]
        else:
            capture = self.storage.get_capture(capture_id)
            if capture is None or capture.session_id != session_id:
                raise RegistrationRequestError(f"no capture {capture_id} in this session", 404)
        _check_priors(options, capture)
        register = self.resolve()  # fail now (503) rather than in the job; imported already, see warm_up
        storage, limits = self.storage, self.capture_limits

        def job(progress: ProgressFn) -> dict[str, Any]:
            from pipeline.capture import load_capture

            progress("load_capture", 0.0)
            cap = load_capture(storage.abspath(capture.path), limits)
            result = register(cap, config=options.to_config(), progress=_forward_only(progress))
            progress("saving", 1.0)
            staged = storage.staging_path(".registration")
            staged.mkdir()
            try:
                result.save(staged)
                targets = _targets(staged)
                rec = storage.store_registration(
                    session_id,
                    capture.id,
                    getattr(progress, "job_id", None),
                    staged,
                    summary_of(staged),
                    targets,
                    requested_by=requested_by,
                    client=client,
                )
            finally:
                if staged.exists():
                    shutil.rmtree(staged, ignore_errors=True)
            # The verdict rides with the result so that whoever follows the job learns at once
            # whether the new registration is low-confidence.
            return {
                "registration_id": rec.id,
                "targets": len(targets),
                "quality": quality_of(storage.abspath(rec.path)),
            }

        return self.runner.submit(session_id, REGISTRATION_JOB, job, {"capture_id": capture.id, **options.to_json()})
