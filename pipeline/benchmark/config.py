"""What a benchmark run measures: the cohort, the simulator's error levels, the novice, the planes.

Everything is in metres and radians (degrees only in the report). One
:class:`BenchConfig` and its seed define the whole run: the cohort, every
capture, every registration and every simulated novice, so the same config
gives the same report figures (runtimes and memory aside).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from pipeline.errors import PipgError
from pipeline.guidance import PLANES, planes_for
from pipeline.registration import MODES
from pipeline.spec import PRIORS
from pipeline.synthetic.generate import PRESETS, SynthConfig, preset

#: Postures the benchmark can simulate (docs/conventions.md).
BENCH_POSTURES: tuple[str, ...] = ("supine", "left_lateral", "right_lateral")

#: The planes the paper measured per posture (Experiments, "a. Depth and surface reconstruction
#: error"): PLAX, PSAX, SC4C, right/left anterior lung (R/L-ANT, read as the upper BLUE points) and
#: the right/left costophrenic angles (R/L-CPA) supine; in left lateral decubitus "the apical
#: four-chamber and left costophrenic views were omitted". The paper has no right lateral posture:
#: its costophrenic omission is mirrored there, as in the guidance's ``paper`` preset.
_PAPER_SUPINE: tuple[str, ...] = (
    "plax",
    "psax",
    "sc4c",
    "lung_r_ant_upper",
    "lung_l_ant_upper",
    "lung_r_cpa",
    "lung_l_cpa",
)
PAPER_PLANES: dict[str, tuple[str, ...]] = {
    "supine": _PAPER_SUPINE,
    "left_lateral": tuple(p for p in _PAPER_SUPINE if p not in ("a4c", "lung_l_cpa")),
    "right_lateral": tuple(p for p in _PAPER_SUPINE if p != "lung_r_cpa"),
}
#: The paper's anatomy and utility planes (Experiments, "b. Anatomy alignment error"): the upper and
#: lower sternum and the point of maximal impulse, "the proximal starting points for SSN, SC4C, and
#: A4C", in each posture where the guidance's ``paper`` preset offers them (no A4C in left lateral).
_PAPER_ANATOMY: tuple[str, ...] = ("sc4c", "a4c", "ssn")
PAPER_ANATOMY_PLANES: dict[str, tuple[str, ...]] = {
    posture: tuple(p for p in planes_for(posture, "paper") if p in _PAPER_ANATOMY) for posture in BENCH_POSTURES
}
#: Plane sets: ``paper`` (each metric on the planes the paper measured it on, above) or ``all``
#: (every metric on every plane the guidance offers in that posture).
PLANE_SETS: tuple[str, ...] = ("paper", "all")
#: The per-plane errors of Table 1.
METRICS: tuple[str, ...] = ("e_depth", "e_anatomy", "e_utility")


#: How the simulated novice moves the probe onto the skin (see :class:`NoviceConfig`).
PUSH_DIRECTIONS: tuple[str, ...] = ("normal", "beam")


class BenchError(PipgError, ValueError):
    """A benchmark configuration or report request is invalid (the message says which option)."""


@dataclass(frozen=True)
class NoviceConfig:
    """The simulated novice who follows the overlay (the paper's p_guided).

    The novice aligns the probe with the predicted pose, pushes it along the predicted beam until
    it touches the real skin (with the nominal contact pressure), then misses the overlay by a
    random compliance error: a tangential slip along the skin and a small rotation.

    Attributes:
        position_sd: SD (m) of the slip along each of the two skin-tangent directions.
        tilt_sd: SD (rad) of the beam's tilt away from the predicted beam.
        spin_sd: SD (rad) of the rotation about the beam.
        press_depth: How far (m) the probe face sinks along its beam into the skin at "slight
            pressure": the same nominal depth by which the placement pushes its predicted poses
            into the predicted skin (place_probes' ``contact_offset``), so the predicted skin point
            is the predicted probe position less ``press_depth`` along the beam.
        push: The line along which the novice moves the probe onto the skin: ``normal`` (toward the
            body along the predicted skin normal, keeping the probe's orientation) or ``beam``
            (along the predicted beam). They agree where the beam is normal to the skin; for a
            strongly tilted beam (SC4C lies ~75° from the normal) a push along the beam slides
            along the skin and multiplies a depth error by 1/cos(tilt).
    """

    position_sd: float = 0.010
    tilt_sd: float = float(np.deg2rad(5.0))
    spin_sd: float = float(np.deg2rad(5.0))
    press_depth: float = 0.003
    push: str = "beam"

    def __post_init__(self) -> None:
        if self.push not in PUSH_DIRECTIONS:
            raise BenchError(f"novice push must be one of {', '.join(PUSH_DIRECTIONS)}, got {self.push!r}")
        for name in ("position_sd", "tilt_sd", "spin_sd", "press_depth"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise BenchError(f"novice {name} must be a finite non-negative number, got {v!r}")
        if self.position_sd > 0.1:
            raise BenchError(f"novice position_sd is in metres and must be at most 0.1, got {self.position_sd}")
        if self.press_depth > 0.02:
            raise BenchError(f"novice press_depth is in metres and must be at most 0.02, got {self.press_depth}")


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run.

    Attributes:
        n_subjects: Synthetic subjects; each is simulated in every posture of ``postures``.
        postures: Postures per subject.
        seed: The run's seed: it picks the subjects and seeds every capture and novice.
        synth_preset: Simulator preset (``default``: paper-like capture; ``small``: fast).
        depth_noise_scale: Factor on the ToF noise model σ(z) = base + quadratic·z² (1: the
            simulator's default sensor; 0: noiseless).
        prior_bias_mean: Mean depth bias (m) of the simulated mesh-recovery priors along each
            optical axis; None keeps the simulator's default.
        prior_bias_sd: Per-view spread (m) of that bias; None keeps the default.
        modes: Registration configurations to run (the paper's Table 2: full, icp_only, rgb_only).
        priors: The registration's prior provider (``auto``: the simulated mesh-recovery priors;
            ``pointcloud``: the prior-free start, ignoring them).
        planes: ``paper`` (each metric on the planes the paper measured it on, per posture) or ``all``.
        novice: The simulated novice's compliance error.
        stratify: Pick subjects so that the cohort alternates sex and cycles through BMI bands
            (lean < 22, 22–27, ≥ 27 kg/m²) instead of taking the first draws.
        torch_threads: torch's intra-op threads during the run (None: torch's default, one per
            core). One by default: floating-point reductions then run in the same order on any
            machine, so a seed gives the same figures everywhere, and on a machine shared with
            other work one thread is many times faster than one per core (OpenMP threads wait on
            each other); on an idle 2-core machine it costs ~10 % of the registration's runtime.
    """

    n_subjects: int = 10
    postures: tuple[str, ...] = ("supine", "left_lateral")
    seed: int = 0
    synth_preset: str = "default"
    depth_noise_scale: float = 1.0
    prior_bias_mean: float | None = None
    prior_bias_sd: float | None = None
    modes: tuple[str, ...] = MODES
    priors: str = "auto"
    planes: str = "paper"
    novice: NoviceConfig = field(default_factory=NoviceConfig)
    stratify: bool = True
    torch_threads: int | None = 1

    def __post_init__(self) -> None:
        if not isinstance(self.n_subjects, int) or self.n_subjects < 1:
            raise BenchError(f"the cohort needs at least one subject, got n_subjects={self.n_subjects!r}")
        object.__setattr__(self, "postures", tuple(self.postures))
        object.__setattr__(self, "modes", tuple(self.modes))
        if not self.postures:
            raise BenchError("name at least one posture")
        bad = [p for p in self.postures if p not in BENCH_POSTURES]
        if bad or len(set(self.postures)) != len(self.postures):
            raise BenchError(
                f"postures must be distinct names from {', '.join(BENCH_POSTURES)}, got {list(self.postures)}"
            )
        if not self.modes:
            raise BenchError("name at least one registration mode")
        if self.priors not in PRIORS:
            raise BenchError(f"priors must be {', '.join(PRIORS[:-1])} or {PRIORS[-1]}, got {self.priors!r}")
        if self.priors == "pointcloud" and "rgb_only" in self.modes:
            raise BenchError("rgb_only fits RGB priors alone; with priors pointcloud run --modes full (or icp_only)")
        bad = [m for m in self.modes if m not in MODES]
        if bad or len(set(self.modes)) != len(self.modes):
            raise BenchError(f"modes must be distinct names from {', '.join(MODES)}, got {list(self.modes)}")
        if self.synth_preset not in PRESETS:
            raise BenchError(f"unknown simulator preset {self.synth_preset!r}; choose one of {', '.join(PRESETS)}")
        if self.planes not in PLANE_SETS:
            raise BenchError(f"planes must be one of {', '.join(PLANE_SETS)}, got {self.planes!r}")
        if not (np.isfinite(self.depth_noise_scale) and 0.0 <= self.depth_noise_scale <= 100.0):
            raise BenchError(f"depth_noise_scale must be within [0, 100], got {self.depth_noise_scale!r}")
        for name in ("prior_bias_mean", "prior_bias_sd"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and abs(v) <= 5.0):
                raise BenchError(f"{name} is in metres and must be within ±5, got {v!r}")
        if self.prior_bias_sd is not None and self.prior_bias_sd < 0:
            raise BenchError(f"prior_bias_sd must be non-negative, got {self.prior_bias_sd!r}")
        if self.torch_threads is not None and (
            not isinstance(self.torch_threads, int) or not 1 <= self.torch_threads <= 256
        ):
            raise BenchError(f"torch_threads must be a positive integer, got {self.torch_threads!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise BenchError(f"seed must be a non-negative integer, got {self.seed!r}")

    def synth_config(self, posture: str, seed: int) -> SynthConfig:
        """The simulator configuration of one capture: the preset with this run's noise and bias."""
        base = preset(self.synth_preset, posture=posture, seed=seed)
        depth = replace(
            base.depth,
            noise_base=base.depth.noise_base * self.depth_noise_scale,
            noise_quadratic=base.depth.noise_quadratic * self.depth_noise_scale,
        )
        hmr = base.hmr
        if self.prior_bias_mean is not None:
            hmr = replace(hmr, depth_bias_mean=float(self.prior_bias_mean))
        if self.prior_bias_sd is not None:
            hmr = replace(hmr, depth_bias_sd=float(self.prior_bias_sd))
        return replace(base, depth=depth, hmr=hmr)

    def metric_planes(self, posture: str, metric: str) -> tuple[str, ...]:
        """The planes whose ``metric`` (one of :data:`METRICS`) counts in ``posture``'s tables."""
        if metric not in METRICS:
            raise BenchError(f"unknown metric {metric!r}; choose one of {', '.join(METRICS)}")
        if self.planes == "all":
            return planes_for(posture, "all")
        return PAPER_PLANES[posture] if metric == "e_depth" else PAPER_ANATOMY_PLANES[posture]

    def scored_planes(self, posture: str) -> tuple[str, ...]:
        """The planes scored in ``posture`` (for any metric), in the conventions' order."""
        wanted = {p for m in METRICS for p in self.metric_planes(posture, m)}
        return tuple(p for p in PLANES if p in wanted)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["postures"], d["modes"] = list(self.postures), list(self.modes)
        return d


__all__ = [
    "BENCH_POSTURES",
    "BenchConfig",
    "BenchError",
    "METRICS",
    "NoviceConfig",
    "PAPER_ANATOMY_PLANES",
    "PAPER_PLANES",
    "PLANE_SETS",
    "PUSH_DIRECTIONS",
]
