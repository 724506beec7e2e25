"""The cohort: chosen deterministically by seed, simulated, registered, scored; failures reported."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.benchmark import (
    PAPER_ANATOMY_PLANES,
    PAPER_PLANES,
    BenchConfig,
    BenchError,
    NoviceConfig,
    cohort_cases,
    define_cohort,
    run_case,
    run_cohort,
    summarize,
)
from pipeline.benchmark.cohort import BMI_BANDS, bmi_band, subject_of
from pipeline.guidance import PLANES
from pipeline.synthetic.generate import synthesize


def test_the_cohort_definition_is_deterministic_by_seed():
    a = define_cohort(BenchConfig(n_subjects=2, seed=4, stratify=False))
    assert a == define_cohort(BenchConfig(n_subjects=2, seed=4, stratify=False))
    assert [s.synth_seed for s in a] != [
        s.synth_seed for s in define_cohort(BenchConfig(n_subjects=2, seed=5, stratify=False))
    ]
    assert len({s.synth_seed for s in a}) == 2
    cases = cohort_cases(BenchConfig(n_subjects=2), a)
    assert [c.id for c in cases] == [f"S0{i}-{p}" for i in (1, 2) for p in ("supine", "left_lateral")]
    assert [c.index for c in cases] == list(range(4))


@pytest.mark.slow
def test_the_stratified_cohort_alternates_sex_and_cycles_bmi_bands():
    subjects = define_cohort(BenchConfig(n_subjects=2, seed=0))
    assert subjects == define_cohort(BenchConfig(n_subjects=2, seed=0))
    for i, s in enumerate(subjects):
        assert s.stratum == (("female", "male")[i % 2], BMI_BANDS[i % 3][0])
        assert s.stratum_met and (s.sex, bmi_band(s.bmi)) == s.stratum


@pytest.mark.slow
def test_the_cohort_predicts_the_subject_that_synthesize_draws():
    config = BenchConfig(n_subjects=1, synth_preset="small", stratify=False)
    s = define_cohort(config)[0]
    case = synthesize(config.synth_config("supine", s.synth_seed))
    assert case.subject == subject_of(s.synth_seed)
    assert (case.subject.sex, case.subject.bmi) == (s.sex, pytest.approx(s.bmi))


def test_bad_configurations_are_refused_with_the_option_named():
    with pytest.raises(BenchError, match="at least one subject"):
        BenchConfig(n_subjects=0)
    with pytest.raises(BenchError, match="postures"):
        BenchConfig(postures=("prone",))
    with pytest.raises(BenchError, match="modes"):
        BenchConfig(modes=("full", "full"))
    with pytest.raises(BenchError, match="simulator preset"):
        BenchConfig(synth_preset="huge")
    with pytest.raises(BenchError, match="metres"):
        BenchConfig(prior_bias_mean=60.0)  # millimetres by mistake
    with pytest.raises(BenchError, match="position_sd"):
        NoviceConfig(position_sd=10.0)
    with pytest.raises(BenchError, match="push"):
        NoviceConfig(push="sideways")


def test_overrides_reach_the_simulator():
    base = BenchConfig().synth_config("left_lateral", 3)
    c = BenchConfig(depth_noise_scale=2.0, prior_bias_mean=0.02, prior_bias_sd=0.0).synth_config("left_lateral", 3)
    assert (c.posture, c.seed) == ("left_lateral", 3)
    assert c.depth.noise_base == pytest.approx(2 * base.depth.noise_base)
    assert c.depth.noise_quadratic == pytest.approx(2 * base.depth.noise_quadratic)
    assert (c.hmr.depth_bias_mean, c.hmr.depth_bias_sd) == (0.02, 0.0)
    assert c.hmr.shape_sd == base.hmr.shape_sd


def test_the_paper_plane_sets():
    assert PAPER_PLANES["supine"] == (
        "plax",
        "psax",
        "sc4c",
        "lung_r_ant_upper",
        "lung_l_ant_upper",
        "lung_r_cpa",
        "lung_l_cpa",
    )
    assert PAPER_PLANES["left_lateral"] == tuple(p for p in PAPER_PLANES["supine"] if p != "lung_l_cpa")
    assert all(p in PLANES for ps in PAPER_PLANES.values() for p in ps)
    assert BenchConfig(planes="all").scored_planes("supine") == PLANES
    # e_anatomy and e_utility on the upper and lower sternum and the PMI (SSN, SC4C, A4C), where offered.
    assert PAPER_ANATOMY_PLANES["supine"] == ("a4c", "sc4c", "ssn")
    assert PAPER_ANATOMY_PLANES["left_lateral"] == ("sc4c", "ssn"), "the paper preset has no A4C in left lateral"
    config = BenchConfig()
    assert config.metric_planes("supine", "e_depth") == PAPER_PLANES["supine"]
    assert config.metric_planes("supine", "e_utility") == PAPER_ANATOMY_PLANES["supine"]
    assert config.scored_planes("left_lateral") == (
        "plax",
        "psax",
        "sc4c",
        "ssn",
        "lung_r_ant_upper",
        "lung_l_ant_upper",
        "lung_r_cpa",
    )


@pytest.mark.slow
def test_a_case_is_scored_on_every_paper_plane_deterministically():
    config = BenchConfig(
        n_subjects=1, postures=("left_lateral",), synth_preset="small", modes=("rgb_only",), stratify=False
    )
    spec = cohort_cases(config, define_cohort(config))[0]
    a, b = run_case(spec, config), run_case(spec, config)
    assert a.ok and a.modes[0].ok, a.modes[0].error
    run = a.modes[0]
    assert [s.plane for s in run.scores] == list(config.scored_planes("left_lateral")) and not run.missing_planes
    for s in run.scores:  # each metric counts on the planes the paper measured it on
        assert ("e_depth" in s.counted_in) == (s.plane in PAPER_PLANES["left_lateral"])
        assert ("e_anatomy" in s.counted_in) == (s.plane in PAPER_ANATOMY_PLANES["left_lateral"])
    for s in run.scores:
        assert np.isfinite([s.e_depth, s.e_anatomy, s.e_utility, s.target_tilt]).all()
        assert s.e_depth >= 0 and s.e_anatomy >= 0
    assert np.isfinite([run.torso_tilt, run.torso_spin]).all()
    assert 0 < run.torso_surface < 0.05, "the fitted torso lies within centimetres of the true one"
    assert "scoring" in run.timings and run.seconds > 0
    assert run.rss_peak >= run.rss_start > 0
    # Same seed, same figures (the registration and the novice are seeded).
    assert [s.to_json() for s in a.modes[0].scores] == [s.to_json() for s in b.modes[0].scores]


@pytest.mark.slow
def test_a_failing_registration_is_reported_as_failed_not_dropped():
    # Priors 1.5 m behind the patient along every optical axis: they overlap no patient point, so
    # the modes that fit the point cloud cannot register; the RGB-only fit still runs.
    config = BenchConfig(
        n_subjects=1,
        postures=("supine",),
        synth_preset="small",
        modes=("full", "rgb_only"),
        prior_bias_mean=1.5,
        stratify=False,
    )
    run = run_cohort(config)
    assert len(run.cases) == 1 and run.cases[0].ok
    full, rgb = run.cases[0].modes
    assert not full.ok and not full.scores
    assert full.error and ": " in full.error  # "<ExceptionType>: message"
    assert rgb.ok and len(rgb.scores) == len(config.scored_planes("supine"))
    s = summarize(run)
    assert s.failures == ({"case": "S01-supine", "mode": "full", "error": full.error},)
    assert s.counts["failed_runs"] == {"full": 1, "rgb_only": 0}
    assert next(t for t in s.targets if t.name.startswith("Every case")).passed is False
    assert next(t for t in s.targets if t.name.startswith("e_depth")).passed is None  # nothing to measure
