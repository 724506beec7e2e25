"""The real-data benchmark: the registration on real depth scans of people (real data, not simulation).

Every development person of :mod:`pipeline.benchmark.real_data` is registered as a cloud-only
capture (default options: no priors, no views, one sensor origin) in each variant (upright as
scanned; lying face-up on a flat synthetic mattress) and scored against the scan and its SMPL-X
truth:

* **scan→mesh**: median distance from the person's scan points to the fitted surface, overall
  and on the torso points;
* **part agreement**: share of labelled scan points whose coarse part (head, torso, left/right
  arm, left/right leg) is that of the nearest fitted surface point;
* **facing**: angle between the fitted and the true pelvis' anterior directions (> 90° is a
  body fitted backwards);
* **flagged**: the quality gate's verdict (``quality.ok`` false), and whether every fit with a
  scan→mesh median above 30 mm was flagged.

``pipg bench real --data DIR`` is the command line; ``write_real_report`` writes Markdown and JSON.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from pipeline.benchmark.real_data import COARSE_OF_PART, RealCase
from pipeline.body import COARSE_PARTS, PART_INDEX
from pipeline.registration import RegistrationConfig, RegistrationError, register
from pipeline.registration.visibility import surface_distance

#: The issue's targets on the development persons (real data).
TARGETS = {
    "scan_mesh_median_mm": 12.0,
    "torso_median_mm": 10.0,
    "part_agreement": 0.85,
    "backward_fits": 0,
    "unflagged_bad_fits": 0,
}
BAD_FIT_MM = 30.0  # a fit with a scan→mesh median above this must be flagged
BACKWARD_DEG = 90.0
_TORSO = (PART_INDEX["upper_torso"], PART_INDEX["lower_torso"])


@dataclass(frozen=True)
class RealScore:
    """One registered case's scores (real data)."""

    name: str
    variant: str
    posture: str | None
    scan_mesh_median_mm: float | None
    torso_median_mm: float | None
    part_agreement: float | None
    facing_error_deg: float | None
    flagged: bool
    reasons: tuple[str, ...]
    seconds: float
    error: str | None = None
    quality: dict[str, Any] | None = None

    @property
    def backward(self) -> bool:
        return self.facing_error_deg is not None and self.facing_error_deg > BACKWARD_DEG

    @property
    def bad(self) -> bool:
        return self.scan_mesh_median_mm is not None and self.scan_mesh_median_mm > BAD_FIT_MM


def score_case(case: RealCase, config: RegistrationConfig = RegistrationConfig()) -> RealScore:
    """Register one case with ``config`` and score it (a refusal counts as flagged, with its reason)."""
    t = time.perf_counter()
    try:
        result = register(case.capture, config)
    except RegistrationError as e:
        return RealScore(
            case.name, case.variant, None, None, None, None, None, True, (str(e),), time.perf_counter() - t, str(e)
        )
    seconds = time.perf_counter() - t
    mesh = trimesh.Trimesh(result.body.vertices, result.body.faces, process=False)
    dist, tri = surface_distance(mesh, case.points)
    torso = np.isin(case.parts, _TORSO)
    labelled = case.parts >= 0
    nearest_part = result.body.part_labels[mesh.faces[np.asarray(tri)][:, 0]]
    agree = COARSE_OF_PART[nearest_part[labelled]] == COARSE_OF_PART[case.parts[labelled]]
    anterior, _ = case.truth_directions()
    fitted = -result.params.R_world_body()[0].double().numpy()[:, 1]
    facing = float(np.degrees(np.arccos(np.clip(fitted @ anterior, -1.0, 1.0))))
    quality = result.quality or {"ok": True, "reasons": []}
    return RealScore(
        case.name,
        case.variant,
        result.posture,
        1000 * float(np.median(dist)),
        1000 * float(np.median(dist[torso])) if torso.any() else None,
        float(agree.mean()) if labelled.any() else None,
        facing,
        not quality["ok"],
        tuple(quality["reasons"]),
        seconds,
        None,
        result.quality,
    )


def run_real(
    cases: Iterable[RealCase],
    config: RegistrationConfig = RegistrationConfig(),
    progress: Callable[[RealScore], None] | None = None,
) -> list[RealScore]:
    """Score every case, in order."""
    out = []
    for case in cases:
        s = score_case(case, config)
        out.append(s)
        if progress is not None:
            progress(s)
    return out


def summarize_real(scores: list[RealScore]) -> dict[str, Any]:
    """Medians over persons, counts, and the targets with pass/fail, per variant and overall."""

    def block(rows: list[RealScore]) -> dict[str, Any]:
        done = [r for r in rows if r.error is None]

        def med(key: str) -> float | None:
            values = [getattr(r, key) for r in done if getattr(r, key) is not None]
            return float(np.median(values)) if values else None

        summary: dict[str, Any] = {
            "cases": len(rows),
            "refused": len(rows) - len(done),
            "scan_mesh_median_mm": med("scan_mesh_median_mm"),
            "torso_median_mm": med("torso_median_mm"),
            "part_agreement": med("part_agreement"),
            "facing_error_median_deg": med("facing_error_deg"),
            "backward_fits": sum(r.backward for r in done),
            "bad_fits": sum(r.bad for r in done),
            "unflagged_bad_fits": sum(r.bad and not r.flagged for r in done),
            "flagged": sum(r.flagged for r in rows),
            "unflagged_backward_fits": sum(r.backward and not r.flagged for r in done),
            "median_seconds": med("seconds"),
            "postures": {p: sum(r.posture == p for r in done) for p in sorted({r.posture for r in done if r.posture})},
        }
        summary["targets"] = {
            "scan_mesh_median_mm": _le(summary["scan_mesh_median_mm"], TARGETS["scan_mesh_median_mm"]),
            "torso_median_mm": _le(summary["torso_median_mm"], TARGETS["torso_median_mm"]),
            "part_agreement": summary["part_agreement"] is not None
            and summary["part_agreement"] >= TARGETS["part_agreement"],
            "backward_fits": summary["backward_fits"] == 0,
            "unflagged_bad_fits": summary["unflagged_bad_fits"] == 0,
        }
        return summary

    variants = sorted({r.variant for r in scores})
    return {
        "data": "real (SegFit EgoBody development recordings)",
        "all": block(scores),
        **{v: block([r for r in scores if r.variant == v]) for v in variants},
    }


def _le(value: float | None, limit: float) -> bool:
    return value is not None and value <= limit


def write_real_report(scores: list[RealScore], out: str | Path) -> Path:
    """Write ``report.md`` and ``report.json`` (every case and the summary) into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize_real(scores)
    (out / "report.json").write_text(json.dumps({"summary": summary, "cases": [asdict(s) for s in scores]}, indent=1))
    (out / "report.md").write_text(real_report_markdown(summary, scores))
    return out / "report.md"


def _fmt(v: Any, digits: int = 1) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def real_report_markdown(summary: dict[str, Any], scores: list[RealScore]) -> str:
    """The report as Markdown: targets with pass/fail per variant, then one row per case."""
    lines = [
        "# PIPG on real depth scans (REAL DATA: SegFit EgoBody development recordings, Kinect)",
        "",
        "Cloud-only captures, default `pipg register` options (no priors, no views, one sensor origin).",
        f"Coarse parts: {', '.join(COARSE_PARTS)}. A fit is bad above {BAD_FIT_MM:.0f} mm scan→mesh median;",
        f"backward when its pelvis faces more than {BACKWARD_DEG:.0f}° from the truth.",
        "",
        "| variant | cases | refused | scan→mesh mm | torso mm | part agreement | backward | backward unflagged "
        "| bad | bad unflagged | flagged | s (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in [k for k in summary if k not in ("data",)]:
        b = summary[key]
        t = b["targets"]
        mark = lambda ok: "✓" if ok else "✗"  # noqa: E731
        lines.append(
            f"| {key} | {b['cases']} | {b['refused']} "
            f"| {_fmt(b['scan_mesh_median_mm'])} {mark(t['scan_mesh_median_mm'])} "
            f"| {_fmt(b['torso_median_mm'])} {mark(t['torso_median_mm'])} "
            f"| {_fmt(b['part_agreement'], 3)} {mark(t['part_agreement'])} "
            f"| {b['backward_fits']} {mark(t['backward_fits'])} | {b['unflagged_backward_fits']} | {b['bad_fits']} "
            f"| {b['unflagged_bad_fits']} {mark(t['unflagged_bad_fits'])} "
            f"| {b['flagged']} | {_fmt(b['median_seconds'])} |"
        )
    lines += [
        "",
        f"Targets: scan→mesh ≤ {TARGETS['scan_mesh_median_mm']:g} mm, torso ≤ {TARGETS['torso_median_mm']:g} mm, "
        f"part agreement ≥ {TARGETS['part_agreement']:.0%}, no backward fit, every bad fit flagged.",
        "",
        "| case | posture | scan→mesh mm | torso mm | parts | facing ° | flagged | reasons |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in scores:
        why = "; ".join(s.reasons)[:160].replace("|", "/")
        lines.append(
            f"| {s.name} | {s.posture or 'refused'} | {_fmt(s.scan_mesh_median_mm)} | {_fmt(s.torso_median_mm)} "
            f"| {_fmt(s.part_agreement, 2)} "
            f"| {_fmt(s.facing_error_deg, 0)} | {'yes' if s.flagged else 'no'} | {why} |"
        )
    return "\n".join(lines) + "\n"


__all__ = [
    "BAD_FIT_MM",
    "RealScore",
    "TARGETS",
    "real_report_markdown",
    "run_real",
    "score_case",
    "summarize_real",
    "write_real_report",
]
