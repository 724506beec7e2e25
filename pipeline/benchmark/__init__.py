"""The benchmark: the paper's Table 1 and Table 2 on a synthetic cohort, with runtime and memory (SIMULATION).

``run_cohort(BenchConfig(...))`` simulates N subjects in each posture, registers every capture in the
paper's three configurations (full, ICP without part matching, RGB only), and scores each scan
plane (:mod:`pipeline.benchmark.metrics`); ``write_report(run, out)`` writes Markdown, JSON and box
plots (:mod:`pipeline.benchmark.report`). ``pipg bench`` is the command line.
"""

from pipeline.benchmark.cohort import (
    CaseRun,
    CaseSpec,
    CohortRun,
    CohortSubject,
    ModeRun,
    RssSampler,
    cohort_cases,
    define_cohort,
    run_case,
    run_cohort,
)
from pipeline.benchmark.config import (
    BENCH_POSTURES,
    METRICS,
    PAPER_ANATOMY_PLANES,
    PAPER_PLANES,
    PLANE_SETS,
    BenchConfig,
    BenchError,
    NoviceConfig,
)
from pipeline.benchmark.metrics import PlaneScore, depth_error, score_plane, simulate_novice, skin_contact, torso_errors
from pipeline.benchmark.report import ReportFiles, check_output_dir, tables_markdown, write_report
from pipeline.benchmark.summary import Stat, Summary, Target, summarize

__all__ = [
    "BENCH_POSTURES",
    "BenchConfig",
    "BenchError",
    "CaseRun",
    "CaseSpec",
    "CohortRun",
    "CohortSubject",
    "ModeRun",
    "NoviceConfig",
    "METRICS",
    "PAPER_ANATOMY_PLANES",
    "PAPER_PLANES",
    "PLANE_SETS",
    "PlaneScore",
    "ReportFiles",
    "RssSampler",
    "Stat",
    "Summary",
    "Target",
    "check_output_dir",
    "cohort_cases",
    "define_cohort",
    "depth_error",
    "run_case",
    "run_cohort",
    "score_plane",
    "simulate_novice",
    "skin_contact",
    "summarize",
    "tables_markdown",
    "torso_errors",
    "write_report",
]
