"""From a cohort run to the paper's tables, the runtime and memory figures and the targets.

Everything here is computed from the run's per-plane scores; nothing is typed in except the
paper's published values (:mod:`pipeline.benchmark.paper`) and the targets' thresholds
(:data:`TARGETS`). Summary figures are in report units: millimetres, degrees, seconds, GiB. Means
and SDs exclude failed runs, which are counted separately (:attr:`Summary.failures`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.benchmark.cohort import CohortRun, ModeRun
from pipeline.benchmark.config import METRICS
from pipeline.benchmark.metrics import CONTACT_METHODS, PlaneScore
from pipeline.benchmark.paper import PAPER_MODE_LABELS, PAPER_TABLE1, PAPER_TABLE2, PAPER_TORSO
from pipeline.jsonsafe import json_safe

POSTURE_LABELS: dict[str, str] = {
    "supine": "Supine position",
    "left_lateral": "Left lateral decubitus",
    "right_lateral": "Right lateral decubitus",
}
GIB = 1024**3


@dataclass(frozen=True)
class Stat:
    """Distribution of one figure: n, mean, SD (sample, ddof = 1; NaN for n < 2), median, min, max."""

    n: int
    mean: float
    sd: float
    median: float
    min: float
    max: float

    @staticmethod
    def of(values: Iterable[float]) -> Stat:
        v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
        if not len(v):
            nan = float("nan")
            return Stat(0, nan, nan, nan, nan, nan)
        sd = float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")
        return Stat(len(v), float(v.mean()), sd, float(np.median(v)), float(v.min()), float(v.max()))

    def to_json(self) -> dict[str, float | int | None]:
        return json_safe(self.__dict__)


@dataclass(frozen=True)
class Row:
    """One table row: its key (e.g. ``supine``), label, our figures and the paper's (mean, SD)."""

    key: str
    label: str
    ours: dict[str, Stat]
    paper: dict[str, tuple[float, float]]

    def to_json(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "label": self.label,
            "ours": {k: s.to_json() for k, s in self.ours.items()},
            "paper": {k: {"mean": m, "sd": sd} for k, (m, sd) in self.paper.items()},
        }


@dataclass(frozen=True)
class Target:
    """A target the benchmark checks: measured value against a threshold (``passed`` None: not measured)."""

    name: str
    measured: float | None
    threshold: str
    unit: str
    passed: bool | None
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Summary:
    """Everything the report prints.

    Attributes:
        table1_mode: The mode Table 1 reports (``full`` when it ran).
        table1: Rows per posture, subject-level mean, all (e_depth, e_anatomy, e_utility in mm).
        torso: ``tilt`` and ``spin`` rows (degrees) of Table 1's mode, per posture and all.
        table2: One row per mode (e_depth, e_anatomy, e_utility in mm; tilt, spin in degrees).
        runtime: Per mode: wall seconds of the registration and per-stage seconds (Stat each);
            ``synth``: the simulation's seconds.
        memory: Peak RSS of the process and per-mode RSS figures (GiB).
        targets: The issue's targets with pass/fail.
        failures: ``[{"case", "mode", "error"}]`` of every failed run.
        counts: Cases, failed cases, runs per mode, failed runs per mode, scored planes, missing
            planes, contact methods.
        per_subject, per_plane: Table 1's mode's values grouped for the box plots (mm).
    """

    table1_mode: str | None
    table1: tuple[Row, ...]
    torso: tuple[Row, ...]
    table2: tuple[Row, ...]
    runtime: dict[str, Any]
    memory: dict[str, Any]
    targets: tuple[Target, ...]
    failures: tuple[dict[str, str], ...]
    counts: dict[str, Any]
    per_subject: dict[str, dict[str, list[float]]]
    per_plane: dict[str, dict[str, list[float]]]
    per_mode: dict[str, dict[str, list[float]]]

    def to_json(self) -> dict[str, Any]:
        return {
            "units": {"e_*": "mm", "tilt/spin": "degrees", "runtime": "s", "memory": "GiB"},
            "table1_mode": self.table1_mode,
            "table1": [r.to_json() for r in self.table1],
            "torso": [r.to_json() for r in self.torso],
            "table2": [r.to_json() for r in self.table2],
            "runtime": self.runtime,
            "memory": self.memory,
            "targets": [t.to_json() for t in self.targets],
            "failures": list(self.failures),
            "counts": self.counts,
            "per_subject": self.per_subject,
            "per_plane": self.per_plane,
            "per_mode": self.per_mode,
        }


def _mm(scores: Sequence[PlaneScore], metric: str) -> list[float]:
    """``metric`` in mm of the scores that count toward it (see :attr:`PlaneScore.counted_in`)."""
    return [1000.0 * getattr(s, metric) for s in scores if metric in s.counted_in]


def _runs(run: CohortRun, mode: str, posture: str | None = None) -> list[tuple[str, ModeRun]]:
    """(subject label, run) of every successful run of ``mode`` (in ``posture``)."""
    out = []
    for c in run.cases:
        m = c.mode(mode)
        if m is not None and m.ok and (posture is None or c.spec.posture == posture):
            out.append((c.spec.subject.label, m))
    return out


def _scores(runs: Sequence[tuple[str, ModeRun]]) -> list[PlaneScore]:
    return [s for _, m in runs for s in m.scores]


def _metric_row(key: str, label: str, scores: Sequence[PlaneScore], paper: dict[str, tuple[float, float]]) -> Row:
    return Row(key, label, {m: Stat.of(_mm(scores, m)) for m in METRICS}, paper)


def _table1(run: CohortRun, mode: str) -> tuple[tuple[Row, ...], tuple[Row, ...]]:
    rows = []
    for p in run.config.postures:
        rows.append(_metric_row(p, POSTURE_LABELS[p], _scores(_runs(run, mode, p)), PAPER_TABLE1.get(p, {})))
    by_subject: dict[str, list[PlaneScore]] = {}
    for label, m in _runs(run, mode):
        by_subject.setdefault(label, []).extend(m.scores)
    subject_means = {
        metric: Stat.of(float(np.mean(mm)) for v in by_subject.values() if (mm := _mm(v, metric))) for metric in METRICS
    }
    rows.append(Row("subject_mean", "Subject-level mean", subject_means, PAPER_TABLE1["subject_mean"]))
    rows.append(_metric_row("all", "All positional errors", _scores(_runs(run, mode)), PAPER_TABLE1["all"]))

    torso = []
    for key, attr in (("tilt", "torso_tilt"), ("spin", "torso_spin")):
        ours = {"all": Stat.of(np.rad2deg(getattr(m, attr)) for _, m in _runs(run, mode))}
        for p in run.config.postures:
            ours[p] = Stat.of(np.rad2deg(getattr(m, attr)) for _, m in _runs(run, mode, p))
        torso.append(Row(key, f"All {key} errors e_{key}", ours, {"all": PAPER_TORSO[key]}))
    return tuple(rows), tuple(torso)


def _table2(run: CohortRun) -> tuple[Row, ...]:
    rows = []
    for mode in ("rgb_only", "icp_only", "full"):
        if mode not in run.config.modes:
            continue
        runs = _runs(run, mode)
        scores = _scores(runs)
        ours = {m: Stat.of(_mm(scores, m)) for m in METRICS}
        ours["tilt"] = Stat.of(np.rad2deg(m.torso_tilt) for _, m in runs)
        ours["spin"] = Stat.of(np.rad2deg(m.torso_spin) for _, m in runs)
        ours["surface"] = Stat.of(m.torso_surface * 1000.0 for _, m in runs)
        rows.append(Row(mode, PAPER_MODE_LABELS[mode], ours, PAPER_TABLE2[mode]))
    return tuple(rows)


def _runtime(run: CohortRun) -> dict[str, Any]:
    out: dict[str, Any] = {"synth_seconds": Stat.of(c.synth_seconds for c in run.cases if c.ok).to_json()}
    out["wall_seconds"] = run.wall_seconds
    for mode in run.config.modes:
        runs = [m for _, m in _runs(run, mode)]
        stages = list(dict.fromkeys(k for m in runs for k in m.timings))  # in running order
        out[mode] = {
            "registration_seconds": Stat.of(m.seconds for m in runs).to_json(),
            "stages": {k: Stat.of(m.timings[k] for m in runs if k in m.timings).to_json() for k in stages},
        }
    return out


def _memory(run: CohortRun) -> dict[str, Any]:
    out: dict[str, Any] = {"peak_rss_gib": run.peak_rss / GIB}
    for mode in run.config.modes:
        rss = [(m.rss_peak, m.rss_start) for c in run.cases if (m := c.mode(mode)) is not None]
        peaks = [peak for peak, _ in rss if peak is not None]
        inc = [(peak - start) / GIB for peak, start in rss if peak is not None and start is not None]
        out[mode] = {
            "rss_peak_gib": Stat.of(peak / GIB for peak in peaks).to_json(),
            "rss_increase_gib": Stat.of(inc).to_json(),
        }
    return out


def _target(name: str, value: float | None, limit: float, unit: str, note: str = "") -> Target:
    if value is None or not np.isfinite(value):
        return Target(name, None, f"≤ {limit:g} {unit}", unit, None, note or "not measured (no successful run)")
    return Target(name, float(value), f"≤ {limit:g} {unit}", unit, bool(value <= limit), note)


def _targets(run: CohortRun, table2: tuple[Row, ...], failures: int) -> tuple[Target, ...]:
    full = [m for _, m in _runs(run, "full")] if "full" in run.config.modes else []
    full_scores = _scores(_runs(run, "full"))

    def mean(xs: Sequence[float]) -> float | None:
        return float(np.mean(xs)) if len(xs) else None

    excluded = f"{failures} failed run(s) excluded" if failures else ""
    load = f"; load average {run.load_average[0]:.1f} → {run.load_average[1]:.1f}" if run.load_average else ""
    load += f"; torch threads {run.torch_threads}" if run.torch_threads else ""
    out = [
        _target(
            "Full registration median runtime",
            float(np.median([m.seconds for m in full])) if full else None,
            5.0,
            "s",
            f"wall time of register() (registration, anatomy, guidance) on this machine{load}",
        ),
        _target("Peak memory (process RSS)", run.peak_rss / GIB, 2.0, "GiB", "whole benchmark process"),
        _target(
            "e_depth mean (full)", mean(_mm(full_scores, "e_depth")), 10.0, "mm", f"paper 15.0 mm. {excluded}".strip()
        ),
        _target(
            "e_anatomy mean from registration alone (full)", mean(_mm(full_scores, "e_anatomy")), 15.0, "mm", excluded
        ),
        _target("Torso tilt mean (full)", mean([np.rad2deg(m.torso_tilt) for m in full]), 5.0, "°", "paper 8.79°"),
        _target("Torso spin mean (full)", mean([np.rad2deg(m.torso_spin) for m in full]), 4.0, "°", "paper 5.65°"),
    ]
    out.append(
        _target(
            "Torso surface distance mean (full)",
            mean([m.torso_surface * 1000.0 for m in full]),
            10.0,
            "mm",
            "mean symmetric distance between the fitted and the true torso (registration issue's target)",
        )
    )
    for metric, label in (("e_depth", "e_depth"), ("surface", "torso surface distance")):
        by_mode = {r.key: r.ours[metric].mean for r in table2}
        name = f"Ablation ordering of {label} mean"
        if all(m in by_mode and np.isfinite(by_mode[m]) for m in ("full", "icp_only", "rgb_only")):
            ok = by_mode["full"] < by_mode["icp_only"] < by_mode["rgb_only"]
            measured = f"{by_mode['full']:.1f} / {by_mode['icp_only']:.1f} / {by_mode['rgb_only']:.1f} mm"
            out.append(Target(name, None, "full < icp_only < rgb_only", "mm", ok, measured))
        else:
            out.append(Target(name, None, "full < icp_only < rgb_only", "mm", None, "needs all three modes"))
    out.append(Target("Every case and run completed", float(failures), "0 failed runs", "runs", failures == 0))
    return tuple(out)


def summarize(run: CohortRun) -> Summary:
    """The report's figures for ``run``."""
    failures = []
    for c in run.cases:
        for m in c.modes:
            if not m.ok:
                failures.append({"case": c.spec.id, "mode": m.mode, "error": m.error or ""})
    table1_mode = "full" if "full" in run.config.modes else (run.config.modes[0] if run.config.modes else None)
    table1, torso = _table1(run, table1_mode) if table1_mode else ((), ())
    table2 = _table2(run)

    counts: dict[str, Any] = {
        "cases": len(run.cases),
        "failed_cases": sum(not c.ok for c in run.cases),
        "runs": {mode: sum(c.mode(mode) is not None for c in run.cases) for mode in run.config.modes},
        "failed_runs": {
            mode: sum(not mr.ok for c in run.cases if (mr := c.mode(mode)) is not None) for mode in run.config.modes
        },
        "scored_planes": {mode: len(_scores(_runs(run, mode))) for mode in run.config.modes},
        "missing_planes": {mode: sum(len(m.missing_planes) for _, m in _runs(run, mode)) for mode in run.config.modes},
        "contact_methods": {
            mode: {k: Counter(s.contact for s in _scores(_runs(run, mode))).get(k, 0) for k in CONTACT_METHODS}
            for mode in run.config.modes
        },
        "posture_misestimated": {
            mode: sum(mr.posture != c.spec.posture for c in run.cases if (mr := c.mode(mode)) is not None and mr.ok)
            for mode in run.config.modes
        },
    }
    per_subject: dict[str, dict[str, list[float]]] = {}
    per_plane: dict[str, dict[str, list[float]]] = {}
    if table1_mode:
        for label, m in _runs(run, table1_mode):
            for s in m.scores:
                for metric in s.counted_in:
                    per_subject.setdefault(metric, {}).setdefault(label, []).append(1000.0 * getattr(s, metric))
                    per_plane.setdefault(metric, {}).setdefault(s.plane, []).append(1000.0 * getattr(s, metric))
    per_mode = {
        metric: {mode: _mm(_scores(_runs(run, mode)), metric) for mode in run.config.modes} for metric in METRICS
    }
    return Summary(
        table1_mode=table1_mode,
        table1=table1,
        torso=torso,
        table2=table2,
        runtime=_runtime(run),
        memory=_memory(run),
        targets=_targets(run, table2, len(failures)),
        failures=tuple(failures),
        counts=counts,
        per_subject=per_subject,
        per_plane=per_plane,
        per_mode=per_mode,
    )


__all__ = ["METRICS", "POSTURE_LABELS", "Row", "Stat", "Summary", "Target", "summarize"]
