"""The tables and targets computed from per-plane scores (hand-built runs, hand-computed figures)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.benchmark import (
    BenchConfig,
    CaseRun,
    CaseSpec,
    CohortRun,
    CohortSubject,
    ModeRun,
    summarize,
    write_report,
)
from pipeline.benchmark.metrics import PlaneScore
from pipeline.benchmark.report import REPORT_FORMAT, check_output_dir
from pipeline.benchmark.summary import Stat


def plane_score(e_depth_mm: float, e_anatomy_mm: float, e_utility_mm: float, plane: str = "plax") -> PlaneScore:
    return PlaneScore(
        plane=plane,
        e_depth=e_depth_mm / 1000,
        depth_signed=e_depth_mm / 1000,
        contact="forward",
        e_depth_normal=e_depth_mm / 1000,
        e_depth_beam=e_depth_mm / 1000,
        e_anatomy=e_anatomy_mm / 1000,
        e_utility=e_utility_mm / 1000,
        target_tilt=0.0,
        target_spin=0.0,
        guided_tilt=0.0,
        guided_spin=0.0,
        on_surface=True,
    )


def subject(i: int) -> CohortSubject:
    return CohortSubject(i, 100 + i, "female" if i % 2 == 0 else "male", 1.7, 70.0, 24.2, "average")


def mode_run(
    mode: str, depths: list[float], tilt_deg: float = 3.0, seconds: float = 2.0, posture: str = "supine"
) -> ModeRun:
    scores = tuple(plane_score(d, 2 * d, 3 * d, plane=f"p{k}") for k, d in enumerate(depths))
    return ModeRun(
        mode,
        True,
        seconds=seconds,
        timings={"fit": seconds / 2},
        rss_start=100 * 2**20,
        rss_peak=300 * 2**20,
        posture=posture,
        torso_tilt=float(np.deg2rad(tilt_deg)),
        torso_spin=float(np.deg2rad(tilt_deg / 2)),
        scores=scores,
    )


@pytest.fixture
def run() -> CohortRun:
    """Two subjects × two postures; subject 2's left lateral full registration failed."""
    config = BenchConfig(n_subjects=2, synth_preset="small")
    subs = (subject(0), subject(1))
    cases = []
    depth = {
        ("S01", "supine"): [2.0, 4.0],
        ("S01", "left_lateral"): [6.0],
        ("S02", "supine"): [8.0, 10.0],
        ("S02", "left_lateral"): [1.0],
    }
    k = 0
    for s in subs:
        for posture in config.postures:
            d = depth[(s.label, posture)]
            full = (
                ModeRun("full", False, "RegistrationError: no overlap", seconds=0.5)
                if (s.label, posture) == ("S02", "left_lateral")
                else mode_run("full", d, seconds=4.0 + 2 * k, posture=posture)
            )
            modes = (
                full,
                mode_run("icp_only", [x + 5 for x in d], seconds=3.0),
                mode_run("rgb_only", [x + 20 for x in d], seconds=1.0),
            )
            cases.append(CaseRun(CaseSpec(k, s, posture), True, None, 2.0, None, modes))
            k += 1
    return CohortRun(
        config,
        subs,
        tuple(cases),
        wall_seconds=60.0,
        peak_rss=int(1.5 * 2**30),
        load_average=(1.0, 1.5),
        torch_threads=2,
    )


def test_stat_uses_the_sample_sd_and_skips_nan():
    s = Stat.of([1.0, 2.0, 3.0, float("nan")])
    assert (s.n, s.mean, s.median, s.min, s.max) == (3, 2.0, 2.0, 1.0, 3.0)
    assert s.sd == pytest.approx(1.0)
    assert Stat.of([5.0]).n == 1 and np.isnan(Stat.of([5.0]).sd)
    assert Stat.of([]).n == 0


def test_table1_rows_pool_poses_and_the_subject_level_mean_averages_subjects(run):
    s = summarize(run)
    rows = {r.key: r for r in s.table1}
    assert list(rows) == ["supine", "left_lateral", "subject_mean", "all"]
    # Full mode, failed run excluded: supine poses 2, 4, 8, 10; left lateral 6 only.
    assert rows["supine"].ours["e_depth"].mean == pytest.approx(6.0)
    assert rows["supine"].ours["e_depth"].n == 4
    assert rows["left_lateral"].ours["e_depth"].n == 1
    assert rows["all"].ours["e_depth"].mean == pytest.approx(np.mean([2, 4, 8, 10, 6]))
    assert rows["all"].ours["e_anatomy"].mean == pytest.approx(2 * np.mean([2, 4, 8, 10, 6]))
    # Subject means: S01 (2, 4, 6) -> 4; S02 (8, 10) -> 9; mean 6.5, sample SD of (4, 9).
    sm = rows["subject_mean"].ours["e_depth"]
    assert (sm.n, sm.mean) == (2, pytest.approx(6.5)) and sm.sd == pytest.approx(np.std([4, 9], ddof=1))
    assert rows["all"].paper["e_depth"] == (15.0, 9.5)


def test_failures_are_counted_and_listed_never_dropped(run):
    s = summarize(run)
    assert s.failures == ({"case": "S02-left_lateral", "mode": "full", "error": "RegistrationError: no overlap"},)
    assert s.counts["failed_runs"] == {"full": 1, "icp_only": 0, "rgb_only": 0}
    assert s.counts["runs"]["full"] == 4
    completed = next(t for t in s.targets if t.name.startswith("Every case"))
    assert completed.passed is False and completed.measured == 1


def test_targets_compare_the_measured_figures_with_the_thresholds(run):
    t = {x.name: x for x in summarize(run).targets}
    # Successful full runs took 4, 6 and 8 s: median 6 s > 5 s.
    assert t["Full registration median runtime"].measured == pytest.approx(6.0)
    assert t["Full registration median runtime"].passed is False
    assert t["Peak memory (process RSS)"].measured == pytest.approx(1.5) and t["Peak memory (process RSS)"].passed
    assert t["e_depth mean (full)"].measured == pytest.approx(6.0) and t["e_depth mean (full)"].passed
    assert t["e_anatomy mean from registration alone (full)"].measured == pytest.approx(12.0)
    assert t["e_anatomy mean from registration alone (full)"].passed
    assert t["Torso tilt mean (full)"].measured == pytest.approx(3.0) and t["Torso tilt mean (full)"].passed
    assert t["Torso spin mean (full)"].measured == pytest.approx(1.5) and t["Torso spin mean (full)"].passed


def test_ablation_ordering_and_table2(run):
    s = summarize(run)
    rows = {r.key: r for r in s.table2}
    assert [r.key for r in s.table2] == ["rgb_only", "icp_only", "full"]
    assert rows["icp_only"].ours["e_depth"].mean == pytest.approx(np.mean([7, 9, 13, 15, 11, 6]))
    order = next(x for x in s.targets if x.name.startswith("Ablation"))
    assert order.passed is True


def test_report_files_hold_the_tables(run, tmp_path):
    files = write_report(run, tmp_path / "rep", {"command": "pipg bench --test"})
    doc = json.loads(files.json.read_text())
    assert doc["format"] == REPORT_FORMAT and "SIMULATION" in doc["notice"]
    rows = {r["key"]: r for r in doc["summary"]["table1"]}
    assert rows["all"]["ours"]["e_depth"]["mean"] == pytest.approx(6.0)
    assert rows["all"]["paper"]["e_depth"] == {"mean": 15.0, "sd": 9.5}
    assert doc["cases"][3]["modes"][0]["ok"] is False
    md = files.markdown.read_text()
    assert "SIMULATION" in md and "Table 1" in md and "Table 2" in md and "S02-left_lateral" in md
    assert "isolates the error the registration causes" in md
    for f in files.figures:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 5000
    with pytest.raises(Exception, match="not empty"):
        check_output_dir(tmp_path / "rep")
