"""``pipg bench tracking`` on a few frames: it scores the detector and the filter against the drawn truth,
and writes a report labelled SIMULATION."""

from __future__ import annotations

import json
import math

from pipeline.benchmark.tracking import TrackingBenchConfig, run_tracking_bench, write_tracking_report


def test_a_small_tracking_benchmark_scores_and_reports(tmp_path):
    config = TrackingBenchConfig(distances=(0.4, 0.5), frames_per_distance=4, track_frames=8)
    seen: list[tuple[str, float]] = []
    report = run_tracking_bench(config, progress=lambda stage, f: seen.append((stage, f)))
    assert [r.distance_m for r in report.rows] == [0.4, 0.5] and report.frames == 8
    for r in report.rows:
        assert 0.5 <= r.detected <= 1.0
        assert 0 <= r.position_mm < 20 and 0 <= r.rotation_deg < 5, r
        assert math.isfinite(r.tracked_position_mm) and r.tracked_position_mm < 20, r
    assert report.detect_ms > 0 and report.hz > 0
    assert seen[0] == ("0.4 m", 0.0) and seen[-1] == ("done", 1.0)
    md = write_tracking_report(report, tmp_path / "out")
    text = md.read_text()
    assert text.startswith("# Probe tracking — SIMULATION") and "| 0.5 |" in text and "Hz" in text
    doc = json.loads((tmp_path / "out" / "report.json").read_text())
    assert doc["label"] == "SIMULATION" and len(doc["rows"]) == 2 and doc["hz"] > 0
