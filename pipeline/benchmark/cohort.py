"""The benchmark cohort and its runner: simulate each case, register it in every mode, score every plane.

:func:`define_cohort` picks the subjects from the run's seed; :func:`run_cohort` simulates each
subject in each posture, runs the registration in each configuration of the paper's ablation, and
scores every scored plane against the simulation's ground truth (:mod:`pipeline.benchmark.metrics`).
A case or mode that raises is recorded as failed with its message — never dropped — so the report
can count it. Everything is a SIMULATION.
"""

from __future__ import annotations

import os
import resource
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from pipeline.anatomy import ThoracicSkeleton, body_surface
from pipeline.anatomy.surface import BodySurface
from pipeline.benchmark.config import METRICS, BenchConfig
from pipeline.benchmark.metrics import PlaneScore, score_plane, torso_errors
from pipeline.guidance import PLANES, ProbeTarget
from pipeline.progress import ProgressCallback, no_progress
from pipeline.registration import MODES, RegistrationConfig, RegistrationResult, register
from pipeline.registration.evaluation import torso_surface_distance
from pipeline.synthetic.generate import SyntheticCase, synthesize
from pipeline.synthetic.subjects import Subject, sample_subject

#: BMI bands (kg/m²) the stratified cohort cycles through: (name, lower bound, upper bound).
BMI_BANDS: tuple[tuple[str, float, float], ...] = (
    ("lean", 0.0, 22.0),
    ("average", 22.0, 27.0),
    ("heavy", 27.0, np.inf),
)
#: Candidate draws per subject before the stratified cohort settles for a sex match only.
MAX_DRAWS = 40


def bmi_band(bmi: float) -> str:
    """The :data:`BMI_BANDS` name of a BMI (kg/m²)."""
    return next(name for name, lo, hi in BMI_BANDS if lo <= bmi < hi)


def subject_of(synth_seed: int) -> Subject:
    """The subject :func:`pipeline.synthetic.generate.synthesize` draws for ``SynthConfig.seed``.

    synthesize's first draw from ``default_rng(seed)`` is the subject's seed; repeating it here lets
    the cohort be chosen without simulating captures (a test checks the two agree).
    """
    return sample_subject(int(np.random.default_rng(synth_seed).integers(2**31)))


@dataclass(frozen=True)
class CohortSubject:
    """One subject of the cohort.

    Attributes:
        index: 0-based position in the cohort.
        synth_seed: ``SynthConfig.seed`` of every capture of this subject (all postures).
        sex, height_m, mass_kg, bmi: The subject's phenotype (m, kg, kg/m²).
        band: BMI band name.
        stratum: The (sex, band) the stratified cohort asked for at this index, or None.
        stratum_met: Whether the subject lies in that stratum.
    """

    index: int
    synth_seed: int
    sex: str
    height_m: float
    mass_kg: float
    bmi: float
    band: str
    stratum: tuple[str, str] | None = None
    stratum_met: bool = True

    @property
    def label(self) -> str:
        return f"S{self.index + 1:02d}"

    def to_json(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "index": self.index,
            "synth_seed": self.synth_seed,
            "sex": self.sex,
            "height_m": self.height_m,
            "mass_kg": self.mass_kg,
            "bmi": self.bmi,
            "band": self.band,
            "stratum": list(self.stratum) if self.stratum else None,
            "stratum_met": self.stratum_met,
        }


def _cohort_subject(index: int, seed: int, stratum: tuple[str, str] | None, subject: Subject) -> CohortSubject:
    band = bmi_band(subject.bmi)
    met = stratum is None or (subject.sex, band) == stratum
    return CohortSubject(index, seed, subject.sex, subject.height_m, subject.mass_kg, subject.bmi, band, stratum, met)


def define_cohort(config: BenchConfig) -> tuple[CohortSubject, ...]:
    """The run's subjects, deterministic in ``config.seed`` and ``config.n_subjects``.

    Candidate seeds come from one stream seeded by ``config.seed``. With ``config.stratify`` subject
    i must be female for even i and male for odd i, in BMI band i mod 3, so that ten subjects span
    both sexes and all bands (the paper's five volunteers were all male, 180 ± 7 cm, 75 ± 7 kg);
    candidates that do not fit are skipped (after :data:`MAX_DRAWS` a sex match will do).
    """
    rng = np.random.default_rng(config.seed)
    out: list[CohortSubject] = []
    for i in range(config.n_subjects):
        if not config.stratify:
            seed = int(rng.integers(2**31))
            out.append(_cohort_subject(i, seed, None, subject_of(seed)))
            continue
        stratum = (("female", "male")[i % 2], BMI_BANDS[i % len(BMI_BANDS)][0])
        fallback: CohortSubject | None = None
        chosen: CohortSubject | None = None
        for _ in range(MAX_DRAWS):
            seed = int(rng.integers(2**31))
            cand = _cohort_subject(i, seed, stratum, subject_of(seed))
            if cand.stratum_met:
                chosen = cand
                break
            if fallback is None or (cand.sex == stratum[0] and fallback.sex != stratum[0]):
                fallback = cand
        out.append(chosen or fallback)  # type: ignore[arg-type]
    return tuple(out)


@dataclass(frozen=True)
class CaseSpec:
    """One simulated case: a subject in a posture."""

    index: int
    subject: CohortSubject
    posture: str

    @property
    def id(self) -> str:
        return f"{self.subject.label}-{self.posture}"


def cohort_cases(config: BenchConfig, subjects: tuple[CohortSubject, ...]) -> tuple[CaseSpec, ...]:
    """Every subject in every posture, subject by subject."""
    return tuple(CaseSpec(i, s, p) for i, (s, p) in enumerate((s, p) for s in subjects for p in config.postures))


def _rss_bytes() -> int | None:
    """Resident set size of this process now (Linux /proc), or None where unavailable."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def peak_rss_bytes() -> int:
    """The process's peak RSS so far (getrusage; KiB on Linux)."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


class RssSampler:
    """Samples this process's RSS in a thread while in the context: ``start`` and ``peak`` in bytes.

    Why a thread: the process-wide peak (getrusage) never goes down, so it cannot show what one
    registration adds after an earlier one peaked higher; tracemalloc misses torch's allocator.
    """

    def __init__(self, interval_s: float = 0.02):
        self.interval_s = interval_s
        self.start: int | None = None
        self.peak: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _sample(self) -> None:
        r = _rss_bytes()
        if r is not None:
            self.peak = r if self.peak is None else max(self.peak, r)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._sample()

    def __enter__(self) -> RssSampler:
        self.start = _rss_bytes()
        self._sample()
        self._thread = threading.Thread(target=self._loop, name="rss-sampler", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._sample()

    @property
    def increase(self) -> int | None:
        """Peak minus start (bytes), or None where RSS cannot be read."""
        return None if self.start is None or self.peak is None else self.peak - self.start


@dataclass(frozen=True)
class ModeRun:
    """One registration mode on one case.

    Attributes:
        mode: ``full``, ``icp_only`` or ``rgb_only``.
        ok: False when the registration or its scoring raised.
        error: ``"<ExceptionType>: message"`` when it failed.
        seconds: Wall time of the registration call (s), including anatomy and guidance.
        timings: The registration's own seconds per stage, plus ``scoring``.
        rss_start, rss_peak: This process's RSS (bytes) before and at the peak during the call.
        posture: Posture the registration estimated.
        torso_tilt, torso_spin: Thorax frame errors (rad).
        torso_surface: Mean symmetric surface distance between the fitted and the true torso (m).
        scores: One per scored plane that the registration offered.
        missing_planes: Scored planes the registration did not offer.
        warnings: The registration's warnings.
    """

    mode: str
    ok: bool
    error: str | None = None
    seconds: float = float("nan")
    timings: dict[str, float] = field(default_factory=dict)
    rss_start: int | None = None
    rss_peak: int | None = None
    posture: str | None = None
    torso_tilt: float = float("nan")
    torso_spin: float = float("nan")
    torso_surface: float = float("nan")
    scores: tuple[PlaneScore, ...] = ()
    missing_planes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "ok": self.ok,
            "error": self.error,
            "seconds": self.seconds,
            "timings": dict(self.timings),
            "rss_start_bytes": self.rss_start,
            "rss_peak_bytes": self.rss_peak,
            "posture": self.posture,
            "torso_tilt_rad": self.torso_tilt,
            "torso_spin_rad": self.torso_spin,
            "torso_tilt_deg": float(np.rad2deg(self.torso_tilt)),
            "torso_spin_deg": float(np.rad2deg(self.torso_spin)),
            "torso_surface_mm": self.torso_surface * 1000.0,
            "scores": [s.to_json() for s in self.scores],
            "missing_planes": list(self.missing_planes),
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True)
class CaseRun:
    """One case: the simulation and every mode's registration.

    Attributes:
        spec: Which subject and posture.
        ok: False when the simulation or its ground truth (the rules on the true body) failed; every
            mode is then failed too, with the same message.
        error: ``"<ExceptionType>: message"`` of that failure.
        synth_seconds: Wall time of the simulation (s).
        subject: The simulated subject (its ``to_json``), when the simulation ran.
        modes: One :class:`ModeRun` per configured mode, in the config's order.
    """

    spec: CaseSpec
    ok: bool
    error: str | None
    synth_seconds: float
    subject: dict[str, Any] | None
    modes: tuple[ModeRun, ...]

    def mode(self, name: str) -> ModeRun | None:
        return next((m for m in self.modes if m.mode == name), None)

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.spec.id,
            "index": self.spec.index,
            "subject": self.spec.subject.label,
            "posture": self.spec.posture,
            "synth_seed": self.spec.subject.synth_seed,
            "ok": self.ok,
            "error": self.error,
            "synth_seconds": self.synth_seconds,
            "simulated_subject": self.subject,
            "modes": [m.to_json() for m in self.modes],
        }


@dataclass(frozen=True)
class CohortRun:
    """A whole benchmark run (SIMULATION).

    Attributes:
        config: What was run.
        subjects: The cohort.
        cases: One per subject × posture, in order; failed ones included.
        wall_seconds: Duration of the run (s).
        peak_rss: This process's peak RSS at the end of the run (bytes).
        load_average: The machine's 1-minute load average at the start and the end (other work
            running beside the benchmark slows its timings).
        torch_threads: torch's intra-op threads during the run.
    """

    config: BenchConfig
    subjects: tuple[CohortSubject, ...]
    cases: tuple[CaseRun, ...]
    wall_seconds: float
    peak_rss: int
    load_average: tuple[float, float] | None = None
    torch_threads: int | None = None


def _describe(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def _score_mode(
    spec: CaseSpec,
    config: BenchConfig,
    mode: str,
    result: RegistrationResult,
    surface: BodySurface,
    truth_targets: dict[str, ProbeTarget],
) -> tuple[tuple[PlaneScore, ...], tuple[str, ...]]:
    predicted = {t.plane: t for t in result.targets}
    n_thorax = result.skeleton.T_world_thorax[:3, 2]
    scores, missing = [], []
    for plane in config.scored_planes(spec.posture):
        if plane not in predicted or plane not in truth_targets:
            missing.append(plane)
            continue
        # One stream per (run, case, mode, plane): a plane's novice does not depend on what else ran.
        rng = np.random.default_rng([config.seed, spec.index, MODES.index(mode), PLANES.index(plane)])
        score = score_plane(surface, predicted[plane], truth_targets[plane], n_thorax, config.novice, rng)
        counted = tuple(m for m in METRICS if plane in config.metric_planes(spec.posture, m))
        scores.append(replace(score, counted_in=counted))
    return tuple(scores), tuple(missing)


def run_mode(
    spec: CaseSpec,
    config: BenchConfig,
    case: SyntheticCase,
    mode: str,
    surface: BodySurface,
    truth_skeleton: ThoracicSkeleton,
    truth_targets: dict[str, ProbeTarget],
    progress: ProgressCallback = no_progress,
) -> ModeRun:
    """Register ``case`` in ``mode`` and score it; any exception makes a failed :class:`ModeRun`."""
    reg_config = RegistrationConfig(mode=mode, priors=config.priors, guidance_preset="all", seed=config.seed)  # type: ignore[arg-type]
    sampler = RssSampler()
    t = time.perf_counter()
    try:
        with sampler:
            result = register(case.capture, reg_config, progress=progress)
        seconds = time.perf_counter() - t
    except Exception as e:  # noqa: BLE001 - a failing case is reported, never dropped
        return ModeRun(
            mode, False, _describe(e), time.perf_counter() - t, rss_start=sampler.start, rss_peak=sampler.peak
        )
    base: dict[str, Any] = {
        "seconds": seconds,
        "rss_start": sampler.start,
        "rss_peak": sampler.peak,
        "posture": result.posture,
        "warnings": tuple(result.warnings),
    }
    try:
        t = time.perf_counter()
        tilt, spin = torso_errors(result.skeleton, truth_skeleton)
        surface_distance = torso_surface_distance(result.body, case.scene.body)
        scores, missing = _score_mode(spec, config, mode, result, surface, truth_targets)
        timings = {**result.timings, "scoring": time.perf_counter() - t}
    except Exception as e:  # noqa: BLE001
        return ModeRun(mode, False, f"scoring failed: {_describe(e)}", timings=dict(result.timings), **base)
    return ModeRun(
        mode,
        True,
        None,
        timings=timings,
        torso_tilt=tilt,
        torso_spin=spin,
        torso_surface=surface_distance,
        scores=scores,
        missing_planes=missing,
        **base,
    )


@contextmanager
def torch_threads(n: int | None) -> Iterator[int]:
    """Run the block with ``n`` torch intra-op threads (None: unchanged); yields the count in use."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


def run_case(spec: CaseSpec, config: BenchConfig, progress: ProgressCallback = no_progress) -> CaseRun:
    """Simulate one case and run every configured mode on it (with ``config.torch_threads``).

    ``progress(stage, fraction)`` gets stages ``synth`` and each mode name, with the fraction of this case.
    """
    with torch_threads(config.torch_threads):
        return _run_case(spec, config, progress)


def _run_case(spec: CaseSpec, config: BenchConfig, progress: ProgressCallback) -> CaseRun:
    n = 1 + len(config.modes)
    t = time.perf_counter()
    stage = "simulation failed"
    try:
        progress("synth", 0.0)
        case = synthesize(
            config.synth_config(spec.posture, spec.subject.synth_seed), progress=lambda s, f: progress("synth", f / n)
        )
        synth_seconds = time.perf_counter() - t
        stage = "ground truth failed (skeleton and targets of the true body)"
        truth_skeleton, truth = case.ground_truth_guidance(preset="all")
        truth_targets = {x.plane: x for x in truth}
        surface = body_surface(case.scene.body)
    except Exception as e:  # noqa: BLE001 - a failing case is reported, never dropped
        message = f"{stage}: {_describe(e)}"
        modes = tuple(ModeRun(m, False, message) for m in config.modes)
        return CaseRun(spec, False, message, time.perf_counter() - t, None, modes)
    runs = []
    for i, mode in enumerate(config.modes):

        def mode_progress(stage: str, fraction: float, i: int = i) -> None:
            progress(config.modes[i], (1 + i + fraction) / n)

        runs.append(
            run_mode(
                spec,
                config,
                case,
                mode,
                surface,
                truth_skeleton,
                truth_targets,
                progress=mode_progress,
            )
        )
    progress("done", 1.0)
    return CaseRun(spec, True, None, synth_seconds, case.subject.to_json(), tuple(runs))


def run_cohort(
    config: BenchConfig,
    progress: ProgressCallback | None = None,
    on_case: Callable[[CaseRun], None] | None = None,
) -> CohortRun:
    """Run the whole benchmark.

    Args:
        config: What to run.
        progress: ``progress(stage, fraction)`` over the whole run; ``stage`` names the case and step,
            e.g. ``"3/20 S02-supine · full"``.
        on_case: Called with each finished case (failed ones too).
    """
    report = progress or no_progress
    load0 = _load()
    t = time.perf_counter()
    with torch_threads(config.torch_threads) as used_threads:
        report("cohort", 0.0)
        subjects = define_cohort(config)
        specs = cohort_cases(config, subjects)
        cases = []
        for k, spec in enumerate(specs):
            label = f"{k + 1}/{len(specs)} {spec.id}"

            def case_progress(stage: str, fraction: float, k: int = k, label: str = label) -> None:
                report(f"{label} · {stage}", (k + fraction) / len(specs))

            run = run_case(spec, config, case_progress)
            cases.append(run)
            if on_case is not None:
                on_case(run)
        report("done", 1.0)
    load1 = _load()
    load = None if load0 is None or load1 is None else (load0, load1)
    return CohortRun(config, subjects, tuple(cases), time.perf_counter() - t, peak_rss_bytes(), load, used_threads)


def _load() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return None


__all__ = [
    "BMI_BANDS",
    "CaseRun",
    "CaseSpec",
    "CohortRun",
    "CohortSubject",
    "ModeRun",
    "RssSampler",
    "bmi_band",
    "cohort_cases",
    "define_cohort",
    "peak_rss_bytes",
    "run_case",
    "run_cohort",
    "run_mode",
    "subject_of",
    "torch_threads",
]
