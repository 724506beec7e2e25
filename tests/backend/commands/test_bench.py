"""``pipg bench``: options, refusal to overwrite, and one end-to-end run in a subprocess (SIMULATION)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from backend.commands import bench
from pipeline.errors import PipgError


def pipg(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "backend.cli", *args], check=False, capture_output=True, text=True)


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["bench", *argv])


def test_options_become_the_benchmark_configuration():
    c = bench.config_from_args(parse())
    expected = (10, "default", ("supine", "left_lateral"), ("full", "icp_only", "rgb_only"))
    assert (c.n_subjects, c.synth_preset, c.postures, c.modes) == expected
    assert c.torch_threads == 1 and bench.config_from_args(parse("--threads", "0")).torch_threads is None
    q = bench.config_from_args(parse("--quick"))
    assert (q.n_subjects, q.synth_preset) == (bench.QUICK_SUBJECTS, bench.QUICK_PRESET)
    options = (
        "--quick --n 3 --preset default --prior-bias 40,10 --depth-noise 2 --compliance-mm 7 "
        "--compliance-tilt-deg 3 --modes full --postures supine --push beam --threads 2"
    )
    c = bench.config_from_args(parse(*options.split()))
    expected = (3, "default", ("full",), ("supine",), 2)
    assert (c.n_subjects, c.synth_preset, c.modes, c.postures, c.torch_threads) == expected
    assert (c.prior_bias_mean, c.prior_bias_sd, c.depth_noise_scale) == (pytest.approx(0.04), pytest.approx(0.01), 2.0)
    assert (
        c.novice.position_sd == pytest.approx(0.007)
        and c.novice.tilt_sd == pytest.approx(np.deg2rad(3))
        and c.novice.push == "beam"
    )
    assert bench.config_from_args(parse("--prior-bias", "25")).prior_bias_sd is None


def test_bench_refuses_a_non_empty_report_directory(tmp_path):
    out = tmp_path / "rep"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    r = pipg("bench", "--quick", "--out", str(out))
    assert r.returncode == 2 and "not empty" in r.stderr and "Traceback" not in r.stderr
    assert (out / "keep.txt").read_text() == "mine" and len(list(out.iterdir())) == 1


def test_bad_options_are_reported_by_name(tmp_path):
    with pytest.raises(PipgError, match="--prior-bias"):
        bench.run(parse("--prior-bias", "lots", "--out", str(tmp_path / "x")))
    with pytest.raises(SystemExit):  # argparse: "argument --n: expected an integer >= 1, got 0"
        parse("--n", "0", "--out", str(tmp_path / "x"))
    with pytest.raises(PipgError, match="depth_noise_scale"):
        bench.run(parse("--depth-noise", "-1", "--out", str(tmp_path / "x")))
    assert not (tmp_path / "x").exists()


def test_the_prior_free_start_is_benchmarked_without_rgb_only():
    assert bench.config_from_args(parse("--priors", "pointcloud", "--modes", "full")).priors == "pointcloud"
    with pytest.raises(PipgError, match="rgb_only"):
        bench.config_from_args(parse("--priors", "pointcloud"))


def test_bench_real_names_what_is_missing(tmp_path, monkeypatch):
    monkeypatch.delenv("PIPG_REAL_DATA", raising=False)
    with pytest.raises(PipgError, match="--data"):
        bench.run(parse("real", "--out", str(tmp_path / "r")))
    with pytest.raises(PipgError, match="scans/ and truths/"):
        bench.run(parse("real", "--data", str(tmp_path), "--out", str(tmp_path / "r")))
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_bench_quick_runs_end_to_end_and_writes_the_report(tmp_path):
    out = tmp_path / "rep"
    r = pipg("bench", "--quick", "--n", "1", "--postures", "supine", "--modes", "full", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Table 1" in r.stdout and "Table 2" in r.stdout and "SIMULATION" in r.stdout and "Targets" in r.stdout
    doc = json.loads((out / "report.json").read_text())
    assert doc["config"]["n_subjects"] == 1 and doc["config"]["synth_preset"] == "small" and doc["torch_threads"] == 1
    assert doc["command"].startswith("pipg bench --n 1") and doc["environment"]["versions"]["torch"]
    (case,) = doc["cases"]
    (full,) = case["modes"]
    assert case["id"] == "S01-supine" and full["mode"] == "full"
    rows = {row["key"]: row for row in doc["summary"]["table1"]}
    if full["ok"]:
        assert len(full["scores"]) == 9, "the paper's 7 e_depth planes and its e_anatomy planes A4C and SSN"
        for metric, n in (("e_depth", 7), ("e_anatomy", 3), ("e_utility", 3)):
            counted = [1000 * s[metric] for s in full["scores"] if metric in s["counted_in"]]
            assert rows["all"]["ours"][metric]["n"] == len(counted) == n
            assert rows["all"]["ours"][metric]["mean"] == pytest.approx(np.mean(counted))
    else:  # a failure is reported, never dropped
        assert doc["summary"]["failures"][0]["case"] == "S01-supine"
    md = (out / "report.md").read_text()
    assert "SIMULATION" in md and "paper" in md
    for name in ("boxplot_subjects.png", "boxplot_planes.png", "boxplot_modes.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    # A second run into the same directory needs --overwrite.
    r = pipg("bench", "--quick", "--n", "1", "--postures", "supine", "--modes", "rgb_only", "--out", str(out))
    assert r.returncode == 2 and "--overwrite" in r.stderr
