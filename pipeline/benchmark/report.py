"""Writing a benchmark report: ``report.md``, ``report.json`` and box plots as PNG.

The report states that everything is a SIMULATION, what the metrics measure, the machine, the
versions, the configuration and the command; each table prints the paper's published values
beside ours. Figures use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.benchmark.cohort import CohortRun
from pipeline.benchmark.config import BenchError
from pipeline.benchmark.paper import PAPER_TABLE1, PAPER_TABLE2
from pipeline.benchmark.summary import GIB, METRICS, Row, Stat, Summary, summarize
from pipeline.jsonsafe import json_safe

REPORT_FORMAT = "pipg-bench"
REPORT_VERSION = 1
NOTICE = (
    "SIMULATION: every figure below is measured in this run on a synthetic cohort (pipg synth: "
    "synthetic patients, simulated headset capture, simulated mesh-recovery priors), not on patients."
)
ANATOMY_NOTE = (
    "e_anatomy's ground truth is the same scan-plane rules applied to the ground-truth body and its "
    "skeleton, so it isolates the error the registration causes. The paper's e_anatomy is measured "
    "against palpated landmarks and also contains the disagreement between the rules and palpation "
    "(and between palpating operators), which this simulation cannot have: expect ours to be smaller."
)
#: Files a report consists of (the CLI refuses to overwrite them unless asked).
REPORT_FILES: tuple[str, ...] = (
    "report.md",
    "report.json",
    "boxplot_subjects.png",
    "boxplot_planes.png",
    "boxplot_modes.png",
)
_METRIC_LABELS = {"e_depth": "e_depth (mm)", "e_anatomy": "e_anatomy (mm)", "e_utility": "e_utility (mm)"}


@dataclass(frozen=True)
class ReportFiles:
    """Paths of a written report."""

    directory: Path
    markdown: Path
    json: Path
    figures: tuple[Path, ...]


def check_output_dir(out: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """``out`` as a Path, after checking a report may be written there.

    Raises:
        BenchError: when ``out`` is a file, or a non-empty directory and ``overwrite`` is False.
    """
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise BenchError(f"{path} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise BenchError(f"{path} already exists and is not empty (pass --overwrite to replace the report there)")
    return path


def _read(path: str) -> str:
    try:
        with open(path) as f:
            return f.read()
    except OSError:
        return ""


def environment() -> dict[str, Any]:
    """The machine and the versions the figures were measured with."""
    cpuinfo = _read("/proc/cpuinfo")
    model = next(
        (ln.split(":", 1)[1].strip() for ln in cpuinfo.splitlines() if ln.startswith("model name")),
        platform.processor(),
    )
    mem = next((ln for ln in _read("/proc/meminfo").splitlines() if ln.startswith("MemTotal")), "")
    ram_gib = int(mem.split()[1]) / 1024**2 if mem else None
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for pkg in ("pipg", "torch", "numpy", "scipy", "anny", "trimesh", "embreex", "matplotlib"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        import torch

        threads = torch.get_num_threads()
    except ImportError:  # pragma: no cover - torch is a dependency
        threads = None
    return {
        "cpu_model": model or None,
        "cpu_count": os.cpu_count(),
        "cpus_available": affinity,
        "torch_default_threads": threads,
        "ram_gib": ram_gib,
        "platform": platform.platform(),
        "versions": versions,
    }


def report_json(run: CohortRun, summary: Summary, context: Mapping[str, Any]) -> dict[str, Any]:
    """The ``report.json`` document (per-plane values in metres and radians, the summary in mm and degrees)."""
    return json_safe(
        {
            "format": REPORT_FORMAT,
            "version": REPORT_VERSION,
            "notice": NOTICE,
            "anatomy_note": ANATOMY_NOTE,
            **context,
            "config": run.config.to_json(),
            "wall_seconds": run.wall_seconds,
            "peak_rss_bytes": run.peak_rss,
            "load_average_1min": list(run.load_average) if run.load_average else None,
            "torch_threads": run.torch_threads,
            "cohort": [s.to_json() for s in run.subjects],
            "summary": summary.to_json(),
            "cases": [c.to_json() for c in run.cases],
        }
    )


# --- Markdown -----------------------------------------------------------------------------------


def fmt(stat: Stat, digits: int = 1) -> str:
    """``mean ± SD`` (``mean (n=1)`` for one value, ``—`` for none)."""
    if stat.n == 0:
        return "—"
    if stat.n == 1:
        return f"{stat.mean:.{digits}f} (n=1)"
    return f"{stat.mean:.{digits}f} ± {stat.sd:.{digits}f}"


def _paper(p: tuple[float, float] | None, digits: int = 1) -> str:
    return "—" if p is None else f"{p[0]:.{digits}f} ± {p[1]:.{digits}f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _counts(row: Row) -> str:
    """How many values the row's e_depth and e_anatomy means average (they count on different planes)."""
    n_depth, n_anatomy = row.ours["e_depth"].n, row.ours["e_anatomy"].n
    return str(n_depth) if n_depth == n_anatomy else f"{n_depth} / {n_anatomy}"


def table1_markdown(summary: Summary) -> str:
    """The paper's Table 1 with ours beside it (mm and degrees)."""
    header = ["Metrics", "n (e_depth / e_anatomy)", "e_depth", "paper", "e_anatomy", "paper", "e_utility", "paper"]
    rows = []
    for r in summary.table1:
        unit = "subjects" if r.key == "subject_mean" else "poses"
        cells = [f"{r.label} e_pos", f"{_counts(r)} {unit}"]
        for m in METRICS:
            cells += [fmt(r.ours[m]), _paper(r.paper.get(m))]
        rows.append(cells)
    for r in summary.torso:
        s = r.ours["all"]
        rows.append([f"{r.label} (°)", f"{s.n} cases", "—", "—", fmt(s, 2), _paper(r.paper.get("all"), 2), "—", "—"])
    return _table(header, rows)


def table2_markdown(summary: Summary) -> str:
    """The paper's Table 2 (ablation) with ours beside it, plus e_utility and torso angles."""
    header = [
        "Metrics e_pos",
        "n (e_depth / e_anatomy)",
        "Depth & surface",
        "paper",
        "Anatomy",
        "paper",
        "e_utility",
        "torso tilt (°)",
        "torso spin (°)",
        "torso surface",
    ]
    rows = []
    for r in summary.table2:
        rows.append(
            [
                r.label,
                _counts(r),
                fmt(r.ours["e_depth"]),
                _paper(r.paper.get("e_depth")),
                fmt(r.ours["e_anatomy"]),
                _paper(r.paper.get("e_anatomy")),
                fmt(r.ours["e_utility"]),
                fmt(r.ours["tilt"], 2),
                fmt(r.ours["spin"], 2),
                fmt(r.ours["surface"]),
            ]
        )
    return _table(header, rows)


def targets_markdown(summary: Summary) -> str:
    rows = []
    for t in summary.targets:
        measured = (
            "—" if t.measured is None else (f"{t.measured:.0f}" if t.unit == "runs" else f"{t.measured:.2f} {t.unit}")
        )
        if t.measured is None and t.note and t.passed is not None:
            measured = t.note
        verdict = {True: "**PASS**", False: "**FAIL**", None: "not measured"}[t.passed]
        note = "" if (t.measured is None and t.passed is not None) else t.note
        rows.append([t.name, measured, t.threshold, verdict, note])
    return _table(["Target", "Measured", "Threshold", "Result", "Note"], rows)


def _runtime_markdown(summary: Summary, modes: Sequence[str]) -> str:
    rt = summary.runtime
    stages = list(dict.fromkeys(k for m in modes for k in rt.get(m, {}).get("stages", {})))
    header = ["Stage (median s)", *modes]
    rows = []
    for k in stages:
        rows.append([k, *(_num(rt[m]["stages"].get(k, {}).get("median")) for m in modes)])
    rows.append(["**registration wall time, median**", *(_num(rt[m]["registration_seconds"]["median"]) for m in modes)])
    rows.append(["registration wall time, max", *(_num(rt[m]["registration_seconds"]["max"]) for m in modes)])
    return _table(header, rows)


def _num(x: Any, digits: int = 2) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _memory_markdown(summary: Summary, modes: Sequence[str]) -> str:
    mem = summary.memory
    rows = [
        [
            m,
            _num(mem[m]["rss_peak_gib"]["max"], 3),
            _num(mem[m]["rss_increase_gib"]["median"], 3),
            _num(mem[m]["rss_increase_gib"]["max"], 3),
        ]
        for m in modes
    ]
    return _table(
        [
            "Mode",
            "RSS peak during registration, max (GiB)",
            "RSS increase per registration, median (GiB)",
            "… max (GiB)",
        ],
        rows,
    )


def markdown(run: CohortRun, summary: Summary, context: Mapping[str, Any], figures: Sequence[str] = ()) -> str:
    """The whole ``report.md``."""
    cfg = run.config
    env = context.get("environment", {})
    counts = summary.counts
    nov = cfg.novice
    lines = [
        "# PIPG benchmark: the paper's Table 1 and Table 2 on a synthetic cohort",
        "",
        f"> **{NOTICE}**",
        "",
        f"- Date: {context.get('created', '')}",
        f"- Command: `{context.get('command', '')}`",
        f"- Cohort: {len(run.subjects)} subjects × {len(cfg.postures)} postures ({', '.join(cfg.postures)}) = "
        f"{counts['cases']} cases; modes {', '.join(cfg.modes)}; seed {cfg.seed}; "
        f"simulator preset `{cfg.synth_preset}`",
        f"- Duration: {run.wall_seconds:.0f} s; peak memory (process RSS) {run.peak_rss / GIB:.2f} GiB",
        f"- Failed: {counts['failed_cases']} of {counts['cases']} cases before registration "
        "(simulation or ground truth); "
        "runs failed per mode (those included): "
        + ", ".join(f"{m} {counts['failed_runs'][m]}/{counts['runs'][m]}" for m in cfg.modes),
        "",
        "## Targets",
        "",
        targets_markdown(summary),
        "",
        f"## Table 1: errors of the `{summary.table1_mode}` registration (mm; torso angles in degrees; mean ± SD)",
        "",
        table1_markdown(summary),
        "",
        f"*{ANATOMY_NOTE}*",
        "",
        "SDs are sample SDs (n − 1). Rows per posture and *All* pool every scored probe pose; the subject-level "
        "mean averages each subject's poses (both postures) and reports the mean ± SD of those subject means. "
        "Torso tilt and spin: one thorax frame per case (see *Metric definitions*).",
        "",
        "## Table 2: ablation of the registration (mm; mean ± SD over all scored probe poses)",
        "",
        table2_markdown(summary),
        "",
        "## Runtime per stage",
        "",
        f"Simulation per case: median {_num(summary.runtime['synth_seconds']['median'])} s "
        "(not part of the registration). "
        + (
            f"1-minute load average at start / end: {run.load_average[0]:.2f} / {run.load_average[1]:.2f} on "
            f"{env.get('cpus_available') or env.get('cpu_count')} CPUs (other work on the machine slows these timings)."
            if run.load_average
            else ""
        )
        + f" torch intra-op threads during the run: {run.torch_threads}.",
        "",
        _runtime_markdown(summary, cfg.modes),
        "",
        "## Memory",
        "",
        f"Peak RSS of the benchmark process (getrusage ru_maxrss): **{run.peak_rss / GIB:.3f} GiB**. Per registration "
        "(RSS sampled every 20 ms in a thread; the increase is over the RSS just before the call):",
        "",
        _memory_markdown(summary, cfg.modes),
        "",
    ]
    lines += ["## Failures", ""]
    if summary.failures:
        lines += [
            _table(
                ["Case", "Mode", "Error"],
                [[f["case"], f["mode"], f["error"].replace("|", "\\|")[:300]] for f in summary.failures],
            ),
            "",
        ]
    else:
        lines += ["None: every case simulated and every registration ran.", ""]
    missing = {m: n for m, n in counts["missing_planes"].items() if n}
    nearest = {m: c["nearest"] for m, c in counts["contact_methods"].items() if c.get("nearest")}
    wrong = {m: n for m, n in counts["posture_misestimated"].items() if n}
    lines += [
        f"Scored probe poses per mode: {', '.join(f'{m} {n}' for m, n in counts['scored_planes'].items())}. "
        f"Planes the registration did not offer: {missing or 'none'}. "
        f"e_depth contacts found by the nearest-skin fallback: {nearest or 'none'}. "
        f"Runs whose estimated posture differs from the simulated one: {wrong or 'none'}.",
        "",
        "## Cohort (simulated subjects)",
        "",
        _table(
            ["Subject", "Sex", "Height (m)", "Mass (kg)", "BMI", "Band", "Synth seed"],
            [
                [
                    s.label,
                    s.sex,
                    f"{s.height_m:.2f}",
                    f"{s.mass_kg:.0f}",
                    f"{s.bmi:.1f}",
                    s.band + ("" if s.stratum_met else " (stratum not met)"),
                    str(s.synth_seed),
                ]
                for s in run.subjects
            ],
        ),
        "",
        f"Planes per metric and posture (plane set `{cfg.planes}`): "
        + "; ".join(
            f"{p}: e_depth on {', '.join(cfg.metric_planes(p, 'e_depth'))}, e_anatomy and e_utility on "
            f"{', '.join(cfg.metric_planes(p, 'e_anatomy'))}"
            for p in cfg.postures
        )
        + ".",
        "",
        "## Metric definitions",
        "",
        "- **e_depth** (depth and surface error): the simulated novice aligns the probe with the predicted pose and "
        + (
            "moves it toward the body along the predicted skin normal (keeping its orientation) "
            if nov.push == "normal"
            else "pushes it along the predicted beam "
        )
        + "until it touches the ground-truth skin; e_depth is the distance from that contact to the predicted skin "
        f"point (the predicted probe position less the placement's nominal {1000 * nov.press_depth:.0f} mm contact "
        "offset along the beam; the novice's slight pressure is the same depth, so a perfect registration scores 0). "
        "The contact is the first ground-truth skin crossing ahead (predicted surface above the skin) or behind "
        "(predicted surface inside the body); where the line meets no skin within 0.25 m, the nearest skin point "
        "is used (counted above). Both push lines are stored per plane in report.json (e_depth_normal, e_depth_beam); "
        "they differ for tilted beams (SC4C lies ~75° from the skin normal).",
        "- **e_anatomy**: predicted vs ground-truth target position, the ground truth from the same rules on the "
        "ground-truth body (see the note under Table 1). As in the paper, on the SSN, SC4C and A4C targets (the upper "
        "and lower sternum and the point of maximal impulse) where the posture offers them, under plane set `paper`.",
        f"- **e_utility**: the novice's final probe position vs the ground-truth target. From the e_depth contact "
        f"the novice slips along the skin by N(0, ({1000 * nov.position_sd:.0f} mm)²) per tangent direction and "
        f"holds the probe tilted by N(0, ({np.rad2deg(nov.tilt_sd):.0f}°)²) and spun by "
        f"N(0, ({np.rad2deg(nov.spin_sd):.0f}°)²) (seeded per case, mode and plane).",
        "- **Torso tilt / spin**: between the predicted and the ground-truth thorax frames (x left, y cranial, "
        "z anterior) of the fitted skeletons, one per case: tilt = angle between the chest normals, spin = angle "
        "between the left–right axes projected onto the predicted thoracic plane (the paper's e_tilt/e_spin of a "
        "probe held on the sternum, normal to the torso, image plane along the sternum).",
        "- **Runtime**: wall time of one `register()` call (all registration stages, skeleton and guidance); "
        "stages as the registration times them, plus the benchmark's scoring.",
        "",
    ]
    if figures:
        lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    lines += [
        "## Machine, versions, configuration",
        "",
        "```json",
        json.dumps(
            json_safe(
                {
                    "environment": env,
                    "config": cfg.to_json(),
                    **{k: v for k, v in context.items() if k not in ("environment",)},
                }
            ),
            indent=1,
        ),
        "```",
        "",
    ]
    return "\n".join(lines)


# --- Figures ------------------------------------------------------------------------------------


def _boxes(ax, groups: Mapping[str, Sequence[float]], title: str, ylabel: str, reference: float | None = None) -> None:
    names = [k for k, v in groups.items() if len(v)]
    if not names:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    else:
        ax.boxplot([groups[k] for k in names], showmeans=True)
        ax.set_xticks(
            range(1, len(names) + 1),
            names,
            rotation=45 if len(names) > 5 else 0,
            ha="right" if len(names) > 5 else "center",
        )
    if reference is not None:
        ax.axhline(reference, color="tab:red", linestyle="--", linewidth=1, label="paper mean (All)")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def write_figures(summary: Summary, out: Path) -> tuple[Path, ...]:
    """Box plots per subject, per plane (Table 1's mode) and per mode (ablation) as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    paths = []
    mode = summary.table1_mode or ""
    for name, groups, by in (
        ("boxplot_subjects.png", summary.per_subject, "subject"),
        ("boxplot_planes.png", summary.per_plane, "scan plane"),
    ):
        fig, axes = plt.subplots(1, len(METRICS), figsize=(5 * len(METRICS), 4.5), constrained_layout=True)
        for ax, metric in zip(axes, METRICS):
            _boxes(
                ax, groups.get(metric, {}), f"{metric} per {by}", _METRIC_LABELS[metric], PAPER_TABLE1["all"][metric][0]
            )
        fig.suptitle(f"SIMULATION — {mode} registration: errors per {by} (box: quartiles, orange: median, ▲: mean)")
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        paths.append(out / name)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), constrained_layout=True)
    order = [m for m in ("rgb_only", "icp_only", "full") if m in summary.per_mode.get("e_depth", {})]
    for ax, metric in zip(axes, ("e_depth", "e_anatomy")):
        by_mode = {m: summary.per_mode[metric][m] for m in order}
        _boxes(ax, by_mode, f"{metric} per registration mode", _METRIC_LABELS[metric])
        for i, m in enumerate(order):
            ax.plot(
                [i + 0.75, i + 1.25], [PAPER_TABLE2[m][metric][0]] * 2, color="tab:red", linestyle="--", linewidth=1
            )
    fig.suptitle("SIMULATION — ablation (box: quartiles, orange: median, ▲: mean; red dashes: the paper's means)")
    fig.savefig(out / "boxplot_modes.png", dpi=110)
    plt.close(fig)
    paths.append(out / "boxplot_modes.png")
    return tuple(paths)


def write_report(
    run: CohortRun,
    out: str | os.PathLike[str],
    context: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    summary: Summary | None = None,
) -> ReportFiles:
    """Write ``report.md``, ``report.json`` and the PNGs into the directory ``out``.

    Args:
        run: The finished run.
        out: Report directory (created).
        context: Extra facts for the report, e.g. ``command`` (the command line); ``created`` and
            ``environment`` are filled in when absent.
        overwrite: Write into a non-empty directory (replacing the report files there).

    Raises:
        BenchError: when ``out`` is not empty and ``overwrite`` is False.
    """
    path = check_output_dir(out, overwrite)
    path.mkdir(parents=True, exist_ok=True)
    summary = summary or summarize(run)
    ctx = {"created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"), "environment": environment()}
    ctx.update(context or {})
    figures = write_figures(summary, path)
    md = path / "report.md"
    md.write_text(markdown(run, summary, ctx, [f.name for f in figures]))
    js = path / "report.json"
    js.write_text(json.dumps(report_json(run, summary, ctx), indent=1, allow_nan=False))
    return ReportFiles(path, md, js, figures)


def tables_markdown(summary: Summary) -> str:
    """Targets, Table 1 and Table 2 as Markdown (what the CLI prints at the end)."""
    return "\n\n".join(
        [
            "Targets\n\n" + targets_markdown(summary),
            f"Table 1 ({summary.table1_mode} registration; mm, degrees)\n\n" + table1_markdown(summary),
            "Table 2 (ablation; mm)\n\n" + table2_markdown(summary),
        ]
    )


__all__ = [
    "ANATOMY_NOTE",
    "NOTICE",
    "REPORT_FILES",
    "REPORT_FORMAT",
    "REPORT_VERSION",
    "ReportFiles",
    "check_output_dir",
    "environment",
    "fmt",
    "markdown",
    "report_json",
    "table1_markdown",
    "table2_markdown",
    "tables_markdown",
    "targets_markdown",
    "write_figures",
    "write_report",
]
